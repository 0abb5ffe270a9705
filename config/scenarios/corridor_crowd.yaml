description: "Dense crowd (40) in a narrow 1.8 m corridor with doors; the robot drives through."
world: corridor_narrow
seed: 10
duration_s: 150
crowd: {count: 40, area: corridor, speed_mps: [0.7, 1.2]}
route: {preset: corridor, speed_mps: 0.6}
# The first door is 2.6 m ahead; the second one 7 m further, through the crowd.
goals:
  - text: go to the door
    target: {instance_id: 3}  # orange door 2.6 m ahead
  - text: now go to the second door
    target: {instance_id: 5}  # brown door 9.5 m ahead
