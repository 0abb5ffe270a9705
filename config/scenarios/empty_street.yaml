description: "Empty street, no pedestrians; the robot loops once around the first block."
world: street
seed: 1
duration_s: 200
route: {preset: block_loop, block: [0, 0], speed_mps: 1.0}
goals:
  - text: go to the bench
    target: {class: bench}
