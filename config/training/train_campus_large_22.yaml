description: "Distillation frames (perception): campus_large world, seed 22, which no benchmark scenario uses; outer loop."
world: campus_large
seed: 22
duration_s: 500
crowd: {count: 20}
route: {preset: outer_loop, speed_mps: 1.2}
