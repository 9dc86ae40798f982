"""Trajectory errors: absolute trajectory error (ATE) and relative pose error (RPE).

ATE is the RMS of the position errors; "aligned" first applies the rigid motion (rotation and
translation, no scale) that best maps the estimate onto the truth (Umeyama 1991; Sturm et al.
2012, the TUM benchmark's definition). RPE is the RMS of the translation error of the motion
between poses ``delta`` steps apart.

>>> import numpy as np
>>> t = np.stack([np.arange(5.0), np.zeros(5)], 1)
>>> round(ate(t + [0.0, 0.1], t), 3), round(ate(t + [0.0, 0.1], t, align=True), 3)
(0.1, 0.0)
"""

from __future__ import annotations

import numpy as np


def align_rigid(est_xy: np.ndarray, truth_xy: np.ndarray) -> np.ndarray:
    """``est_xy`` moved by the rotation and translation that best fit it onto ``truth_xy``."""
    a, b = np.asarray(est_xy, float), np.asarray(truth_xy, float)
    ma, mb = a.mean(0), b.mean(0)
    U, _, Vt = np.linalg.svd((b - mb).T @ (a - ma))
    D = np.diag([1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    return (a - ma) @ R.T + mb


def ate(est_xy, truth_xy, *, align: bool = False) -> float:
    est = align_rigid(est_xy, truth_xy) if align else np.asarray(est_xy, float)
    return float(np.sqrt(np.mean(np.sum((est - np.asarray(truth_xy, float)) ** 2, axis=1))))


def rpe(est_pose, truth_pose, *, delta: int = 10) -> float | None:
    """RMS translation error of the relative motions over ``delta`` steps (poses (n, 3)); None
    when there are no more than ``delta`` poses (no motion to compare; None is JSON's null, NaN no
    JSON at all)."""
    def rel(p):
        p = np.asarray(p, float)
        d = p[delta:, :2] - p[:-delta, :2]
        c, s = np.cos(p[:-delta, 2]), np.sin(p[:-delta, 2])
        return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1)
    if len(est_pose) <= delta:
        return None
    return float(np.sqrt(np.mean(np.sum((rel(est_pose) - rel(truth_pose)) ** 2, axis=1))))
