description: "Narrow sidewalks and high curbs with 15 pedestrians; the robot loops the outer ring."
world: narrow_walks
seed: 5
duration_s: 400
crowd: {count: 15}
route: {preset: outer_loop, speed_mps: 0.9}
# Goals in view from the start (the nearest bollard is 29 m away behind the block's corner).
goals:
  - text: go to the white door
    target: {instance_id: 19}  # white door 8 m ahead-left
  - text: go to the tree
    target: {instance_id: 53}  # 15 m ahead
