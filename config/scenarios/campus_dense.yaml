description: "60 pedestrians on the campus; the robot loops around block (1, 1)."
world: campus
seed: 4
duration_s: 300
crowd: {count: 60, area: route}
route: {preset: block_loop, block: [1, 1], speed_mps: 1.0}
# The goal is in view from the start (the nearest lamp post is 12 m behind the robot, outside
# the camera's view): the red door 9 m ahead-left, through the crowd on the block's corner.
goals:
  - text: go to the red door
    target: {instance_id: 191}  # red door 9 m ahead-left
