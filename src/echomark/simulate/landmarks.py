"""Dish landmarks as the simulator sees them: the catalogue's dish shapes
(:mod:`echomark.catalogue`: dimensions, frame, cut factor) with a triangle mesh and a PO
scatterer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..catalogue import PAPER_CUT, PAPER_RADII_MM, DishShape
from ..errors import InputError
from .po import Cavity, Scatterer
from .surfaces import Surface, revolve

__all__ = ["PAPER_CUT", "PAPER_RADII_MM", "Dish"]

INTERIOR, RIM, SHELL, PLATE_FRONT, PLATE_EDGE, PLATE_BACK = range(6)


@dataclass(frozen=True)
class Dish(DishShape):
    """A dish reflector (:class:`echomark.catalogue.DishShape`: the parameters and their checks)
    that can be meshed and scattered."""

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
