"""Which dish goes where: classes for a floor plan's mounts, so that dishes seen together are not
the ones the classifier confuses.

A floor plan is a map without classes (``{"landmarks": [{"id", "position_m", "facing_deg"}]}``;
a ``class_name`` given is ignored). Two mounts are *seen together* when they stand within
``together_m`` of each other: then one measurement (or one association gate) can hold both, and
a dish reported as its neighbour's class can be associated with the wrong one. The classifier's
confusion ``C[i, j] = P(reported j | true i)`` comes from an evaluation (``echomark evaluate``'s
``report.json``) or the default (90 % right, the rest split between the radii 5 mm either side).

The assignment minimises the *expected confusion*: the sum over pairs seen together of the
probability that either is reported as the other's class (for two dishes of one class, that is
the probability of being classified right: the class cannot tell them apart). It starts from a greedy assignment
and improves it by single changes and swaps until none helps (a few random restarts, seeded).

>>> import numpy as np
>>> from echomark.localize.measurements import default_confusion
>>> pos = np.array([[0.0, 0.0], [2.0, 0.0], [4.0, 0.0], [6.0, 0.0]])  # a row, 2 m apart
>>> plan = assign_classes(pos, default_confusion(), together_m=3.0, seed=0)
>>> plan.expected_confusion, all(abs(a - b) > 1 for a, b in zip(plan.classes, plan.classes[1:]))
(0.0, True)
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..schema import CLASS_NAMES, EMPTY
from .map import LandmarkMap, MapLandmark
from .measurements import default_confusion


@dataclass(frozen=True)
class Placement:
    """Classes (indices into the ten dishes) per mount, and what confusion they leave.

    ``per_landmark``: for each mount, the probability that a detection of it is reported as the
    class of a mount seen together with it; ``expected_confusion``: their sum over pairs (each
    pair counted once, both directions).
    """

    classes: tuple
    per_landmark: tuple
    expected_confusion: float
    pairs_seen_together: int

    def to_dict(self) -> dict:
        return dict(classes=[CLASS_NAMES[c] for c in self.classes], per_landmark=list(self.per_landmark),
                    expected_confusion=self.expected_confusion, pairs_seen_together=self.pairs_seen_together,
                    max_per_landmark=max(self.per_landmark, default=0.0))


def confusion_from_report(path) -> np.ndarray:
    """P(reported j | true i) over the ten dishes from an ``echomark evaluate`` ``report.json``
    (its ``confusion`` counts; the empty class left out, rows normalised)."""
    src = str(path)
    try:
        raw = json.loads(Path(path).read_text())
        cm = np.asarray(raw["confusion"], dtype=float)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"no confusion matrix in it ({type(exc).__name__})",
                         "give the report.json `echomark evaluate` wrote (it has a \"confusion\" list)", src) from None
    if cm.shape != (len(CLASS_NAMES), len(CLASS_NAMES)) or not np.all(np.isfinite(cm)) or np.any(cm < 0):
        raise InputError(f"the confusion matrix has shape {cm.shape}, expected {len(CLASS_NAMES)} x {len(CLASS_NAMES)} "
                         "non-negative counts", "give a classifier's report (11 classes)", src)
    dishes = cm[:EMPTY, :EMPTY]
    rows = dishes.sum(axis=1, keepdims=True)
    if np.any(rows == 0):
        raise InputError("some dish class has no test examples", "evaluate on a split with every class", src)
    return dishes / rows


def _pairs(positions_m, together_m: float) -> np.ndarray:
    p = np.asarray(positions_m, float)[:, :2]
    d = np.hypot(*(p[:, None, :] - p[None, :, :]).transpose(2, 0, 1))
    i, j = np.nonzero(np.triu(d < together_m, k=1))
    return np.stack([i, j], axis=1)


def _score(classes, pairs, sym) -> float:
    return float(sym[classes[pairs[:, 0]], classes[pairs[:, 1]]].sum()) if len(pairs) else 0.0


def assign_classes(positions_m, confusion=None, *, together_m: float = 6.0, seed: int = 0,
                   restarts: int = 8) -> Placement:
    """Classes for mounts at ``positions_m`` (n, 2 or 3) minimising the expected confusion."""
    conf = default_confusion() if confusion is None else np.asarray(confusion, float)
    n_cls = EMPTY
    if conf.shape != (n_cls, n_cls) or not np.all(np.isfinite(conf)) or np.any(conf < 0):
        raise InputError(f"the confusion matrix must be {n_cls} x {n_cls} probabilities, got shape {conf.shape}",
                         "P(reported j | true i) over the ten dishes (confusion_from_report makes one)")
    pos = np.asarray(positions_m, float)
    if pos.ndim != 2 or pos.shape[1] not in (2, 3) or len(pos) == 0 or not np.all(np.isfinite(pos)):
        raise InputError(f"positions must be (n, 2) or (n, 3) finite metres, got shape {pos.shape}",
                         "one row per mount")
    if not (np.isfinite(together_m) and together_m > 0):
        raise InputError(f"together_m must be positive, got {together_m}", "e.g. 6 (metres)")
    # a detection of a reported as b's class: C[a, b]; for two dishes of one class that is the
    # diagonal (the class cannot tell them apart at all), the worst case, so it is counted too
    off = conf
    sym = off + off.T  # either reported as the other's class
    pairs = _pairs(pos, together_m)
    n = len(pos)
    nbrs = [[] for _ in range(n)]
    for a, b in pairs:
        nbrs[a].append(b)
        nbrs[b].append(a)
    rng = np.random.default_rng(seed)
    best, best_score = None, np.inf
    for _ in range(max(restarts, 1)):
        cls = np.full(n, -1)
        for k in rng.permutation(n):  # greedy: each mount the class cheapest against those already set
            done = [j for j in nbrs[k] if cls[j] >= 0]
            cost = sym[:, cls[done]].sum(axis=1) if done else np.zeros(n_cls)
            cls[k] = int(rng.choice(np.flatnonzero(cost <= cost.min() + 1e-12)))
        improved = True
        while improved:  # single changes and swaps until none lowers the score
            improved = False
            for k in rng.permutation(n):
                if not nbrs[k]:
                    continue
                cost = sym[:, cls[nbrs[k]]].sum(axis=1)
                c = int(np.argmin(cost))
                if cost[c] < cost[cls[k]] - 1e-12:
                    cls[k], improved = c, True
            s0 = _score(cls, pairs, sym)
            for a, b in pairs[rng.permutation(len(pairs))] if len(pairs) else []:
                cls[a], cls[b] = cls[b], cls[a]
                s1 = _score(cls, pairs, sym)
                if s1 < s0 - 1e-12:
                    s0, improved = s1, True
                else:
                    cls[a], cls[b] = cls[b], cls[a]
        s = _score(cls, pairs, sym)
        if s < best_score - 1e-12:
            best, best_score = cls.copy(), s
    per = [float(sum(off[best[k], best[j]] for j in nbrs[k])) for k in range(n)]
    return Placement(tuple(int(c) for c in best), tuple(per), float(best_score), int(len(pairs)))


def read_floor_plan(path) -> LandmarkMap:
    """A floor plan: a map whose landmarks need no ``class_name`` (any given is replaced)."""
    src = str(path)
    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read the floor plan ({exc})", 'give JSON like {"landmarks": [{"id": "L1", '
                         '"position_m": [2, 1.5, 0.8], "facing_deg": 180}]}', src) from None
    if isinstance(raw, dict) and isinstance(raw.get("landmarks"), list):
        raw = dict(raw, landmarks=[dict(item, class_name=CLASS_NAMES[0]) if isinstance(item, dict) else item
                                   for item in raw["landmarks"]])
    return LandmarkMap.from_dict(raw, source=src)


def place(plan: LandmarkMap, confusion=None, *, together_m: float = 6.0, seed: int = 0) -> tuple[LandmarkMap, Placement]:
    """The floor plan with classes assigned (:func:`assign_classes`), and the placement's report."""
    p = assign_classes(plan.positions_m, confusion, together_m=together_m, seed=seed)
    world = LandmarkMap(tuple(MapLandmark(lm.id, CLASS_NAMES[c], lm.position_m, lm.facing_deg)
                              for lm, c in zip(plan.landmarks, p.classes)))
    return world, p
