"""Scattering surfaces as triangle meshes: elements (centroid, outward normal, area) for physical optics.

Normals point out of the body, into the air. Generators here build the reference shapes (sphere,
flat disk) and surfaces of revolution from a meridian profile, which is how the dish landmarks are
made (``landmarks.py``). Any mesh file trimesh reads (STL, OBJ, PLY, ...) is accepted too.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class Surface:
    """A triangulated surface.

    Attributes
    ----------
    vertices : (V, 3) metres
    faces : (N, 3) vertex indices, counter-clockwise seen from the air (right-hand normal outward)
    part : (N,) int
        Which part each triangle belongs to (meaning set by the maker, e.g. dish interior = 0).
    """

    vertices: np.ndarray
    faces: np.ndarray
    part: np.ndarray = field(default=None)

    def __post_init__(self):
        v = np.asarray(self.vertices, dtype=np.float64)
        f = np.asarray(self.faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
            raise InputError(f"a surface needs vertices (V, 3) and faces (N, 3), got {v.shape} and {f.shape}",
                             "pass vertices as a (V, 3) array of points and faces as a non-empty (N, 3) index array")
        if f.min() < 0 or f.max() >= len(v):
            raise InputError("face indices out of range",
                             f"keep every face index within 0..{len(v) - 1}, one per vertex given")
        part = np.zeros(len(f), np.int64) if self.part is None else np.asarray(self.part, np.int64)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        object.__setattr__(self, "part", part)

    @property
    def n_elements(self) -> int:
        return self.faces.shape[0]

    @property
    def corners(self) -> np.ndarray:
        """(N, 3, 3): the three corners of each triangle."""
        return self.vertices[self.faces]

    @property
    def centroids(self) -> np.ndarray:
        return self.corners.mean(axis=1)

    @property
    def _cross(self) -> np.ndarray:
        c = self.corners
        return np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])

    @property
    def areas(self) -> np.ndarray:
        return 0.5 * np.linalg.norm(self._cross, axis=1)

    @property
    def normals(self) -> np.ndarray:
        x = self._cross
        n = np.linalg.norm(x, axis=1, keepdims=True)
        return x / np.where(n > 0, n, 1.0)

    def select(self, mask) -> "Surface":
        """The triangles where ``mask`` holds (vertices kept as they are)."""
        mask = np.asarray(mask, bool)
        return Surface(self.vertices, self.faces[mask], self.part[mask])

    def transformed(self, rotation=np.eye(3), translation=np.zeros(3)) -> "Surface":
        """``R v + t`` for every vertex."""
        return Surface(self.vertices @ np.asarray(rotation).T + np.asarray(translation), self.faces, self.part)

    @staticmethod
    def concatenate(surfaces) -> "Surface":
        verts, faces, parts, off = [], [], [], 0
        for s in surfaces:
            verts.append(s.vertices)
            faces.append(s.faces + off)
            parts.append(s.part)
            off += len(s.vertices)
        return Surface(np.vstack(verts), np.vstack(faces), np.concatenate(parts))

    def to_trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def export(self, path, *, scale: float = 1000.0) -> None:
        """Write the mesh (STL, OBJ, PLY, ...: by extension), in millimetres by default (3D printing)."""
        mesh = self.to_trimesh()
        mesh.apply_scale(scale)
        mesh.export(str(path))

    @classmethod
    def load(cls, path, *, scale: float = 1e-3) -> "Surface":
        """Read a mesh file through trimesh; coordinates are multiplied by ``scale`` (default mm -> m).

        Refused with an :class:`~echomark.errors.InputError` naming the file: a file trimesh cannot
        read, one with no triangles, non-finite coordinates, or no area (every triangle collapsed
        to a line or a point: nothing to scatter from).
        """
        import trimesh

        path = Path(path)
        src = str(path)
        if not path.exists():
            raise InputError("mesh file not found", "check the path; give an existing STL, OBJ or PLY file", src)
        if not path.is_file():
            raise InputError("not a regular file", "give an STL, OBJ or PLY file", src)
        fix = "give a valid STL, OBJ or PLY file"
        try:
            raw = path.read_bytes()
        except OSError as exc:
            raise InputError(f"cannot read the mesh file ({exc.strerror})", "check the path and its permissions",
                             src) from None
        ext = path.suffix.lower().lstrip(".")
        problem = _not_a_mesh(raw, ext)
        if problem:
            raise InputError(f"not a readable mesh: {problem}", fix, src)
        try:
            mesh = trimesh.load(trimesh.util.wrap_as_stream(raw), file_type=ext or None, force="mesh")
        except Exception as exc:  # trimesh raises many kinds on bad files  # noqa: BLE001
            raise InputError(f"not a readable mesh ({type(exc).__name__}: {str(exc)[:120]})", fix, src) from None
        if not hasattr(mesh, "faces") or len(mesh.faces) == 0:
            raise InputError("the mesh has no triangles", "export a triangulated surface (not a point cloud or lines)",
                             source=src)
        vertices = np.asarray(mesh.vertices, dtype=np.float64) * scale
        if not np.all(np.isfinite(vertices)):
            raise InputError("the mesh has vertices at NaN or infinity", "repair or re-export the mesh", src)
        surf = cls(vertices, np.asarray(mesh.faces))
        area = float(surf.areas.sum())
        if not area > 0:
            raise InputError(f"the mesh has no area: its {surf.n_elements} triangle(s) are collapsed to lines or "
                             "points", "export the solid's surface (check the export's units and scale)", src)
        return surf


#: text mesh formats: trimesh decodes them as UTF-8, and for anything else falls back on a
#: charset detector that may not be installed (hiding that the file is simply not a mesh)
_TEXT_FORMATS = ("obj", "off", "stl")


def _not_a_mesh(raw: bytes, ext: str) -> str | None:
    """Why ``raw`` cannot be a mesh of type ``ext``, for what can be told before parsing; else None."""
    if not raw:
        return "the file is empty"
    if ext == "stl":
        # binary STL: an 80-byte header, a uint32 triangle count, 50 bytes per triangle
        if len(raw) >= 84:
            n = int.from_bytes(raw[80:84], "little")
            if len(raw) == 84 + 50 * n:
                return None
        if not raw.lstrip()[:5].lower() == b"solid":
            return (f"neither a binary STL ({len(raw)} bytes do not match the triangle count of its header) "
                    "nor an ASCII STL (which starts with 'solid')")
    if ext in _TEXT_FORMATS:
        try:
            raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            return f"a text {ext.upper()} must be UTF-8 (or ASCII) text, byte {exc.start} is not"
    return None


def revolve(profile_x, profile_rho, n_phi: int, *, part: int = 0) -> Surface:
    """Surface of revolution about the x axis of a meridian polyline (x_k, rho_k), k = 0..K.

    The outward normal is on the right of the profile's direction of travel when looking at the
    (x, rho) half-plane with x to the right and rho up... in practice: walk the profile so that
    the air is on the left of (dx, drho). Points with rho = 0 become a single apex vertex.
    """
    x = np.asarray(profile_x, dtype=np.float64)
    rho = np.asarray(profile_rho, dtype=np.float64)
    if x.shape != rho.shape or x.ndim != 1 or x.size < 2 or np.any(rho < 0):
        raise InputError("a profile needs matching 1-D x and rho >= 0 with at least two points",
                         "give profile_x and profile_rho as 1-D arrays of equal length >= 2, every rho >= 0")
    phi = 2 * np.pi * np.arange(n_phi) / n_phi
    verts, index = [], []
    for xk, rk in zip(x, rho):
        if rk == 0:
            index.append([len(verts)] * n_phi)
            verts.append((xk, 0.0, 0.0))
        else:
            index.append(list(range(len(verts), len(verts) + n_phi)))
            verts.extend((xk, rk * np.cos(p), rk * np.sin(p)) for p in phi)
    faces = []
    for k in range(x.size - 1):
        a, b = index[k], index[k + 1]
        for j in range(n_phi):
            j1 = (j + 1) % n_phi
            tri1 = (a[j], b[j], b[j1])
            tri2 = (a[j], b[j1], a[j1])
            for t in (tri1, tri2):
                if len(set(t)) == 3:
                    faces.append(t)
    surf = Surface(np.array(verts), np.array(faces), np.full(len(faces), part))
    return surf


def sphere(radius_m: float, *, n_theta: int = 90, n_phi: int = 180) -> Surface:
    """A sphere centred at the origin (polar axis x)."""
    if radius_m <= 0:
        raise InputError(f"sphere radius must be positive, got {radius_m}",
                         "give radius_m in metres above 0, e.g. 0.025")
    t = np.linspace(np.pi, 0, n_theta + 1)
    return _oriented(revolve(radius_m * np.cos(t), radius_m * np.sin(t), n_phi), outward_from=np.zeros(3))


def disk(radius_m: float, *, n_rings: int = 60, n_phi: int = 180) -> Surface:
    """A flat disk in the plane x = 0, normal +x, radius ``radius_m`` (one-sided)."""
    if radius_m <= 0:
        raise InputError(f"disk radius must be positive, got {radius_m}",
                         "give radius_m in metres above 0, e.g. 0.025")
    rho = np.linspace(0, radius_m, n_rings + 1)
    s = revolve(np.zeros_like(rho), rho, n_phi)
    return _flip_to(s, np.array([1.0, 0, 0]))


def _oriented(s: Surface, *, outward_from: np.ndarray) -> Surface:
    """Flip triangles whose normal points toward ``outward_from`` (for star-shaped closed shapes)."""
    n, c = s.normals, s.centroids
    bad = np.einsum("ij,ij->i", n, c - outward_from) < 0
    faces = s.faces.copy()
    faces[bad] = faces[bad][:, ::-1]
    return Surface(s.vertices, faces, s.part)


def _flip_to(s: Surface, direction: np.ndarray) -> Surface:
    bad = s.normals @ direction < 0
    faces = s.faces.copy()
    faces[bad] = faces[bad][:, ::-1]
    return Surface(s.vertices, faces, s.part)


def cylinder(radius_m: float, length_m: float, *, element_m: float = 1.5e-3, caps: bool = True) -> Surface:
    """A closed circular cylinder along the x axis, centred at the origin."""
    if radius_m <= 0 or length_m <= 0:
        raise InputError(f"cylinder radius and length must be positive, got {radius_m}, {length_m}",
                         "give radius_m and length_m in metres above 0, e.g. 0.02 and 0.8")
    n_phi = max(16, int(np.ceil(2 * np.pi * radius_m / element_m)))
    n_len = max(2, int(np.ceil(length_m / element_m)))
    h = length_m / 2
    x = [-h] * 0 + list(np.linspace(-h, h, n_len + 1))
    rho = [radius_m] * (n_len + 1)
    if caps:
        n_cap = max(2, int(np.ceil(radius_m / element_m)))
        x = [-h] * n_cap + x + [h] * n_cap
        rho = list(np.linspace(0, radius_m, n_cap + 1)[:-1]) + rho + list(np.linspace(radius_m, 0, n_cap + 1)[1:])
    return _oriented(revolve(np.array(x), np.array(rho), n_phi), outward_from=np.zeros(3))
