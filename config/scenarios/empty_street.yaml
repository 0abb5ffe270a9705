description: "Empty street, no pedestrians; the robot loops once around the first block."
world: street
seed: 1
duration_s: 200
route: {preset: block_loop, block: [0, 0], speed_mps: 1.0}
# The goal is in view from the start (the nearest bench is 26 m behind the robot).
goals:
  - text: go to the lamp post
    target: {instance_id: 33}  # 10 m ahead (the nearest one is behind)
