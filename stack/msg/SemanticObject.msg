# A 3D object instance fused over several views (mapper -> planner).
uint32 id
string label
float32 score
geometry_msgs/Point position
geometry_msgs/Vector3 extent
float32[] embedding
uint32 n_observations
# detection frames in which it was in view, detected or not (0: unknown)
uint32 n_views
builtin_interfaces/Time last_seen
