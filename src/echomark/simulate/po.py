"""Physical optics (Kirchhoff) scattering from rigid surfaces, iterated for multiple reflections.

Convention: exp(+j w t), as numpy's FFT (outgoing waves exp(-j k R)), so a transfer function
computed here multiplies a call's spectrum directly. Green's function G = exp(-j k R) / (4 pi R).

* First order: on a lit element the surface pressure is twice the incident pressure (a rigid
  surface reflects locally like a plane): ``p1 = 2 p_inc``.
* Radiation (Kirchhoff-Helmholtz for a rigid body): ``p(r) = sum_j p_s,j dG(r, r_j)/dn_j A_j``
  with ``dG/dn' = (j k + 1/R) G (R_hat . n')``, R_hat = (r - r') / R, n' the outward normal.
  With this sign an infinite plane returns exactly its image source (+1), and a disk's
  normal-incidence backscatter amplitude is k a^2 / 2.
* Multiple reflections (iterated PO): the field that order o-1 radiates onto another element of
  the same cavity is reflected again, ``p_o,j = 2 sum_i p_(o-1),i dG(r_j, r_i)/dn_i A_i`` over
  pairs that face each other; the surface pressure is the sum over orders. For a concave dish this
  is what makes it a retro-reflector: single-order PO misses most of the echo.

Visibility: an element is lit by a point (or a direction) when it faces it; surfaces may add an
occlusion test (the dish's aperture test, or brute-force ray casting for small meshes). Pairs in
the coupling are tested for facing only, so ``cavity`` groups must be free of internal occluders
(true of a spherical bowl: any two points inside see each other).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np

from ..errors import InputError
from ..sensor.call import speed_of_sound
from .surfaces import Surface


@numba.njit(parallel=True, fastmath=True, cache=True)
def _radiate(c, n, area, ps, points, k, atten):  # pragma: no cover - compiled
    # p(point) = sum_j ps_j (jk + 1/R) exp(-(jk + atten) R) / (4 pi R) (R_hat . n_j) A_j over elements
    # facing the point; atten: amplitude absorption in nepers per metre.
    P = points.shape[0]
    N = c.shape[0]
    out = np.zeros(P, np.complex128)
    for p in numba.prange(P):
        acc = 0j
        for j in range(N):
            dx = points[p, 0] - c[j, 0]
            dy = points[p, 1] - c[j, 1]
            dz = points[p, 2] - c[j, 2]
            proj = dx * n[j, 0] + dy * n[j, 1] + dz * n[j, 2]
            if proj <= 0.0 or ps[j] == 0:
                continue
            R = np.sqrt(dx * dx + dy * dy + dz * dz)
            g = np.exp(-(1j * k + atten) * R) / (4 * np.pi * R)
            acc += ps[j] * (1j * k + 1.0 / R) * g * (proj / R) * area[j]
        out[p] = acc
    return out


@numba.njit(fastmath=True, inline="always", cache=True)
def _pair(c, n, area, src, tgt, k, min_dist):  # pragma: no cover - compiled
    # 2 dG(r_tgt, r_src)/dn_src A_src for two elements that face each other, else 0.
    dx = c[tgt, 0] - c[src, 0]
    dy = c[tgt, 1] - c[src, 1]
    dz = c[tgt, 2] - c[src, 2]
    proj_s = dx * n[src, 0] + dy * n[src, 1] + dz * n[src, 2]
    proj_t = -(dx * n[tgt, 0] + dy * n[tgt, 1] + dz * n[tgt, 2])
    if proj_s <= 0.0 or proj_t <= 0.0:
        return 0j
    R = np.sqrt(dx * dx + dy * dy + dz * dz)
    if R < min_dist:
        return 0j
    kr = k * R
    w = 2.0 * (proj_s / (4 * np.pi * R * R)) * area[src]
    return complex(np.cos(kr), -np.sin(kr)) * complex(w / R, w * k)


@numba.njit(parallel=True, fastmath=True, cache=True)
def _couple(c, n, area, p, k, min_dist):  # pragma: no cover - compiled
    # q_j = 2 sum_i p_i dG(r_j, r_i)/dn_i A_i over i != j (one cavity), facing each other.
    N = c.shape[0]
    out = np.zeros(N, np.complex128)
    for j in numba.prange(N):
        acc = 0j
        for i in range(N):
            if i != j and p[i] != 0:
                acc += p[i] * _pair(c, n, area, i, j, k, min_dist)
        out[j] = acc
    return out


@numba.njit(parallel=True, cache=True)
def _occluded(origins, targets, tri, skip):  # pragma: no cover - compiled
    # Moller-Trumbore: is the segment origin[i] -> target (one point) blocked by any triangle
    # other than skip[i]? targets: (3,), tri: (M, 3, 3).
    N = origins.shape[0]
    M = tri.shape[0]
    out = np.zeros(N, np.bool_)
    for i in numba.prange(N):
        ox, oy, oz = origins[i, 0], origins[i, 1], origins[i, 2]
        dx, dy, dz = targets[0] - ox, targets[1] - oy, targets[2] - oz
        for m in range(M):
            if m == skip[i]:
                continue
            e1x = tri[m, 1, 0] - tri[m, 0, 0]
            e1y = tri[m, 1, 1] - tri[m, 0, 1]
            e1z = tri[m, 1, 2] - tri[m, 0, 2]
            e2x = tri[m, 2, 0] - tri[m, 0, 0]
            e2y = tri[m, 2, 1] - tri[m, 0, 1]
            e2z = tri[m, 2, 2] - tri[m, 0, 2]
            px = dy * e2z - dz * e2y
            py = dz * e2x - dx * e2z
            pz = dx * e2y - dy * e2x
            det = e1x * px + e1y * py + e1z * pz
            if abs(det) < 1e-18:
                continue
            inv = 1.0 / det
            tx, ty, tz = ox - tri[m, 0, 0], oy - tri[m, 0, 1], oz - tri[m, 0, 2]
            u = (tx * px + ty * py + tz * pz) * inv
            if u < 0.0 or u > 1.0:
                continue
            qx = ty * e1z - tz * e1y
            qy = tz * e1x - tx * e1z
            qz = tx * e1y - ty * e1x
            v = (dx * qx + dy * qy + dz * qz) * inv
            if v < 0.0 or u + v > 1.0:
                continue
            t = (e2x * qx + e2y * qy + e2z * qz) * inv
            if 1e-9 < t < 1.0 - 1e-9:
                out[i] = True
                break
    return out


@numba.njit(parallel=True, fastmath=True, cache=True)
def _bor_kernel(c, n, area, n_r, n_phi, k, min_dist):  # pragma: no cover - compiled
    # Coupling of a body-of-revolution grid (ring-major elements, n_phi per ring, rotationally
    # symmetric): K[j, i, d] = 2 dG(r_(j, d), r_(i, 0))/dn_i A_i, for target ring j at sector offset d.
    K = np.zeros((n_r, n_r, n_phi), np.complex128)
    for j in numba.prange(n_r):
        for i in range(n_r):
            for d in range(n_phi):
                if i != j or d != 0:
                    K[j, i, d] = _pair(c, n, area, i * n_phi, j * n_phi + d, k, min_dist)
    return K


@dataclass
class Cavity:
    """Elements that reflect onto each other: indices into the scatterer's arrays.

    ``n_rings`` and ``n_phi`` set (both > 0) mark a body-of-revolution grid: the elements are
    ring-major, ``n_phi`` equal sectors per ring, the same shape under every rotation by one
    sector about the axis. Its coupling is then a circular convolution over sectors, applied by
    FFT: n_rings^2 n_phi kernel values instead of (n_rings n_phi)^2.
    """

    index: np.ndarray
    n_rings: int = 0
    n_phi: int = 0

    @property
    def is_bor(self) -> bool:
        return self.n_rings > 0 and self.n_phi > 0


@dataclass
class Scatterer:
    """A surface prepared for PO: elements, cavities for multiple reflections, visibility.

    Build one with :meth:`from_surface` (any triangle mesh), or from element arrays directly
    (see ``Dish.scatterer``).

    Parameters
    ----------
    centroids, normals, areas : (N, 3), (N, 3), (N,)
    part : (N,) int, a label per element for the visibility test
    cavities : list of Cavity
    visibility : callable(point or None, direction or None, centroids) -> bool (N,), optional
        Occlusion beyond the back-face test.
    corners : (N, 3, 3), optional: triangles for brute-force ray casting (``ray_cast=True``).
    """

    centroids: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    part: np.ndarray
    cavities: list = field(default_factory=list)
    visibility: object = None
    corners: np.ndarray | None = None
    ray_cast: bool = False

    def __post_init__(self):
        self.centroids = np.ascontiguousarray(self.centroids, dtype=np.float64)
        self.normals = np.ascontiguousarray(self.normals, dtype=np.float64)
        self.areas = np.ascontiguousarray(self.areas, dtype=np.float64)
        self.part = np.asarray(self.part, dtype=np.int64)
        n = self.areas.size
        if self.centroids.shape != (n, 3) or self.normals.shape != (n, 3) or self.part.shape != (n,):
            raise InputError("scatterer arrays disagree in length",
                             "give centroids (N, 3), normals (N, 3), areas (N,) and part (N,) for the same N elements")
        self.element_size_m = float(np.sqrt(np.median(self.areas)) * 1.5)

    @classmethod
    def from_surface(cls, surface: Surface, *, cavity_parts=(), visibility=None, ray_cast: bool = False) -> "Scatterer":
        """Elements of a triangle mesh; each part in ``cavity_parts`` is one cavity (dense coupling)."""
        keep = surface.areas > 0
        part = surface.part[keep]
        cavities = [Cavity(np.flatnonzero(part == p)) for p in cavity_parts]
        return cls(surface.centroids[keep], surface.normals[keep], surface.areas[keep], part, cavities, visibility,
                   surface.corners[keep], ray_cast)

    def lit(self, point=None, direction=None) -> np.ndarray:
        """Elements that see ``point`` (or the far field along ``direction``)."""
        if point is not None:
            to = np.asarray(point, dtype=np.float64) - self.centroids
        else:
            to = np.broadcast_to(np.asarray(direction, dtype=np.float64), self.centroids.shape)
        mask = np.einsum("ij,ij->i", to, self.normals) > 0
        if self.visibility is not None:
            mask &= self.visibility(point, direction, self.centroids, self.part)
        elif self.ray_cast and self.corners is not None:
            target = np.asarray(point, dtype=np.float64) if point is not None else \
                self.centroids.mean(axis=0) + 1e3 * np.asarray(direction, dtype=np.float64)
            idx = np.flatnonzero(mask)
            occ = _occluded(self.centroids[idx], target, self.corners, idx)
            mask[idx[occ]] = False
        return mask

    def surface_pressure(self, p_inc: np.ndarray, k: float, orders: int) -> np.ndarray:
        """Total surface pressure (N,) or (N, B) from the incident pressure on the lit elements.

        ``p_inc`` may hold B incident fields as columns (one coupling kernel serves them all).
        """
        if orders < 1:
            raise InputError(f"orders must be at least 1, got {orders}",
                             "give orders >= 1 (--orders): 1 for a single reflection, 3 for dishes")
        total = 2.0 * np.asarray(p_inc, dtype=np.complex128)
        for cav in self.cavities:
            idx = cav.index
            p = total[idx].copy()
            if cav.is_bor:
                K = _bor_kernel(self.centroids[idx], self.normals[idx], self.areas[idx], cav.n_rings, cav.n_phi, k,
                                0.5 * self.element_size_m)
                Kf = np.fft.fft(K, axis=2)
                shape = p.shape
                for _ in range(orders - 1):
                    grid = p.reshape(cav.n_rings, cav.n_phi, -1)
                    pf = np.fft.fft(grid, axis=1)
                    qf = np.einsum("jim,imb->jmb", Kf, pf)
                    p = np.fft.ifft(qf, axis=1).reshape(shape)
                    total[idx] += p
            else:
                c, n, a = self.centroids[idx], self.normals[idx], self.areas[idx]
                for _ in range(orders - 1):
                    if p.ndim == 1:
                        p = _couple(c, n, a, p, k, 0.5 * self.element_size_m)
                    else:
                        p = np.stack([_couple(c, n, a, np.ascontiguousarray(col), k, 0.5 * self.element_size_m)
                                      for col in p.T], axis=1)
                    total[idx] += p
        return total


def backscatter_far_field(scatterer: Scatterer, freqs_hz, direction, *, orders: int = 3,
                          temperature_c: float = 20.0) -> np.ndarray:
    """Monostatic far-field backscatter amplitude f (m) toward unit ``direction`` (3,) or directions (D, 3).

    ``p_scat = p_inc f exp(-j k r) / r`` for a unit plane wave arriving from the direction; target
    strength is ``20 log10 |f|``. Returns (n_freqs,) or (n_freqs, D). All directions of one
    frequency share one coupling kernel.
    """
    u = np.atleast_2d(np.asarray(direction, dtype=np.float64))
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    c = speed_of_sound(temperature_c)
    lit = np.stack([scatterer.lit(direction=ud) for ud in u], axis=1)  # (N, D)
    phase = scatterer.centroids @ u.T
    cos = np.where(lit, scatterer.normals @ u.T, 0.0)
    freqs = np.atleast_1d(freqs_hz)
    out = np.empty((freqs.size, u.shape[0]), np.complex128)
    for i, f in enumerate(freqs):
        k = 2 * np.pi * f / c
        e = np.exp(1j * k * phase)
        ps = scatterer.surface_pressure(np.where(lit, e, 0), k, orders)
        out[i] = (1j * k / (4 * np.pi)) * np.sum(ps * cos * e * scatterer.areas[:, None], axis=0)
    return out[:, 0] if np.ndim(direction) == 1 else out


def backscatter_near_field(scatterer: Scatterer, freqs_hz, positions, *, orders: int = 3,
                           temperature_c: float = 20.0) -> np.ndarray:
    """Monostatic near-field backscatter: source and receiver together at each of ``positions`` (P, 3).

    Returns the "equivalent f" (n_freqs, P): ``p_scat = f_eq exp(-2jkr) / r^2`` for a unit point
    source at distance r = |position| from the local origin (no absorption). It tends to the
    far-field f as r grows; all positions of one frequency share one coupling kernel.
    """
    pos = np.atleast_2d(np.asarray(positions, dtype=np.float64))
    c = speed_of_sound(temperature_c)
    lit = np.stack([scatterer.lit(point=p) for p in pos], axis=1)  # (N, P)
    d = np.linalg.norm(scatterer.centroids[:, None, :] - pos[None, :, :], axis=2)  # (N, P)
    r = np.linalg.norm(pos, axis=1)
    freqs = np.atleast_1d(freqs_hz)
    out = np.empty((freqs.size, pos.shape[0]), np.complex128)
    for i, f in enumerate(freqs):
        k = 2 * np.pi * f / c
        ps = scatterer.surface_pressure(np.where(lit, np.exp(-1j * k * d) / d, 0), k, orders)
        ps = np.where(lit, ps, 0)  # the receiver sees what the source sees (monostatic)
        for j in range(pos.shape[0]):
            p = _radiate(scatterer.centroids, scatterer.normals, scatterer.areas, np.ascontiguousarray(ps[:, j]),
                         pos[j:j + 1], k, 0.0)[0]
            out[i, j] = p * r[j] ** 2 * np.exp(2j * k * r[j])
    return out


def bistatic_near_field(scatterer: Scatterer, freqs_hz, source, receivers, *, orders: int = 3,
                        temperature_c: float = 20.0, humidity_pct: float = 50.0, absorption: bool = True,
                        receiver_visibility_from=None) -> np.ndarray:
    """Scattered pressure at ``receivers`` (P, 3) for a unit point source at ``source`` (3,).

    Unit source: free-field pressure exp(-j k R) / R (1 Pa at 1 m), with ISO 9613-1 absorption on
    the paths to and from every element (unless ``absorption=False``). Exact distances from every
    element to the source and to every receiver (spherical wavefronts: the sensor may be in the
    near field of the object). Receiver occlusion is evaluated once, from
    ``receiver_visibility_from`` (default the receivers' centroid): the receivers of one array
    see the object alike. Returns (n_freqs, P) complex.
    """
    src = np.asarray(source, dtype=np.float64)
    rcv = np.atleast_2d(np.asarray(receivers, dtype=np.float64))
    c = speed_of_sound(temperature_c)
    lit_src = scatterer.lit(point=src)
    vis_pt = rcv.mean(axis=0) if receiver_visibility_from is None else np.asarray(receiver_visibility_from)
    seen = scatterer.lit(point=vis_pt) if scatterer.visibility is not None or scatterer.ray_cast else None
    from .propagation import absorption_db_per_m

    d = np.linalg.norm(scatterer.centroids - src, axis=1)
    freqs = np.atleast_1d(freqs_hz)
    out = np.empty((freqs.size, rcv.shape[0]), np.complex128)
    for i, f in enumerate(freqs):
        k = 2 * np.pi * f / c
        atten = absorption_db_per_m(f, temperature_c=temperature_c, humidity_pct=humidity_pct) / 8.686 \
            if absorption else 0.0
        p_inc = np.where(lit_src, np.exp(-(1j * k + atten) * d) / d, 0)
        ps = scatterer.surface_pressure(p_inc, k, orders)
        if seen is not None:
            ps = np.where(seen, ps, 0)
        out[i] = _radiate(scatterer.centroids, scatterer.normals, scatterer.areas, ps, rcv, k, float(atten))
    return out
