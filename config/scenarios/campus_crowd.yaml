description: "The 2x2 campus with 30 pedestrians; the robot follows the 340+ m outer loop."
world: campus
seed: 7
duration_s: 300
crowd: {count: 30}
route: {preset: outer_loop, speed_mps: 1.2}
# Goals: objects in view from the start on the first walkway, among the crowd. The red door is
# 85 m away behind two corners and never in view from here: without a map from an earlier run
# the planner must refuse it (a goal naming nothing known is never guessed).
goals:
  - text: go to the lamp post
    target: {instance_id: 34}  # grey lamp post 10 m ahead
  - text: take me to the door
    target: {instance_id: 19}  # teal door 18 m ahead-left
  - text: go to the red door
    target: {class: door, color: red}
