# vision_msgs/msg/BoundingBox3D (vision_msgs 4.1): a box about its centre pose, sizes in metres.
geometry_msgs/Pose center
geometry_msgs/Vector3 size
