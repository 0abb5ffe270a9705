description: "Featureless 80 m corridor, there and back twice: LiDAR degeneracy for SLAM."
world: corridor
seed: 9
duration_s: 400
route: {preset: corridor, speed_mps: 1.2, laps: 2}
