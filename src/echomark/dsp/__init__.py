"""Signal processing: matched filter, delay-and-sum beamforming, envelope, peak detection."""

from .beamform import DelayAndSum
from .grids import Directions, fan_2d, hemisphere_3d, parse_grid
from .matched_filter import matched_filter
from .peaks import Echo, find_echoes, smooth_energyscape

__all__ = [
    "DelayAndSum",
    "Directions",
    "Echo",
    "fan_2d",
    "find_echoes",
    "hemisphere_3d",
    "matched_filter",
    "parse_grid",
    "smooth_energyscape",
]
