# echomark_msgs/msg/PdmFrame: one raw eRTIS measurement as the sensor sent it, so that a log replays.
# header.stamp: the host's wall clock when the frame arrived; header.frame_id: the sensor frame.
std_msgs/Header header
# the sensor's frame counter (the uint32 after the serial header)
uint32 index
# PDM clock rate (4.5 MHz on the eRTIS); one word per tick
float64 pdm_rate_hz
# microphones, one per bit of a word, least significant bit first
uint32 n_channels
# the microphone layout's name (echomark: "ertis_v3d1")
string layout
# air temperature used for the speed of sound, degC (NaN when unknown)
float32 temperature_c
# the PDM words, each a little-endian uint32 (4 bytes per word)
uint8[] words_le
