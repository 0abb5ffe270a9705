# One open-vocabulary detection in a camera image (perception -> mapper).
uint32 id
string label
float32 score
# Bounding box in pixels, [x_min, y_min, x_max, y_max) in the full image.
int32 x_min
int32 y_min
int32 x_max
int32 y_max
# Binary mask (mono8, 0 or 255) cropped to the bounding box.
sensor_msgs/Image mask
# Region embedding in the text-encoder space, L2-normalised; empty when not available.
float32[] embedding
