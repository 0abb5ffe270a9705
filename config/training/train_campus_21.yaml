description: "Distillation frames (perception): campus world, seed 21, which no benchmark scenario uses; outer loop."
world: campus
seed: 21
duration_s: 480
crowd: {count: 30}
route: {preset: outer_loop, speed_mps: 1.2}
