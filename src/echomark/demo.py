"""The demo: simulate a cluttered room with a dish landmark, run the detector, set what it found
beside the truth (``echomark demo``).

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
from .simulate.scene import Scene, SceneConfig, random_scene, render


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


def verdict(found: list[Landmark], truth: dict) -> str:
    """"correct", "found at the right place but called X" or "missed", and how many other
    detections there were; "at the landmark" is the dataset's labelling rule."""
    if truth.get("class_index", -1) < 0:
        return "no landmark in the scene" + (f", and {len(found)} false detection(s)" if found else ", none detected")
    hit = [lm for lm in found if same_place(lm, truth)]
    text = ("correct" if hit and hit[0].class_name == truth["class_name"] else
            f"found at the right place but called {hit[0].class_name}" if hit else "missed")
    extra = len(found) - (1 if hit else 0)
    if extra:
        text += f", and {extra} other detection(s) elsewhere"
    return text


def run_demo(seed: int | None = None, *, detector: Detector | None = None, repeats: int = 5) -> DemoResult:
    """Draw scene ``seed`` (default: a random seed), render it and detect in it ``repeats`` times
    (the time reported is the median; the first call, which builds the front end, is not timed)."""
    if seed is None:
        seed = int(np.random.default_rng().integers(1 << 31))
    det = detector or Detector()
    scene = random_scene(seed, config=SceneConfig())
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

    t, found = demo.truth, demo.landmarks
    coch = demo.result.cochleogram(range_m=found[0].range_m, azimuth_deg=found[0].azimuth_deg,
                                   elevation_deg=found[0].elevation_deg) if found else None
    plot_detections(demo.result, found, out, truth=t, cochleogram=coch,
                    title=f"demo seed {demo.seed}: truth {t['class_name']} at {t['range_m']:.2f} m",
                    unsigned_orientation=unsigned_orientation)
