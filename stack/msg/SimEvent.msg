# A simulator event: a collision, an obstacle contact or a wheel over a curb edge.
std_msgs/Header header
string kind
string detail
geometry_msgs/Point position
uint32 count
