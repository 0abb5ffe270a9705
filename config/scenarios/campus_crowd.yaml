description: "The 2x2 campus with 30 pedestrians; the robot follows the 340+ m outer loop."
world: campus
seed: 7
duration_s: 300
crowd: {count: 30}
route: {preset: outer_loop, speed_mps: 1.2}
goals:
  - text: go to the red door
    target: {class: door, color: red}
  - text: take me to the parking barrier
    target: {class: parking barrier}
