description: "Dense crowd (40) in a narrow 1.8 m corridor with doors; the robot drives through."
world: corridor_narrow
seed: 10
duration_s: 150
crowd: {count: 40, area: corridor, speed_mps: [0.7, 1.2]}
route: {preset: corridor, speed_mps: 0.6}
goals:
  - text: go to the door
    target: {class: door}
