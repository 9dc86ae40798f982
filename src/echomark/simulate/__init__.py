"""Simulation of eRTIS measurements: point reflectors, physical-optics landmarks, propagation."""

from .landmarks import PAPER_RADII_MM, Dish
from .points import PointReflector, point_reflector_recording
from .po import Scatterer, backscatter_far_field, bistatic_near_field
from .propagation import absorption_db_per_m, propagation_factor
from .scene import Scene, SceneConfig, SceneRenderer, SensorModel, random_scene, render
from .sphere import rigid_sphere_backscatter
from .surfaces import Surface, disk, sphere

__all__ = [
    "PAPER_RADII_MM",
    "Dish",
    "PointReflector",
    "Scatterer",
    "Scene",
    "SceneConfig",
    "SceneRenderer",
    "SensorModel",
    "Surface",
    "absorption_db_per_m",
    "backscatter_far_field",
    "bistatic_near_field",
    "disk",
    "point_reflector_recording",
    "propagation_factor",
    "random_scene",
    "render",
    "rigid_sphere_backscatter",
    "sphere",
]
