description: "The street with 8 pedestrians; block loop."
world: street
seed: 2
duration_s: 200
crowd: {count: 8}
route: {preset: block_loop, block: [1, 0], speed_mps: 1.0}
goals:
  - text: take me to the sign
    target: {class: sign}
