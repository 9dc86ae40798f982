# vision_msgs/msg/ObjectHypothesisWithPose (vision_msgs 4.1): a class hypothesis and the object's pose.
ObjectHypothesis hypothesis
geometry_msgs/PoseWithCovariance pose
