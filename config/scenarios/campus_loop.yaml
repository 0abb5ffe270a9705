description: "SLAM loop on the campus among 30 pedestrians: the outer loop of about 370 m, over
  four road crossings (slowing for their ramps), back to the start."
world: campus
seed: 3
duration_s: 480
crowd: {count: 30}
route: {preset: outer_loop, speed_mps: 1.2}
