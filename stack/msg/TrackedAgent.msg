# A tracked (or ground-truth) pedestrian with a constant-velocity prediction.
uint32 id
geometry_msgs/Point position
geometry_msgs/Vector3 velocity
float32 radius
# Predicted positions at prediction_dt intervals, starting one step after the stamp.
float32 prediction_dt
geometry_msgs/Point[] prediction
