"""Why the front end never proposes some landmarks: which part of the scene hides each one.

    python benchmarks/unproposed.py [--scenes 200] [--seed 7000] [--model robot] [--no-clean] [--separate]
                                    [--condition "robot scenes"] [--out benchmarks/results/unproposed.json]

For every landmark of fresh scenes (``conditions.py``'s conditions and seeds) that no echo
candidate of the model's front end lies at (0.10 m, 5 deg), the scene is rendered again with one
part taken away, and the landmark is counted as hidden by that part when it is then proposed:

* ``own mount``: its tripod or pole (the landmark then hangs in the air);
* ``every mount``; ``clutter`` (legs, boxes, small scatterers); ``floor paths`` (the floor's
  multipath of the dishes); ``room reflections`` (walls, floor and ceiling as image sources,
  reflection coefficient 0: also the floor paths); ``other landmarks``;
* ``all of these``: the landmark alone in a free field; still unproposed means the array and
  the front end cannot see it there at all (too weak, turned away, out of the grid).

A landmark can be freed by several parts (the counts overlap). The parts are those of the
simulator; a real room hides landmarks the same ways (a delay-and-sum image cannot show an echo
25 dB below a wall's at the same range and a few degrees away).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import time
from pathlib import Path

import numpy as np
from _results import write_results
from conditions import CONDITIONS

from echomark import Detector, __version__
from echomark.dsp.grids import same_place
from echomark.simulate import SceneConfig, random_scene, render
from echomark.simulate.scene import truth_landmarks

#: a mount that adds nothing to the render (a plate on a wall is the room's own plane)
_NO_MOUNT = {"kind": "wall", "plane": 0}
PARTS = ("own mount", "every mount", "clutter", "floor paths", "room reflections", "other landmarks", "all of these")


def _which(scene, t: dict) -> int:
    """Index of truth ``t`` among the scene's landmarks (the render order: first, then the others)."""
    truths = truth_landmarks(scene.truth)
    return min(range(len(truths)), key=lambda i: float(np.linalg.norm(
        np.subtract(truths[i].get("position_sensor_m", (truths[i]["range_m"], 0, 0)),
                    t.get("position_sensor_m", (t["range_m"], 0, 0))))))


def without(scene, part: str, k: int):
    """The scene with ``part`` taken away, ``k`` the landmark under study (0 = the first)."""
    if part == "own mount":
        if k == 0:
            return dataclasses.replace(scene, mount=dict(_NO_MOUNT))
        more = copy.deepcopy(scene.more_landmarks)
        more[k - 1]["mount"] = dict(_NO_MOUNT)
        return dataclasses.replace(scene, more_landmarks=more)
    if part == "every mount":
        more = copy.deepcopy(scene.more_landmarks)
        for m in more:
            m["mount"] = dict(_NO_MOUNT)
        return dataclasses.replace(scene, mount=dict(_NO_MOUNT), more_landmarks=more)
    if part == "clutter":
        return dataclasses.replace(scene, clutter=[])
    if part == "floor paths":
        return dataclasses.replace(scene, floor_multipath=False)
    if part == "room reflections":
        return dataclasses.replace(scene, wall_reflection=0.0)
    if part == "other landmarks":
        if k == 0:
            return dataclasses.replace(scene, more_landmarks=[])
        lm = copy.deepcopy(scene.more_landmarks[k - 1])
        return dataclasses.replace(scene, landmark=lm, mount=lm["mount"], more_landmarks=[])
    if part == "all of these":
        alone = without(without(scene, "other landmarks", k), "every mount", 0)
        return dataclasses.replace(alone, clutter=[], floor_multipath=False, wall_reflection=0.0)
    raise ValueError(part)


def diagnose(det: Detector, config: SceneConfig, seeds) -> dict:
    def proposed(scene, t) -> bool:
        rec = render(scene)
        return any(same_place(e, t) for e in det.front_end_for(rec).process(rec).echoes)

    rows, n = [], 0
    for seed in seeds:
        scene = random_scene(int(seed), config=config)
        truths = truth_landmarks(scene.truth)
        rec = render(scene)
        echoes = det.front_end_for(rec).process(rec).echoes
        for t in truths:
            n += 1
            if any(same_place(e, t) for e in echoes):
                continue
            k = _which(scene, t)
            freed = {p: proposed(without(scene, p, k), t) for p in PARTS}
            rows.append(dict(seed=int(seed), class_name=t["class_name"], mount=t.get("mount", "tripod"),
                             range_m=t["range_m"], azimuth_deg=t["azimuth_deg"], elevation_deg=t["elevation_deg"],
                             orientation_deg=t["orientation_deg"], freed_by=[p for p in PARTS if freed[p]]))
    counts = {p: sum(p in r["freed_by"] for r in rows) for p in PARTS}
    by_mount = {}
    for r in rows:
        by_mount[r["mount"]] = by_mount.get(r["mount"], 0) + 1
    return dict(landmarks=n, unproposed=len(rows), freed_by=counts, unproposed_by_mount=by_mount, rows=rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=7000, help="first scene seed (conditions.py's)")
    ap.add_argument("--model", default="robot", help="model folder or bundled name (its front end is used)")
    ap.add_argument("--condition", default="robot scenes", help="a conditions.py condition (its name's start)")
    ap.add_argument("--no-clean", action="store_true", help="the model's front end without CLEAN (echomark.dsp.clean)")
    ap.add_argument("--separate", action="store_true",
                    help="the model's front end with the strongest echoes subtracted from the channels (echomark.dsp.separate)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "unproposed.json"))
    args = ap.parse_args(argv)
    names = [k for k in CONDITIONS if k.startswith(args.condition)]
    if len(names) != 1:
        ap.error(f"--condition must start exactly one of {list(CONDITIONS)}")
    kw = {"clean": None} if args.no_clean else {}
    if args.separate:
        from echomark.dsp.separate import SeparateConfig

        kw["separate"] = SeparateConfig()
    det = Detector(args.model, **kw)
    t0 = time.perf_counter()
    res = diagnose(det, dataclasses.replace(SceneConfig(), **CONDITIONS[names[0]]),
                   np.arange(args.seed, args.seed + args.scenes))
    u = max(res["unproposed"], 1)
    print(f"echomark {__version__}, model {args.model}{' without CLEAN' if args.no_clean else ''}"
          f"{', separated' if args.separate else ''}, {names[0]}, seeds {args.seed}-{args.seed + args.scenes - 1}, "
          f"{time.perf_counter() - t0:.0f} s: {res['unproposed']} of {res['landmarks']} landmarks never proposed "
          f"({100 * res['unproposed'] / max(res['landmarks'], 1):.0f} %); by mount {res['unproposed_by_mount']}")
    print(f"{'proposed once this is taken away':<36}{'landmarks':>10}{'share':>8}")
    for p in PARTS:
        print(f"{p:<36}{res['freed_by'][p]:>10}{100 * res['freed_by'][p] / u:>7.0f}%")
    write_results(args.out, dict(echomark_version=__version__, model=args.model, clean=not args.no_clean, separate=args.separate,
                                 condition=names[0],
                                 seeds=[args.seed, args.seed + args.scenes - 1], **res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
