# vision_msgs/msg/ObjectHypothesis (vision_msgs 4.1): a class id and its probability.
string class_id
float64 score
