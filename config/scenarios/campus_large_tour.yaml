description: "The 3x2 campus with 20 pedestrians; outer loop of about 440 m."
world: campus_large
seed: 12
duration_s: 500
crowd: {count: 20}
route: {preset: outer_loop, speed_mps: 1.2}
# Goals in view from the start (the nearest door is 43 m away behind the first block).
goals:
  - text: go to the parking barrier
    target: {instance_id: 18}  # red and white, 6 m ahead-left
  - text: go to the lamp post
    target: {instance_id: 20}  # grey lamp post 11 m ahead
