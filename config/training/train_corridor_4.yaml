description: "Teacher frames: the narrow corridor, seed 4, which no benchmark scenario uses, in a dense crowd (40); the robot drives through."
world: corridor_narrow
seed: 4
duration_s: 150
crowd: {count: 40, area: corridor, speed_mps: [0.7, 1.2]}
route: {preset: corridor, speed_mps: 0.6}
