description: "Narrow walks and high curbs, no route: a planner must reach the safety barrier."
world: narrow_walks
seed: 6
duration_s: 180
crowd: {count: 5}
# The start is on the 1.5 m sidewalk of block (0, 1), east of the crossing, with the safety
# barriers on the curb ahead in view (from the world's spawn point they were 36 m away across
# the road, never in view); the blue door is 18 m ahead on the building line.
start: {on_route: false, xy_m: [8.6, 37.8], yaw_rad: 0.0}
goals:
  - text: go to the safety barrier
    target: {instance_id: 245}  # 7 m ahead
  - text: go to the blue door
    target: {instance_id: 147}  # 18 m ahead-left
