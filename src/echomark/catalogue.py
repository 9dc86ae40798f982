"""The landmark catalogue: what each class is as an object, its dimensions.

The class taxonomy (names, radii) is :mod:`echomark.schema`'s; here is the dish each class
names, for any layer that needs its size (the simulator meshes it, a ROS 2 message boxes it).
The simulator's :class:`echomark.simulate.Dish` is this shape with its mesh and scatterer.

Reading of the cut factor: the cap is cut from a sphere of radius R at depth ``h = c R`` below
its rim plane, so the opening half-angle is ``acos(1 - c)`` (70.1 deg for c = 0.66) and the
opening radius ``R sin(alpha)`` (0.94 R).

Local frame: the axis of the dish is +x, out of the opening (toward the sensor at orientation 0);
the opening (rim) plane is x = 0; y left, z up. The bowl stands on the backplate: its outer
shell is sunk ``shell_thickness`` into the plate's front face.

>>> d = DishShape.paper(30)
>>> round(d.depth_m, 4), round(float(d.opening_radius_m), 4)
(0.0198, 0.0282)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .errors import InputError
from .schema import DISH_RADII_MM

#: sphere radii of the paper's ten classes (the classes' own, echomark.schema)
PAPER_RADII_MM = DISH_RADII_MM
#: the paper's cut factor: every class is this deep a cap of its sphere
PAPER_CUT = 0.66


@dataclass(frozen=True)
class DishShape:
    """A dish reflector's dimensions.

    Parameters
    ----------
    radius_m : sphere radius R
    cut : cut factor c in (0, 1]: cap depth c R
    shell_thickness_m : wall thickness
    rim_taper_m : height of the chamfer from the inner rim edge down to the outer shell (0: flat rim)
    backplate : "disk", "square" or None
    plate_size_m : plate radius (disk) or half side (square); default outer radius + 10 mm
    plate_thickness_m : plate thickness
    """

    radius_m: float
    cut: float = PAPER_CUT
    shell_thickness_m: float = 1.5e-3
    rim_taper_m: float = 2.0e-3
    backplate: str | None = "disk"
    plate_size_m: float | None = None
    plate_thickness_m: float = 3.0e-3

    def __post_init__(self):
        if not (np.isfinite(self.radius_m) and self.radius_m > 0):
            raise InputError(f"dish radius must be positive, got {self.radius_m} m",
                             "give radius_m > 0 in metres (--radius-mm in mm), e.g. 0.025; the paper's are 10-55 mm")
        if not 0 < self.cut <= 1:
            raise InputError(f"cut factor must be within (0, 1], got {self.cut}", "0.66 is the paper's")
        for name in ("shell_thickness_m", "rim_taper_m", "plate_thickness_m"):
            if getattr(self, name) < 0:
                raise InputError(f"{name} must not be negative, got {getattr(self, name)}",
                                 f"give {name} >= 0 in metres, e.g. 0.002 (2 mm)")
        if self.shell_thickness_m <= 0:
            raise InputError("shell_thickness_m must be positive",
                             "give shell_thickness_m > 0, e.g. 0.0015 (1.5 mm, the default)")
        if self.backplate not in (None, "disk", "square"):
            raise InputError(f"backplate must be 'disk', 'square' or None, got {self.backplate!r}",
                             "use backplate='disk' (default), 'square' (--square-plate) or None (--no-backplate)")
        if self.plate_size_m is not None and self.plate_size_m <= self.outer_radius_m:
            raise InputError(f"plate_size_m {self.plate_size_m} does not reach beyond the dish "
                             f"({self.outer_radius_m:.4f} m)",
                             f"give plate_size_m above {self.outer_radius_m:.4f} m, or None (outer radius + 10 mm)")
        if self.rim_taper_m >= self.depth_m:
            raise InputError(f"rim taper {self.rim_taper_m} m is deeper than the dish ({self.depth_m:.4f} m)",
                             f"give rim_taper_m below {self.depth_m:.4f} m, or a larger radius_m (--radius-mm) "
                             "or cut (--cut)")

    @classmethod
    def paper(cls, radius_mm: float, **kw):
        """One of the paper's classes (R = 10..55 mm, c = 0.66); other parameters as given."""
        return cls(radius_m=radius_mm * 1e-3, **kw)

    @property
    def depth_m(self) -> float:
        return self.cut * self.radius_m

    @property
    def opening_half_angle_rad(self) -> float:
        return float(np.arccos(1 - self.cut))

    @property
    def opening_radius_m(self) -> float:
        return self.radius_m * np.sin(self.opening_half_angle_rad)

    @property
    def sphere_centre_x_m(self) -> float:
        return self.radius_m - self.depth_m

    @property
    def outer_radius_m(self) -> float:
        """Radius of the outer shell where the rim chamfer meets it."""
        x = -self.rim_taper_m
        r_out = self.radius_m + self.shell_thickness_m
        return float(np.sqrt(max(r_out**2 - (self.sphere_centre_x_m - x) ** 2, 0.0)))

    @property
    def plate_front_x_m(self) -> float:
        return -self.depth_m  # the outer shell (bottom at -h - t) is sunk t into the plate

    def to_dict(self) -> dict:
        return asdict(self)
