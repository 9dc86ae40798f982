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

import numpy as np

from .._json import read_json
from ..errors import InputError
from ..schema import CLASS_NAMES, EMPTY
from .map import LandmarkMap, MapLandmark
from .measurements import default_confusion


@dataclass(frozen=True)
class Placement:
    """Classes (indices into the ten dishes) per mount, and what confusion they leave.

    ``per_landmark``: for each mount, the probability that a detection of it is reported as the
    class of some mount seen together with it (the union over its neighbours' distinct classes: at
    most 1); ``expected_confusion``: the expected number of confusions, the sum over pairs seen
    together of P(either is reported as the other's class) (each pair once, both directions; it
    is the per-mount figures' sum when no mount has two neighbours of one class, else more).
    """

    classes: tuple
    per_landmark: tuple
    expected_confusion: float
    pairs_seen_together: int

    def to_dict(self) -> dict:
        return dict(classes=[CLASS_NAMES[c] for c in self.classes], per_landmark=list(self.per_landmark),
                    expected_confusion=self.expected_confusion, pairs_seen_together=self.pairs_seen_together,
                    max_per_landmark=max(self.per_landmark, default=0.0))


#: a confusion count above this is no count of test examples
MAX_COUNT = 1e12


def confusion_from_report(path) -> np.ndarray:
    """P(reported j | true i) over the ten dishes from an ``echomark evaluate`` ``report.json``
    (its ``confusion`` counts; the empty class left out, rows normalised)."""
    src = str(path)
    fix = "give the report.json `echomark evaluate` wrote (it has a \"confusion\" list)"
    raw = read_json(path, fix=fix)
    n = len(CLASS_NAMES)
    rows = raw.get("confusion") if isinstance(raw, dict) else None
    if not isinstance(rows, list):
        raise InputError("no confusion matrix in it (no \"confusion\" list)", fix, src)
    if len(rows) != n or not all(isinstance(r, list) and len(r) == n for r in rows):
        shape = f"{len(rows)} rows" if len(rows) != n else "rows of other lengths than " + str(n)
        raise InputError(f"the confusion matrix has {shape}, expected {n} x {n} counts",
                         "give a classifier's report (11 classes)", src)
    for i, row in enumerate(rows):
        for j, v in enumerate(row):
            # a bool is an int to Python: `true` would count as one test example
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= MAX_COUNT:
                raise InputError(f"confusion[{i}][{j}] is {json.dumps(v)[:40]}, not a count of test examples "
                                 f"(a number within 0..{MAX_COUNT:.0e})",
                                 "give a classifier's report (11 x 11 non-negative counts)", src)
    dishes = np.asarray(rows, dtype=float)[:EMPTY, :EMPTY]
    totals = dishes.sum(axis=1, keepdims=True)
    if np.any(totals == 0):
        raise InputError("some dish class has no test examples", "evaluate on a split with every class", src)
    return dishes / totals


#: the largest plan :func:`assign_classes` takes: mounts, and pairs seen together (memory and time
#: grow with the pairs: about 100 bytes and a few microseconds of search each)
MAX_MOUNTS = 100_000
MAX_PAIRS = 2_000_000
#: passes of single changes and swaps per start at most (each pass is vectorised over all pairs)
MAX_PASSES = 200


def _pairs(positions_m, together_m: float) -> np.ndarray:
    """(m, 2) index pairs ``i < j`` of mounts less than ``together_m`` apart (in the plane), from a
    KD-tree: memory and time grow with the pairs, not with the square of the mounts. Refuses
    (:class:`InputError`) more than :data:`MAX_PAIRS` pairs, counted before they are listed."""
    from scipy.spatial import cKDTree

    p = np.ascontiguousarray(np.asarray(positions_m, float)[:, :2])
    if len(p) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    tree = cKDTree(p)
    # count first (ordered pairs within the radius, each mount with itself included): no list is
    # made of a plan too crowded to search
    n_pairs = (int(tree.count_neighbors(tree, float(together_m))) - len(p)) // 2
    if n_pairs > MAX_PAIRS:
        raise InputError(f"{n_pairs:,} pairs of mounts stand within {together_m:g} m of each other; at most "
                         f"{MAX_PAIRS:,} can be searched (each mount sees {2 * n_pairs / len(p):.0f} others)",
                         "lower --together-m to the distance at which dishes are really heard together, or split "
                         "the plan into areas")
    ij = tree.query_pairs(float(together_m), output_type="ndarray").astype(np.int64).reshape(-1, 2)
    # the tree keeps distances <= together_m: keep those below it (the definition), in a fixed order
    ij = ij[np.hypot(*(p[ij[:, 0]] - p[ij[:, 1]]).T) < together_m]
    ij.sort(axis=1)
    return ij[np.lexsort((ij[:, 1], ij[:, 0]))]


def _score(classes, pairs, sym) -> float:
    return float(sym[classes[pairs[:, 0]], classes[pairs[:, 1]]].sum()) if len(pairs) else 0.0


def _neighbours(n: int, pairs: np.ndarray):
    """Each mount's neighbours as CSR arrays (``indptr``, ``indices``)."""
    from scipy.sparse import coo_matrix

    a = coo_matrix((np.ones(2 * len(pairs), np.int8), (np.r_[pairs[:, 0], pairs[:, 1]],
                                                        np.r_[pairs[:, 1], pairs[:, 0]])), shape=(n, n)).tocsr()
    return a.indptr, a.indices


def _search(n: int, pairs, indptr, indices, sym, rng) -> np.ndarray:
    """One start: a greedy assignment, then passes of improving single changes and swaps.

    ``cost[k, c]`` is what mount k would cost against its neighbours' present classes were it of
    class c; it is kept up to date on every change, so a move is judged in constant time."""
    n_cls = len(sym)
    cls = np.full(n, -1)
    cost = np.zeros((n, n_cls))

    def move(k, c):
        old = cls[k]
        nb = indices[indptr[k]:indptr[k + 1]]
        cost[nb] += sym[c] - sym[old] if old >= 0 else sym[c]
        cls[k] = c

    alone = indptr[1:] == indptr[:-1]  # no neighbour: any class costs nothing
    cls[alone] = rng.integers(0, n_cls, int(alone.sum()))
    for k in rng.permutation(np.flatnonzero(~alone)):  # greedy: each the class cheapest against those set
        row = cost[k]
        ties = np.flatnonzero(row <= row.min() + 1e-12)
        move(k, int(ties[rng.integers(len(ties))] if len(ties) > 1 else ties[0]))
    a, b = pairs[:, 0], pairs[:, 1]
    for _ in range(MAX_PASSES):
        improved = False
        # single changes: every mount's best class at once, then applied one by one, each judged again
        gain = cost[np.arange(n), cls] - cost.min(axis=1)
        for k in rng.permutation(np.flatnonzero(gain > 1e-12)):
            c = int(np.argmin(cost[k]))
            if cost[k, c] < cost[k, cls[k]] - 1e-12:
                move(k, c)
                improved = True
        # swaps of two mounts seen together (their classes exchanged; the edge between them is
        # unchanged, which the sum of the two single changes counts wrong: hence the correction)
        if len(pairs):
            ca, cb = cls[a], cls[b]
            delta = (cost[a, cb] - cost[a, ca] + cost[b, ca] - cost[b, cb]
                     - sym[cb, cb] - sym[ca, ca] + 2 * sym[ca, cb])
            for e in rng.permutation(np.flatnonzero(delta < -1e-12)):
                i, j = a[e], b[e]
                ci, cj = cls[i], cls[j]
                if ci == cj:
                    continue
                d = (cost[i, cj] - cost[i, ci] + cost[j, ci] - cost[j, cj]
                     - sym[cj, cj] - sym[ci, ci] + 2 * sym[ci, cj])
                if d < -1e-12:
                    move(i, cj)
                    move(j, ci)
                    improved = True
        if not improved:
            break
    return cls


def assign_classes(positions_m, confusion=None, *, together_m: float = 6.0, seed: int = 0,
                   restarts: int = 8) -> Placement:
    """Classes for mounts at ``positions_m`` (n, 2 or 3) minimising the expected confusion.

    Time and memory grow with the mounts and the pairs seen together (a KD-tree finds them);
    plans beyond :data:`MAX_MOUNTS` mounts or :data:`MAX_PAIRS` pairs are refused
    (:class:`InputError`) rather than searched for minutes."""
    conf = default_confusion() if confusion is None else np.asarray(confusion, float)
    n_cls = EMPTY
    if conf.shape != (n_cls, n_cls) or not np.all(np.isfinite(conf)) or np.any(conf < 0):
        raise InputError(f"the confusion matrix must be {n_cls} x {n_cls} probabilities, got shape {conf.shape}",
                         "P(reported j | true i) over the ten dishes (confusion_from_report makes one)")
    if not np.allclose(conf.sum(axis=1), 1.0, atol=1e-6):
        raise InputError(f"the confusion matrix's rows sum to {conf.sum(axis=1).min():.3g}..{conf.sum(axis=1).max():.3g}, "
                         "not 1", "normalise each row: P(reported j | true i) sums to 1 over j")
    pos = np.asarray(positions_m, float)
    if pos.ndim != 2 or pos.shape[1] not in (2, 3) or len(pos) == 0 or not np.all(np.isfinite(pos)):
        raise InputError(f"positions must be (n, 2) or (n, 3) finite metres, got shape {pos.shape}",
                         "one row per mount")
    if len(pos) > MAX_MOUNTS:
        raise InputError(f"{len(pos):,} mounts; at most {MAX_MOUNTS:,} are placed in one plan",
                         "split the plan into areas (mounts far apart do not interact)")
    if not (np.isfinite(together_m) and together_m > 0):
        raise InputError(f"together_m must be positive, got {together_m}", "e.g. 6 (metres)")
    # a detection of a reported as b's class: C[a, b]; for two dishes of one class that is the
    # diagonal (the class cannot tell them apart at all), the worst case, so it is counted too
    sym = conf + conf.T  # either reported as the other's class
    pairs = _pairs(pos, together_m)
    n = len(pos)
    indptr, indices = _neighbours(n, pairs)
    rng = np.random.default_rng(seed)
    best, best_score = None, np.inf
    for _ in range(max(restarts, 1)):
        cls = _search(n, pairs, indptr, indices, sym, rng)
        s = _score(cls, pairs, sym)
        if s < best_score - 1e-12:
            best, best_score = cls.copy(), s
    return Placement(tuple(int(c) for c in best), tuple(_exposure(best, indptr, indices, conf)), float(best_score),
                     int(len(pairs)))


def _exposure(cls, indptr, indices, conf) -> list:
    """Per mount k: P(a detection of k is reported as the class of some mount seen with k). The
    detection is reported as one class, so the events "reported as c" exclude each other and the
    union is the sum of ``C[class k, c]`` over the *distinct* classes among k's neighbours
    (a probability, at most 1; a neighbour of k's own class adds the diagonal)."""
    n, n_cls = len(cls), conf.shape[0]
    rows = np.repeat(np.arange(n), np.diff(indptr))
    present = np.zeros((n, n_cls), bool)
    present[rows, cls[indices]] = True
    return [float(v) for v in (conf[cls] * present).sum(axis=1)]


def read_floor_plan(path) -> LandmarkMap:
    """A floor plan: a map whose landmarks need no ``class_name`` (any given is replaced)."""
    src = str(path)
    raw = read_json(path, fix='give JSON like {"landmarks": [{"id": "L1", "position_m": [2, 1.5, 0.8], '
                    '"facing_deg": 180}]}')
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
