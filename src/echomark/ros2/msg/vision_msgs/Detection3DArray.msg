# vision_msgs/msg/Detection3DArray (ROS 2 Jazzy, vision_msgs 4.1): the detections of one measurement.
std_msgs/Header header
Detection3D[] detections
