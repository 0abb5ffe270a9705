std_msgs/Header header
TrackedAgent[] agents
