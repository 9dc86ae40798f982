"""Simulation of eRTIS measurements."""

from .points import PointReflector, point_reflector_recording

__all__ = ["PointReflector", "point_reflector_recording"]
