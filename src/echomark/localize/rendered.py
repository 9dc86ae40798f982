"""Measurements along a path rendered with the simulator and read by the real detector.

The building is one hall around the path (its walls, floor and ceiling reflect as the room's
image sources), the mapped dishes on poles, and clutter (table legs, boxes, small scatterers)
kept away from the path. In the ``aisle`` layout (a warehouse aisle, for a straight path such as
the corridor) rows of shelves stand behind the dishes on both sides: their faces are walls
(:meth:`~echomark.simulate.scene.Scene` clutter kind ``wall``, reflecting by the image method),
in sections with cross aisles between them, and each section's uprights are legs. At every pose the sensor, ``sensor_height_m`` up and facing the robot's
heading, makes one measurement; the detector's landmarks become the back end's detections.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import InputError
from ..schema import CLASS_NAMES
from ..simulate.landmarks import Dish
from ..simulate.scene import LEG_RADII_M, Scene, scene_truth
from .map import LandmarkMap
from .measurements import Detection, detections_from_landmarks
from .paths import DEMO_SENSOR_HEIGHT_M, Trajectory


LAYOUTS = ("hall", "aisle")


def aisle_shelves(truth: Trajectory, world: LandmarkMap, *, behind_m: float = 0.5, section_m: float = 5.0,
                  gap_m: float = 1.0, height_m: float = 2.0, reflection: float = 0.5, shift_m=(0.0, 0.0)) -> list[dict]:
    """Shelf rows along a straight path, ``behind_m`` behind the farthest dish on each side:
    wall sections ``section_m`` long with ``gap_m`` cross aisles, ``height_m`` high, reflecting
    ``reflection`` (goods on shelves are no smooth wall), and a leg at each section's ends.
    ``shift_m`` (x, y) is added to every coordinate (a scene's room starts at its origin)."""
    xy = truth.xy
    centre = xy.mean(0)
    _, _, vt = np.linalg.svd(xy - centre, full_matrices=False)
    along, across = vt[0], np.array([-vt[0][1], vt[0][0]])
    lateral = (xy - centre) @ across
    if np.ptp(lateral) > 0.5:
        raise InputError(f"a warehouse aisle needs a straight path; this one strays {np.ptp(lateral):.1f} m across",
                         "use the corridor path (--path corridor), or the hall layout")
    s = (xy - centre) @ along
    dishes = (world.positions_m[:, :2] - centre) @ across
    origin = centre + np.asarray(shift_m, float)
    out = []
    for side in (1, -1):
        mine = dishes[dishes * side > 0]
        offset = side * ((np.abs(mine).max() if len(mine) else 1.5) + behind_m)
        start = s.min() - 1.0
        while start < s.max() + 1.0:
            end = min(start + section_m, s.max() + 1.0)
            a, b = (origin + along * u + across * offset for u in (start, end))
            out.append(dict(kind="wall", start_m=a.tolist(), end_m=b.tolist(), height_m=height_m, reflection=reflection))
            for p in (a, b):
                out.append(dict(kind="leg", position_m=[float(p[0]), float(p[1]), 0.0], radius_m=0.025,
                                length_m=height_m))
            start = end + gap_m
    return out


def building_scene(truth: Trajectory, world: LandmarkMap, *, seed: int, margin_m: float = 3.0,
                   height_m: float = 3.5, n_legs: int = 20, n_boxes: int = 8, n_points: int = 80,
                   clear_m: float = 0.8, layout: str = "hall") -> Scene:
    """A hall around the path with the mapped dishes on poles and clutter at least ``clear_m``
    from the path (``layout="aisle"``: with shelf rows, :func:`aisle_shelves`). The returned
    scene's sensor pose is the path's start; :func:`scene_at` moves it."""
    if layout not in LAYOUTS:
        raise InputError(f"unknown building layout {layout!r}", f"use one of {', '.join(LAYOUTS)}")
    rng = np.random.default_rng(seed)
    pts = np.concatenate([truth.xy, world.positions_m[:, :2]])
    lo, hi = pts.min(0) - margin_m, pts.max(0) + margin_m
    shift = -lo  # the scene's room starts at the origin
    room = (float(hi[0] - lo[0]), float(hi[1] - lo[1]), float(height_m))
    path = truth.xy + shift

    def clear(p) -> bool:
        return np.min(np.hypot(*(path - p[:2]).T)) > clear_m

    landmarks = []
    for lm in world.landmarks:
        if lm.class_name not in CLASS_NAMES:
            raise InputError(f"map class {lm.class_name!r} unknown", "use R10..R55")
        radius = float(lm.class_name[1:])
        a = np.deg2rad(lm.facing_deg)
        axis = np.array([np.cos(a), np.sin(a), 0.0])
        pos = np.asarray(lm.position_m, float) + [shift[0], shift[1], 0.0]
        back = pos - axis * (Dish.paper(radius).depth_m + 0.02)
        landmarks.append(dict(class_index=CLASS_NAMES.index(lm.class_name), radius_mm=radius, tolerance_mm=0.0,
                              position_m=pos.tolist(), orientation_deg=0.0, axis=axis.tolist(), tilt_deg=0.0,
                              mount=dict(kind="pole", top_m=back.tolist(), radius_m=0.02)))
    clutter = []

    def spot(z=0.0):
        for _ in range(200):
            p = np.array([rng.uniform(0, room[0]), rng.uniform(0, room[1]), z])
            if clear(p):
                return p.tolist()
        return None

    for _ in range(n_legs):
        p = spot()
        if p:
            clutter.append(dict(kind="leg", position_m=p, radius_m=float(rng.choice(LEG_RADII_M)),
                                length_m=float(rng.uniform(0.4, 0.9))))
    for _ in range(n_boxes):
        p = spot()
        if p:
            clutter.append(dict(kind="box", position_m=p, size_m=[float(rng.uniform(0.2, 0.6)), float(rng.uniform(0.2, 0.6)),
                                                                  float(rng.uniform(0.2, 1.0))], yaw_deg=float(rng.uniform(0, 90))))
    for _ in range(n_points):
        p = spot(float(rng.uniform(0, room[2])))
        if p:
            clutter.append(dict(kind="point", position_m=p, amplitude_m=float(rng.rayleigh(0.003)),
                                exponent=float(rng.uniform(0.0, 2.0)), phase=float(rng.uniform(0, 2 * np.pi))))
    if layout == "aisle":
        clutter.extend(aisle_shelves(truth, world, shift_m=shift))
    first, more = landmarks[0], landmarks[1:]
    scene = Scene(seed=seed, room_m=room, wall_reflection=0.8, sensor_position_m=(float(path[0, 0]), float(path[0, 1]), 0.5),
                  sensor_yaw_deg=float(np.rad2deg(truth.yaw[0])), sensor_pitch_deg=0.0, temperature_c=20.0,
                  humidity_pct=50.0, source_level_db=105.0, landmark={k: v for k, v in first.items() if k != "mount"},
                  mount=first["mount"], clutter=clutter, more_landmarks=more, floor_multipath=True)
    scene.truth = {"shift_m": shift.tolist()}
    return scene


def scene_at(building: Scene, pose, *, sensor_height_m: float, seed: int) -> Scene:
    """The building seen from one pose (world frame x, y, yaw in radians)."""
    shift = building.truth["shift_m"]
    s = dataclasses.replace(building, seed=int(seed), sensor_position_m=(float(pose[0] + shift[0]), float(pose[1] + shift[1]),
                                                                         float(sensor_height_m)),
                            sensor_yaw_deg=float(np.rad2deg(pose[2])))
    s.truth = scene_truth(s)
    return s


def rendered_detections(truth: Trajectory, world: LandmarkMap, detector, *, seed: int,
                        sensor_height_m: float = DEMO_SENSOR_HEIGHT_M, layout: str = "hall",
                        progress: bool = True, on_recording=None) -> tuple[list[list[Detection]], float]:
    """Detections per pose from rendered measurements, and the detector's median ms per measurement.

    ``on_recording(i, recording)``, if given, receives each rendered measurement (e.g. to save
    the drive as recorded data)."""
    import time

    from ..simulate.scene import render

    building = building_scene(truth, world, seed=seed, layout=layout)
    out, times = [], []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(truth), unit="meas", desc="render + detect")
    for i in range(len(truth)):
        scene = scene_at(building, (truth.x[i], truth.y[i], truth.yaw[i]), sensor_height_m=sensor_height_m,
                         seed=seed * 100003 + i)
        rec = dataclasses.replace(render(scene), timestamp_s=float(truth.t_s[i]))
        if on_recording is not None:
            on_recording(i, rec)
        t0 = time.perf_counter()
        found = detector.detect(rec)
        times.append(time.perf_counter() - t0)
        out.append(detections_from_landmarks([lm for lm in found if not lm.low_confidence]))
        if bar:
            bar.update()
    if bar:
        bar.close()
    return out, 1e3 * float(np.median(times))
