description: "The campus with 20 pedestrians; the robot starts on the walkway 5 m south of the red door."
world: campus
seed: 7
duration_s: 180
start: {on_route: false, xy_m: [70.75, 43.56], yaw_rad: 1.5708}
crowd: {count: 20}
goals:
  - text: go to the red door
    target: {class: door, color: red}
