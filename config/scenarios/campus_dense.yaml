description: "60 pedestrians on the campus; the robot loops around block (1, 1)."
world: campus
seed: 4
duration_s: 300
crowd: {count: 60, area: route}
route: {preset: block_loop, block: [1, 1], speed_mps: 1.0}
goals:
  - text: go to the lamp post
    target: {class: lamp post}
