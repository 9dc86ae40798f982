"""The sensor: array geometry, emitted call, raw PDM format and recordings."""

from .call import Call, fm_sweep, load_call, speed_of_sound
from .geometry import ArrayGeometry, ertis_v3d1
from .pdm import decode_pdm
from .pdm_file import encode_pdm, read_pdm_file, write_pdm_file
from .recording import ChannelHealth, Recording, check_channels, load_recording, save_recording

__all__ = [
    "ArrayGeometry",
    "Call",
    "ChannelHealth",
    "Recording",
    "check_channels",
    "decode_pdm",
    "encode_pdm",
    "ertis_v3d1",
    "fm_sweep",
    "load_call",
    "load_recording",
    "read_pdm_file",
    "save_recording",
    "speed_of_sound",
    "write_pdm_file",
]
