"""Monostatic far-field target strength of a landmark, a rigid sphere or any mesh, by physical
optics: what ``echomark ts`` prints.

>>> import numpy as np
>>> from echomark.simulate.target_strength import target_strength
>>> r = target_strength("sphere", size_mm=20.0, freqs_hz=np.array([40e3]))
>>> abs(r["ts_db"][0] - r["exact_ts_db"][0]) < 1.0  # PO against the exact modal series
True
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..sensor.call import speed_of_sound
from .landmarks import PAPER_CUT, Dish
from .po import Scatterer, backscatter_far_field
from .sphere import rigid_sphere_backscatter
from .surfaces import Surface, sphere

KINDS = ("dish", "sphere", "mesh")


def target_strength(kind: str, *, freqs_hz: np.ndarray, size_mm: float | None = None, mesh=None,
                    mesh_units: str = "mm", incidence_deg: float = 0.0, orders: int | None = None,
                    element_mm: float = 1.5, cut: float = PAPER_CUT, backplate: bool = True,
                    temperature_c: float = 20.0) -> dict:
    """Target strength 20 log10 |f| (dB re 1 m) against frequency.

    Parameters
    ----------
    kind : "dish", "sphere" or "mesh"
    freqs_hz : array of positive frequencies
    size_mm : the dish's or sphere's radius (dish and sphere)
    mesh : a mesh file trimesh reads (STL, OBJ, PLY), in ``mesh_units``
    incidence_deg : angle from the object's axis, about the vertical
    orders : reflection orders (default 3 for dishes, which need the bowl's inner reflections, 1 otherwise)
    element_mm : the mesh element size of a dish
    cut, backplate : the dish's cut factor and whether it stands on its backplate
    temperature_c : the air (speed of sound)

    Returns
    -------
    dict with ``freq_hz``, ``ts_db``, ``incidence_deg``, ``orders``, ``object`` and, for the sphere,
    ``exact_ts_db`` (the modal series).
    """
    freqs = np.asarray(freqs_hz, dtype=np.float64)
    if freqs.ndim != 1 or freqs.size == 0 or not np.all(np.isfinite(freqs)) or freqs.min() <= 0:
        raise InputError("frequencies must be a non-empty list of positive numbers", "e.g. --freq-khz 20:80:1")
    if freqs.size > 20000:
        raise InputError(f"{freqs.size} frequencies are too many", "use a coarser step (at most 20,000 points)")
    if not np.isfinite(incidence_deg):
        raise InputError(f"incidence {incidence_deg} deg is not a number", "e.g. --incidence-deg 30")
    if orders is not None and not 1 <= orders <= 10:
        raise InputError(f"orders must be within 1..10, got {orders}", "e.g. --orders 3 (the dish's default)")
    if not (np.isfinite(element_mm) and 0.05 <= element_mm <= 50):
        raise InputError(f"element size {element_mm} mm is outside 0.05..50 mm", "e.g. --element-mm 1.5")
    c = speed_of_sound(temperature_c)
    extra = {}
    if kind in ("dish", "sphere"):
        if size_mm is None or not np.isfinite(size_mm) or size_mm <= 0:
            raise InputError(f"the {kind}'s radius must be a positive number of mm, got {size_mm}",
                             f"e.g. --{kind}-radius-mm 25")
    if kind == "dish":
        dish = Dish(radius_m=size_mm * 1e-3, cut=cut, backplate="disk" if backplate else None)
        scat = dish.scatterer(element_m=element_mm * 1e-3)
        orders = 3 if orders is None else orders
        obj = {"kind": "dish", **dish.to_dict()}
    elif kind == "sphere":
        a = size_mm * 1e-3
        lam = c / freqs.max()
        n_theta = max(60, int(np.ceil(np.pi * a / (lam / 12))))  # 12 elements per wavelength
        if n_theta > 2000:
            raise InputError(f"a sphere of radius {size_mm} mm at {freqs.max() / 1e3:.0f} kHz needs too fine a mesh",
                             "use a smaller sphere or lower frequencies")
        scat = Scatterer.from_surface(sphere(a, n_theta=n_theta, n_phi=2 * n_theta))
        orders = 1 if orders is None else orders
        obj = {"kind": "sphere", "radius_m": a}
        ka = 2 * np.pi * freqs / c * a
        extra["exact_ts_db"] = (20 * np.log10(np.abs(rigid_sphere_backscatter(ka, a)))).tolist()
    elif kind == "mesh":
        if mesh_units not in ("mm", "m"):
            raise InputError(f"mesh units must be mm or m, got {mesh_units!r}", "--mesh-units mm or m")
        surf = Surface.load(mesh, scale=1e-3 if mesh_units == "mm" else 1.0)
        orders = 1 if orders is None else orders
        scat = Scatterer.from_surface(surf, cavity_parts=(0,) if orders > 1 else (), ray_cast=surf.n_elements <= 20000)
        obj = {"kind": "mesh", "file": str(mesh), "n_triangles": int(surf.n_elements)}
    else:
        raise InputError(f"unknown object kind {kind!r}", f"use one of {', '.join(KINDS)}")
    a = np.deg2rad(incidence_deg)
    f = backscatter_far_field(scat, freqs, [np.cos(a), np.sin(a), 0.0], orders=orders, temperature_c=temperature_c)
    ts = 20 * np.log10(np.maximum(np.abs(f), 1e-30))
    return {"freq_hz": freqs.tolist(), "ts_db": ts.tolist(), "incidence_deg": float(incidence_deg), "orders": orders,
            "object": obj, **extra}
