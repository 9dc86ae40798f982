"""Features of an echo: the gammatone cochleogram, and its context (direction, range, SNR)."""

from .cochleogram import CochleogramConfig, cochleogram, cochleograms
from .context import (CONTEXT_FEATURES, CONTEXT_SETS, N_CONTEXT, PLANE_WAVE_FEATURES, SEPARATED_FEATURES,
                      context_of_echoes, context_of_rows, echo_context)
from .gammatone import GammatoneBank, erb_bandwidth, erb_centre_frequencies, erb_rate

__all__ = ["CONTEXT_FEATURES", "CONTEXT_SETS", "PLANE_WAVE_FEATURES", "SEPARATED_FEATURES", "CochleogramConfig",
           "N_CONTEXT", "context_of_echoes", "context_of_rows", "echo_context", "GammatoneBank", "cochleogram",
           "cochleograms", "erb_bandwidth", "erb_centre_frequencies", "erb_rate"]
