description: "The 2x2 campus with 30 pedestrians; the robot follows the 340+ m outer loop."
world: campus
seed: 7
duration_s: 420
crowd: {count: 30}
route: {preset: outer_loop, speed_mps: 1.2}
# Goals: objects in view from the start on the first walkway, among the crowd, then back to
# the lamp post passed on the way (in the object map since the first goal). The red door of
# earlier versions of this file was 85 m away behind two corners and never in view: the
# planner rightly refuses it, but the benchmark scores every goal by reaching its target, so
# an expected refusal counted as a failure; refusals are covered by tests/planning/test_goals.py.
goals:
  - text: go to the lamp post
    target: {instance_id: 34}  # grey lamp post 10 m ahead
  - text: take me to the door
    target: {instance_id: 19}  # teal door 18 m ahead-left
  - text: go back to the grey lamp post
    target: {instance_id: 34}  # 8 m behind the door, seen on the way there
