"""Dish landmarks: spherical caps with tapered rims on a backplate, the paper's ten classes.

Reading of the cut factor (kept a parameter): the cap is cut from a sphere of radius R at depth
``h = c R`` below its rim plane, so the opening half-angle is ``acos(1 - c)`` (70.1 deg for
c = 0.66) and the opening radius ``R sin(alpha)`` (0.94 R).

Local frame: the axis of the dish is +x, out of the opening (toward the sensor at orientation 0);
the opening (rim) plane is x = 0; y left, z up. The bowl stands on the backplate: its outer
shell is sunk ``shell_thickness`` into the plate's front face.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..errors import InputError
from ..schema import DISH_RADII_MM
from .po import Cavity, Scatterer
from .surfaces import Surface, revolve

#: sphere radii of the paper's ten classes
PAPER_RADII_MM = DISH_RADII_MM  # the classes' radii (echomark.schema)
PAPER_CUT = 0.66

INTERIOR, RIM, SHELL, PLATE_FRONT, PLATE_EDGE, PLATE_BACK = range(6)


@dataclass(frozen=True)
class Dish:
    """A dish reflector.

    Parameters
    ----------
    radius_m : sphere radius R
    cut : cut factor c in (0, 1]: cap depth c R
    shell_thickness_m : wall thickness
    rim_taper_m : height of the chamfer from the inner rim edge down to the outer shell (0: flat rim)
    backplate : "disk", "square" or None
    plate_size_m : plate radius (disk) or half side (square); default opening radius + 10 mm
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
                             f"give plate_size_m above {self.outer_radius_m:.4f} m, or None (opening radius + 10 mm)")
        if self.rim_taper_m >= self.depth_m:
            raise InputError(f"rim taper {self.rim_taper_m} m is deeper than the dish ({self.depth_m:.4f} m)",
                             f"give rim_taper_m below {self.depth_m:.4f} m, or a larger radius_m (--radius-mm) "
                             "or cut (--cut)")

    @classmethod
    def paper(cls, radius_mm: float, **kw) -> "Dish":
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

    def surface(self, *, element_m: float = 1.0e-3) -> Surface:
        """Triangle mesh (local frame), parts INTERIOR, RIM, SHELL, PLATE_FRONT, PLATE_EDGE, PLATE_BACK."""
        if element_m <= 0:
            raise InputError("element size must be positive",
                             "give element_m > 0 in metres (--element-mm in mm), e.g. 0.0005")
        R, t, alpha = self.radius_m, self.shell_thickness_m, self.opening_half_angle_rad
        xc = self.sphere_centre_x_m
        centre = np.array([xc, 0.0, 0.0])
        n_phi = max(24, int(np.ceil(2 * np.pi * self.opening_radius_m / element_m)))
        parts = []
        # interior: theta from the bottom (0) to the rim (alpha); normals toward the sphere centre
        n_th = max(6, int(np.ceil(R * alpha / element_m)))
        th = np.linspace(0, alpha, n_th + 1)
        inner = revolve(xc - R * np.cos(th), R * np.sin(th), n_phi, part=INTERIOR)
        parts.append(_orient(inner, centre, toward=True))
        # rim chamfer: inner edge (0, a) to the outer shell at x = -taper (a flat ring if taper 0)
        r_out = R + t
        x_meet = -self.rim_taper_m
        rho_meet = self.outer_radius_m
        rim = revolve([0.0, x_meet], [self.opening_radius_m, rho_meet], n_phi, part=RIM)
        parts.append(_orient(rim, centre, toward=False))
        # outer shell from the chamfer down to the plate's front face
        x_plate = self.plate_front_x_m if self.backplate else xc - r_out
        th_meet = np.arccos(np.clip((xc - x_meet) / r_out, -1, 1))
        th_plate = np.arccos(np.clip((xc - x_plate) / r_out, -1, 1))
        n_sh = max(4, int(np.ceil(r_out * (th_meet - th_plate) / element_m)))
        ths = np.linspace(th_meet, th_plate, n_sh + 1)
        shell = revolve(xc - r_out * np.cos(ths), r_out * np.sin(ths), n_phi, part=SHELL)
        parts.append(_orient(shell, centre, toward=False))
        if self.backplate == "disk":
            rho_in = r_out * np.sin(th_plate)
            B = self.plate_size_m or self.outer_radius_m + 10e-3
            n_ring = max(3, int(np.ceil((B - rho_in) / element_m)))
            n_phi_p = max(n_phi, int(np.ceil(2 * np.pi * B / element_m)))
            front = revolve(np.full(n_ring + 1, x_plate), np.linspace(rho_in, B, n_ring + 1), n_phi_p, part=PLATE_FRONT)
            parts.append(_orient_dir(front, np.array([1.0, 0, 0])))
            T = self.plate_thickness_m
            edge = revolve([x_plate, x_plate - T], [B, B], n_phi_p, part=PLATE_EDGE)
            parts.append(_orient(edge, np.array([x_plate, 0, 0]), toward=False))
            back = revolve(np.full(n_ring + 1, x_plate - T), np.linspace(0, B, n_ring + 1), n_phi_p, part=PLATE_BACK)
            parts.append(_orient_dir(back, np.array([-1.0, 0, 0])))
        elif self.backplate == "square":
            parts.extend(_square_plate(self, x_plate, r_out * np.sin(th_plate), element_m))
        return Surface.concatenate(parts)

    def scatterer(self, *, element_m: float = 1.5e-3) -> Scatterer:
        """The PO scatterer: multiple reflections inside the bowl, the bowl's aperture shadowing it.

        The interior is a body-of-revolution grid of spherical-zone quads (exact areas, normals at
        the sphere centre) so that its coupling runs by FFT over sectors; rim, shell and plate are
        the mesh's triangles.
        """
        R, alpha = self.radius_m, self.opening_half_angle_rad
        n_r = max(6, int(np.ceil(R * alpha / element_m)))
        n_phi = max(24, int(np.ceil(2 * np.pi * self.opening_radius_m / element_m)))
        th = np.linspace(0.0, alpha, n_r + 1)
        th_c = 0.5 * (th[:-1] + th[1:])
        phi = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi
        tt, pp = np.meshgrid(th_c, phi, indexing="ij")
        xc = self.sphere_centre_x_m
        cen = np.stack([xc - R * np.cos(tt), R * np.sin(tt) * np.cos(pp), R * np.sin(tt) * np.sin(pp)], -1).reshape(-1, 3)
        nrm = (np.array([xc, 0, 0]) - cen) / R
        area = np.repeat(R**2 * (np.cos(th[:-1]) - np.cos(th[1:])) * 2 * np.pi / n_phi, n_phi)
        rest = self.surface(element_m=element_m)
        rest = rest.select((rest.part != INTERIOR) & (rest.areas > 0))
        centroids = np.vstack([cen, rest.centroids])
        normals = np.vstack([nrm, rest.normals])
        areas = np.concatenate([area, rest.areas])
        part = np.concatenate([np.full(area.size, INTERIOR), rest.part])
        cavity = Cavity(np.arange(area.size), n_rings=n_r, n_phi=n_phi)
        return Scatterer(centroids, normals, areas, part, [cavity], _DishVisibility(self))


class _DishVisibility:
    """Occlusion for a dish: interior elements see out through the opening only; the plate's front
    face is shadowed by the bowl; the rest only needs to face the point (back-face test)."""

    def __init__(self, dish: Dish):
        self.dish = dish

    def __call__(self, point, direction, centroids, part):
        d = self.dish
        ok = np.ones(len(centroids), bool)
        if point is not None:
            ray = np.asarray(point)[None, :] - centroids
        else:
            ray = np.broadcast_to(np.asarray(direction), centroids.shape)
        inner = part == INTERIOR
        if inner.any():
            p, r = centroids[inner], ray[inner]
            with np.errstate(divide="ignore", invalid="ignore"):
                s = -p[:, 0] / r[:, 0]  # where the ray crosses the opening plane x = 0
            hit = p + s[:, None] * r
            through = (r[:, 0] > 0) & (np.hypot(hit[:, 1], hit[:, 2]) <= d.opening_radius_m)
            ok[inner] = through
        front = part == PLATE_FRONT
        if front.any():
            ok[front] = ~_hits_sphere(centroids[front], ray[front], np.array([d.sphere_centre_x_m, 0, 0]),
                                      d.radius_m + d.shell_thickness_m, x_max=0.0)
        return ok


def _hits_sphere(origins, rays, centre, radius, *, x_max):
    """Does the ray from each origin cross the sphere (the part of it with x <= x_max) ahead?"""
    o = origins - centre
    a = np.einsum("ij,ij->i", rays, rays)
    b = 2 * np.einsum("ij,ij->i", o, rays)
    cc = np.einsum("ij,ij->i", o, o) - radius**2
    disc = b * b - 4 * a * cc
    out = np.zeros(len(origins), bool)
    ok = disc > 0
    sq = np.sqrt(np.where(ok, disc, 0))
    for sign in (-1, 1):
        s = (-b + sign * sq) / (2 * a)
        x = origins[:, 0] + s * rays[:, 0]
        out |= ok & (s > 1e-9) & (x <= x_max)
    return out


def _orient(s: Surface, centre, *, toward: bool) -> Surface:
    c, n = s.centroids, s.normals
    dot = np.einsum("ij,ij->i", n, centre - c)
    bad = dot < 0 if toward else dot > 0
    faces = s.faces.copy()
    faces[bad] = faces[bad][:, ::-1]
    return Surface(s.vertices, faces, s.part)


def _orient_dir(s: Surface, direction) -> Surface:
    bad = s.normals @ direction < 0
    faces = s.faces.copy()
    faces[bad] = faces[bad][:, ::-1]
    return Surface(s.vertices, faces, s.part)


def _square_plate(d: Dish, x_plate, rho_in, element_m):
    """A square plate (half side S) with a round hole of radius rho_in for the bowl, as triangles."""
    from scipy.spatial import Delaunay

    S = d.plate_size_m or d.outer_radius_m + 10e-3
    T = d.plate_thickness_m
    n = int(np.ceil(2 * S / element_m))
    g = np.linspace(-S, S, n + 1)
    yy, zz = np.meshgrid(g, g)
    pts = np.column_stack([yy.ravel(), zz.ravel()])
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) > rho_in + 0.5 * element_m]
    ring = np.linspace(0, 2 * np.pi, max(24, int(np.ceil(2 * np.pi * rho_in / element_m))), endpoint=False)
    pts = np.vstack([pts, rho_in * np.column_stack([np.cos(ring), np.sin(ring)])])
    tri = Delaunay(pts).simplices
    cen = pts[tri].mean(axis=1)
    tri = tri[np.hypot(cen[:, 0], cen[:, 1]) > rho_in]
    v = np.column_stack([np.full(len(pts), x_plate), pts])
    front = _orient_dir(Surface(v, tri, np.full(len(tri), PLATE_FRONT)), np.array([1.0, 0, 0]))
    vb = np.column_stack([np.full(len(pts), x_plate - T), pts])
    back = _orient_dir(Surface(vb, tri, np.full(len(tri), PLATE_BACK)), np.array([-1.0, 0, 0]))
    return [front, back]
