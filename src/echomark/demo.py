"""The demo: simulate a cluttered room with dish landmarks, run the detector, set what it found
beside the truth (``echomark demo``).

The ``paper`` scene is the paper's set-up (one dish on a tripod, in front of the sensor at its
height); a ``robot`` scene is one as a robot meets them (1-4 dishes at any bearing, height and
range, on tripods, poles and walls, the sensor pitched and rolled).

>>> from echomark.demo import run_demo
>>> d = run_demo(7, repeats=1)
>>> d.truth["class_name"], d.verdict.split(",")[0]
('R50', 'correct')
"""

from __future__ import annotations

from dataclasses import dataclass
from time import perf_counter

import numpy as np

from .detect import Detector, Landmark
from .dsp.grids import same_place
from .frontend import FrontEndResult
from .simulate.scene import Scene, random_scene, render, scene_config, truth_landmarks


@dataclass
class DemoResult:
    """One demo run: the scene, what the detector saw and found, and how it compares to the truth."""

    seed: int
    scene: Scene
    result: FrontEndResult
    landmarks: list[Landmark]
    verdict: str
    ms_per_measurement: float

    @property
    def truth(self) -> dict:
        return self.scene.truth

    @property
    def true_landmarks(self) -> list[dict]:
        """Every landmark of the scene (one in a paper scene, 1-4 in a robot scene)."""
        return truth_landmarks(self.scene.truth)


def verdict(found: list[Landmark], truth: dict) -> str:
    """"correct", "found at the right place but called X" or "missed", and how many other
    detections there were; "at the landmark" is the dataset's labelling rule. With several
    landmarks: one such word for each, in the truth's order."""
    landmarks = truth_landmarks(truth)
    if not landmarks:
        return "no landmark in the scene" + (f", and {len(found)} false detection(s)" if found else ", none detected")
    words, matched = ["missed"] * len(landmarks), set()
    # right-class matches first, for every landmark, then the wrong-class ones: the verdict does
    # not depend on the order the truth lists the landmarks in
    for right in (True, False):
        for j, t in enumerate(landmarks):
            if words[j] != "missed":
                continue
            hit = [i for i, lm in enumerate(found) if i not in matched and same_place(lm, t)
                   and (found[i].class_name == t["class_name"]) == right]
            if hit:
                matched.add(hit[0])
                words[j] = "correct" if right else f"found at the right place but called {found[hit[0]].class_name}"
    text = words[0] if len(words) == 1 else "; ".join(f"{t['class_name']} {w}" for t, w in zip(landmarks, words))
    extra = len(found) - len(matched)
    if extra:
        text += f", and {extra} other detection(s) elsewhere"
    return text


def run_demo(seed: int | None = None, *, detector: Detector | None = None, repeats: int = 5,
             scene: str = "paper") -> DemoResult:
    """Draw scene ``seed`` (default: a random seed) of kind ``scene``
    (:data:`~echomark.simulate.scene.SCENE_KINDS`),
    render it and detect in it ``repeats`` times (the time reported is the median; the first call,
    which builds the front end, is not timed)."""
    config = scene_config(scene)
    if seed is None:
        seed = int(np.random.default_rng().integers(1 << 31))
    det = detector or Detector()
    scene = random_scene(seed, config=config)
    rec = render(scene)
    res, found, _ = det.analyse(rec)
    times = []
    for _ in range(max(1, int(repeats))):  # the median of a few: one call on a busy machine says little
        t0 = perf_counter()
        res, found, _ = det.analyse(rec)
        times.append(perf_counter() - t0)
    return DemoResult(seed, scene, res, found, verdict(found, scene.truth), 1e3 * float(np.median(times)))


def plot_demo(demo: DemoResult, out, *, unsigned_orientation: bool = True) -> None:
    """The energyscape with candidates, detections and the truth, and the first detection's cochleogram."""
    from .plotting import plot_detections

    truths, found = demo.true_landmarks, demo.landmarks
    coch = demo.result.cochleogram(range_m=found[0].range_m, azimuth_deg=found[0].azimuth_deg,
                                   elevation_deg=found[0].elevation_deg) if found else None
    said = (", ".join(f"{t['class_name']} at {t['range_m']:.2f} m" for t in truths) if len(truths) < 3 else
            f"{len(truths)} dishes ({', '.join(t['class_name'] for t in truths)})") or "no landmark"
    plot_detections(demo.result, found, out, truth=truths, cochleogram=coch,
                    title=f"demo seed {demo.seed}: truth {said}", unsigned_orientation=unsigned_orientation)
