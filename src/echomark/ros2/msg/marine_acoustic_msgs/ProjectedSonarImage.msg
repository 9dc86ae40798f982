# marine_acoustic_msgs/msg/ProjectedSonarImage (marine_msgs 2.0): one ping's image, beams x ranges.
# Beam directions are unit vectors in the header's frame (z forward, x up).
std_msgs/Header header
PingInfo ping_info
geometry_msgs/Vector3[] beam_directions
float32[] ranges
SonarImageData image
