description: "Dense crowd (40) in a narrow 1.8 m corridor with doors; the robot drives through."
world: corridor_narrow
seed: 10
duration_s: 150
crowd: {count: 40, area: corridor, speed_mps: [0.7, 1.2]}
route: {preset: corridor, speed_mps: 0.6}
# The first door (orange, on the left wall) is 2.2 m from the start, already inside the
# planner's 0.8-2.5 m standoff band: "go to the door" ends at once, with the robot still at
# the start. "The second door" is the second door by distance from where the robot is when it
# is said, leaving out those behind it (planning/goals.py): the brown door 9.5 m ahead on the
# right wall, 7 m beyond the first. Without the crowd, the teacher labels 64 % of its pixels
# door on the first frame (teacher versions 4 and 5, `bench/perception.py --targets`), but
# through the crowd it is not on the object map when the goal is given: the planner searches
# ahead for it (`PlannerNodeConfig.ordinal_search_m`) and takes it once the map counts it. The
# robot stands on the corridor's end node, where the crowd's walkers turn back, and none can
# pass it (the crowd keeps 0.85 m from the robot's centre, and a walker's centre can be 0.65 m
# off the corridor's axis at most): the search waits in the jam, and in the runs of
# 2026-12-16 the door was counted 33-43 s into the goal's 60 s, with the robot still there.
goals:
  - text: go to the door
    target: {instance_id: 3}  # orange door 2.2 m from the start
  - text: now go to the second door
    target: {instance_id: 5}  # brown door 9.5 m ahead
