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
# through the crowd it does not reach the object map in the goal's 60 s: the goal is refused
# ("only 1 door known ahead"), or taken to a phantom (a passer-by or a wall patch read as a
# door) ahead. It fails until the brown door is mapped.
goals:
  - text: go to the door
    target: {instance_id: 3}  # orange door 2.2 m from the start
  - text: now go to the second door
    target: {instance_id: 5}  # brown door 9.5 m ahead
