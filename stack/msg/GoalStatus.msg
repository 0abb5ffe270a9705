# Progress and outcome of the current text goal (planner -> user).
uint8 PENDING=0
uint8 ACTIVE=1
uint8 SUCCEEDED=2
uint8 FAILED=3
uint8 CANCELLED=4
uint8 REFUSED=5
std_msgs/Header header
uint32 goal_id
string text
uint8 status
string reason
string target_label
geometry_msgs/Pose target_pose
float32 progress
float32 distance_remaining_m
