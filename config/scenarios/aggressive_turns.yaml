description: "Sharp zigzag at top speed on an open plaza, for IMU/LiDAR deskewing under fast yaw."
world: plaza
seed: 8
duration_s: 120
route: {preset: zigzag, block: [0, 0], speed_mps: 1.5, lookahead_m: 0.6, laps: 2}
