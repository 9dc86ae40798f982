"""Global localisation (the kidnapped robot): the pose from detections and odometry alone.

One detection of a mapped dish puts the robot on a circle around it (its range), facing so that
the dish appears at its bearing. :class:`Relocalizer` seeds a bank of hypotheses on those circles
(every mapped dish the detection's class could be, by the confusion matrix; 10 deg apart on the
circle) from the first few measurements with a detection, and again every ``seed_every``
measurements while no pose is claimed (a hypothesis that explains too little is pruned); each hypothesis is an
:class:`~echomark.localize.backend.EkfLocalizer` (the odometry's biases included) that runs on
every later measurement and counts the detections it associates. The robot is localised when
the best hypothesis has associated ``min_hits`` detections of at least ``min_dishes`` different dishes,
``min_explained`` of all the detections since it was seeded, ``min_exact_share`` of its
associations with the reported class itself (not a confusable neighbour), and ``margin`` (and ``margin_share`` of its
hits) more than any rival more than a metre from it. Counts are over the direct detections: the
detector's ghosts feed each hypothesis's filter as floor-path measurements but are not counted.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..schema import CLASS_NAMES
from .backend import EkfLocalizer, LocalizerConfig
from .map import LandmarkMap
from .measurements import Detection, default_confusion, wrap_angle


@dataclass
class _Hypothesis:
    ekf: EkfLocalizer
    hits: int = 0
    offered: int = 0  # detections seen since it was seeded
    dishes: set = field(default_factory=set)
    exact: int = 0  # associations whose reported class is the mapped dish's own


@dataclass
class Relocalizer:
    """A bank of pose hypotheses seeded from detections; see the module docstring."""

    world: LandmarkMap
    min_hits: int = 4
    #: distinct dishes the best hypothesis must have associated: with hundreds of hypotheses,
    #: two dishes a wrong pose explains by chance happen (measured against other buildings' maps)
    min_dishes: int = 3
    margin: int = 2
    #: ... and at least this share of its hits more: after a long drive two hypotheses each
    #: explain ~100 detections (a corridor whose two ends show the same pair of classes, R30
    #: across from R55: 95 against 93 hits, 17.5 m apart, measured), and two hits decide nothing
    margin_share: float = 0.1
    #: the share of the detections since its seeding the best hypothesis must explain (false
    #: detections and misclassified dishes are the rest)
    min_explained: float = 0.6
    #: the share of the best hypothesis's associations whose reported class is the mapped dish's
    #: own: a right pose sees mostly the right classes, a wrong one (or a wrong map) explains
    #: detections by the neighbours' confusion (measured, rendered drives with the robot models:
    #: 75-100 % for right claims, 27 % for the one claim against another building's map)
    min_exact_share: float = 0.5
    seed_measurements: int = 3
    #: after the first seeding, seed again from a measurement with a direct detection once this
    #: many measurements have passed since the last seeding (None: only the first seeds): the
    #: first detections after a kidnapping may all be false or far ones, whose circles hold no
    #: hypothesis near the truth (measured, rendered corridor from measurement 716: 360 seeds,
    #: the nearest 0.3-5 m off with no hits, never claimed)
    seed_every: int | None = 25
    #: a hypothesis offered at least ``prune_after`` direct detections that explains fewer than
    #: ``prune_share`` of them is dropped (the right pose explains most of its detections; the
    #: claim needs ``min_explained``): keeps the bank small while it goes on seeding
    prune_after: int = 8
    prune_share: float = 0.25
    #: the bank's cap: beyond it the hypotheses explaining the smallest share are dropped
    max_hypotheses: int = 3000
    #: measurements after the first seeding with no pose claimed, after which the bank starts
    #: again from the next detections (its seeds may all have been false detections, or the
    #: right hypothesis lost to a drift no seed covered)
    reseed_after: int | None = 500
    circle_step_deg: float = 10.0
    confusion: np.ndarray = field(default_factory=default_confusion)
    config: LocalizerConfig = field(default_factory=LocalizerConfig)
    hypotheses: list = field(default_factory=list)
    seeded: int = 0
    steps: int = 0
    reseeded: int = 0
    _seeded_at: int | None = None
    _last_seed: int | None = None

    def __post_init__(self):
        checks = [("min_hits", self.min_hits, 1, None), ("min_dishes", self.min_dishes, 1, None),
                  ("seed_measurements", self.seed_measurements, 1, None), ("prune_after", self.prune_after, 1, None),
                  ("max_hypotheses", self.max_hypotheses, 1, None), ("circle_step_deg", self.circle_step_deg, 0.5, 90.0),
                  ("prune_share", self.prune_share, 0.0, 0.99), ("min_explained", self.min_explained, 0.0, 1.0),
                  ("min_exact_share", self.min_exact_share, 0.0, 1.0), ("margin_share", self.margin_share, 0.0, 1.0)]
        if self.seed_every is not None:
            checks.append(("seed_every", self.seed_every, 1, None))
        if self.reseed_after is not None:
            checks.append(("reseed_after", self.reseed_after, 1, None))
        for name, value, lo, hi in checks:
            if isinstance(value, bool) or not np.isfinite(value) or value < lo or (hi is not None and value > hi):
                span = f">= {lo:g}" if hi is None else f"within {lo:g}..{hi:g}"
                raise InputError(f"Relocalizer {name}={value!r} is not {span}", f"give {name} {span}")

    def _seed(self, dets: list[Detection]) -> None:
        step = np.deg2rad(self.circle_step_deg)
        # the circle's spacing as the start's uncertainty: half a step along it, 2 deg of yaw extra
        for det in dets:
            if det.ghost or det.class_name not in CLASS_NAMES:
                continue  # a ghost's range is not the dish's: seed from direct echoes
            c = CLASS_NAMES.index(det.class_name)
            for j, lm in enumerate(self.world.landmarks):
                if self.confusion[CLASS_NAMES.index(lm.class_name), c] < self.config.min_class_probability:
                    continue
                along = det.range_m * step / 2
                cov = np.diag([along**2 + 0.05**2, along**2 + 0.05**2, (step / 2) ** 2 + np.deg2rad(2.0) ** 2])
                for phi in np.arange(0.0, 2 * np.pi, step):
                    pos = np.asarray(lm.position_m[:2]) - det.range_m * np.array([np.cos(phi), np.sin(phi)])
                    pose = np.array([pos[0], pos[1], wrap_angle(phi - det.bearing_rad)])
                    # a hypothesis that loses its landmarks is dropped by the counts, not re-acquired
                    h = _Hypothesis(EkfLocalizer(self.world, pose, cov, confusion=self.confusion, config=self.config,
                                                 reacquire=False))
                    self.hypotheses.append(h)

    def step(self, increment, dets: list[Detection]):
        """Feed one measurement (odometry since the last one, detections); returns the pose once
        it is unambiguous, else None."""
        self.steps += 1
        if self.reseed_after is not None and self._seeded_at is not None and self.steps - self._seeded_at > self.reseed_after:
            self.hypotheses, self.seeded, self._seeded_at, self._last_seed = [], 0, None, None
            self.reseeded += 1
        for h in self.hypotheses:
            _, matches = h.ekf.step(increment, dets)
            # the counts are over direct detections: the detector's ghosts (a dish heard again by
            # way of the floor or late) feed the filter but would count each dish twice or more
            matches = [m for m in matches if not dets[m.detection].ghost]
            h.hits += len(matches)
            h.offered += sum(not d.ghost for d in dets)
            h.dishes.update(m.landmark for m in matches)
            h.exact += sum(dets[m.detection].class_name == self.world.landmarks[m.landmark].class_name for m in matches)
        if self.prune_share > 0:
            self.hypotheses = [h for h in self.hypotheses
                               if h.offered < self.prune_after or h.hits >= self.prune_share * h.offered]
        direct = any(not d.ghost for d in dets)
        again = self.seed_every is not None and self._last_seed is not None and \
            self.steps - self._last_seed >= self.seed_every
        if direct and (self.seeded < self.seed_measurements or again):
            self._seed(dets)
            self.seeded += 1
            self._last_seed = self.steps
            if self._seeded_at is None:
                self._seeded_at = self.steps
            if len(self.hypotheses) > self.max_hypotheses:  # the new ones (offered nothing yet) are kept
                self.hypotheses = sorted(self.hypotheses, key=lambda h: h.hits / h.offered if h.offered else 1.0,
                                         reverse=True)[:self.max_hypotheses]
        if not self.hypotheses:
            return None
        ranked = sorted(self.hypotheses, key=lambda h: -h.hits)
        best = ranked[0]
        if best.hits < self.min_hits or len(best.dishes) < self.min_dishes or best.hits < self.min_explained * best.offered \
                or best.exact < self.min_exact_share * best.hits:
            return None
        rivals = [h for h in ranked[1:] if np.hypot(*(h.ekf.x[:2] - best.ekf.x[:2])) > 1.0]
        if rivals and best.hits - rivals[0].hits < max(self.margin, self.margin_share * best.hits):
            return None
        return best.ekf.x[:3].copy()
