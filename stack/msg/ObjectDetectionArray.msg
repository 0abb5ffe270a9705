# All open-vocabulary detections of one camera frame.
std_msgs/Header header
ObjectDetection[] detections
# The queries the frame was labelled against.
string[] vocabulary
