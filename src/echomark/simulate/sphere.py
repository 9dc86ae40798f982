"""Exact (modal-series) backscatter of a rigid sphere: the textbook reference for the PO engine."""

from __future__ import annotations

import numpy as np
from scipy import special


def rigid_sphere_backscatter(ka, radius_m: float = 1.0) -> np.ndarray:
    """Far-field backscatter amplitude f (m) of a rigid sphere, from the exact modal series.

    ``p_scat = p_inc f exp(ikr) / r``; target strength is ``20 log10 |f|``. For ka >> 1, |f| -> a/2.

    f = (-i / k) sum_n (2n + 1) (-1)^n A_n,  A_n = -j_n'(ka) / h_n'(ka)   (exp(-i w t) convention)

    Examples
    --------
    >>> round(float(abs(rigid_sphere_backscatter(200.0)[0])), 2)
    0.5
    """
    ka = np.atleast_1d(np.asarray(ka, dtype=np.float64))
    out = np.empty(ka.shape, np.complex128)
    for i, x in enumerate(ka):
        n = np.arange(int(x + 4 * x ** (1 / 3) + 12))
        jp = special.spherical_jn(n, x, derivative=True)
        yp = special.spherical_yn(n, x, derivative=True)
        a_n = -jp / (jp + 1j * yp)
        k = x / radius_m
        out[i] = (-1j / k) * np.sum((2 * n + 1) * (-1.0) ** n * a_n)
    return out
