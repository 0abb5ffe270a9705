description: "Narrow sidewalks and high curbs with 15 pedestrians; the robot loops the outer ring."
world: narrow_walks
seed: 5
duration_s: 400
crowd: {count: 15}
route: {preset: outer_loop, speed_mps: 0.9}
goals:
  - text: go to the bollard
    target: {class: bollard}
