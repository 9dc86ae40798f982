# vision_msgs/msg/Detection3D (vision_msgs 4.1): one detected object.
std_msgs/Header header
ObjectHypothesisWithPose[] results
BoundingBox3D bbox
string id
