"""Features of an echo: the gammatone cochleogram."""

from .cochleogram import CochleogramConfig, cochleogram, cochleograms
from .gammatone import GammatoneBank, erb_bandwidth, erb_centre_frequencies, erb_rate

__all__ = ["CochleogramConfig", "GammatoneBank", "cochleogram", "cochleograms", "erb_bandwidth", "erb_centre_frequencies", "erb_rate"]
