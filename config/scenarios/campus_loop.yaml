description: "SLAM loop on the empty campus; outer loop of about 370 m, back to the start."
world: campus
seed: 3
duration_s: 450
route: {preset: outer_loop, speed_mps: 1.2}
