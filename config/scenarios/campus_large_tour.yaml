description: "The 3x2 campus with 20 pedestrians; outer loop of about 440 m."
world: campus_large
seed: 12
duration_s: 500
crowd: {count: 20}
route: {preset: outer_loop, speed_mps: 1.2}
goals:
  - text: go to the parking barrier
    target: {class: parking barrier}
  - text: go to the door
    target: {class: door}
