# marine_acoustic_msgs/msg/PingInfo (marine_msgs 2.0).
float32 frequency
float32 sound_speed
float32[] tx_beamwidths
float32[] rx_beamwidths
