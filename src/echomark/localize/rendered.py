"""Measurements along a path rendered with the simulator and read by the real detector.

The building is one hall around the path (its walls, floor and ceiling reflect as the room's
image sources), the mapped dishes on poles, and clutter (table legs, boxes, small scatterers)
kept away from the path. In the ``aisle`` layout (a warehouse aisle, for a straight path such as
the corridor) rows of shelves stand behind the dishes on both sides: their faces are walls
(:meth:`~echomark.simulate.scene.Scene` clutter kind ``wall``, reflecting by the image method),
in sections with cross aisles between them, and each section's uprights are legs. In the
``rooms`` layout partitions across the hall's long axis divide it into rooms joined by doorways
where the path passes (:func:`room_partitions`); from each pose the room the robot is in is the
scene's room (its walls, floor and ceiling reflect as image sources, its doorways as openings
that reflect nothing: ``Scene.openings``), and what stands in the other rooms is heard only
through the doorways (:func:`visible_through_doors`). At every pose the sensor, ``sensor_height_m`` up and
facing the robot's heading, makes one measurement; the detector's landmarks become the back end's
detections.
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


LAYOUTS = ("hall", "aisle", "rooms")
#: a doorway's width and height (m)
DOOR_WIDTH_M = 1.2
DOOR_HEIGHT_M = 2.1


def room_partitions(path_xy: np.ndarray, dishes_xy: np.ndarray, *, length_m: float, width_m: float, axis: int,
                    n_rooms: int, door_width_m: float = DOOR_WIDTH_M, keep_clear_m: float = 0.6) -> list[dict]:
    """Partitions across ``axis`` (0: x, 1: y) of a hall ``length_m`` long along it and
    ``width_m`` across, splitting it into ``n_rooms`` rooms of about equal length, each moved
    (by at most a fifth of a room) to keep ``keep_clear_m`` from every dish; a doorway
    ``door_width_m`` wide is cut wherever the path crosses a partition (doorways that would
    overlap become one). Coordinates are the scene's (the hall from 0). Returns
    ``[{"at_m": position along axis, "doors": [(lo, hi), ...] across it}, ...]`` in order.

    >>> path = np.stack([np.linspace(1, 29, 50), np.full(50, 5.0)], 1)
    >>> [(round(p["at_m"], 1), p["doors"]) for p in room_partitions(path, np.zeros((0, 2)), length_m=30, width_m=10,
    ...                                                              axis=0, n_rooms=3)]
    [(10.0, [(4.4, 5.6)]), (20.0, [(4.4, 5.6)])]
    """
    if isinstance(n_rooms, bool) or not isinstance(n_rooms, (int, np.integer)) or not 1 <= n_rooms <= 20:
        raise InputError(f"n_rooms must be a whole number within 1..20, got {n_rooms!r}", "e.g. 3")
    across = 1 - axis
    out = []
    room = length_m / n_rooms
    for k in range(1, n_rooms):
        at = k * room
        options = at + np.linspace(-room / 5, room / 5, 41)
        clear = [o for o in options if not len(dishes_xy) or np.min(np.abs(dishes_xy[:, axis] - o)) >= keep_clear_m]
        if not clear:
            raise InputError(f"no place for partition {k} of {n_rooms - 1} at least {keep_clear_m} m from every dish",
                             "place fewer dishes (--landmarks) or use the hall layout")
        at = float(min(clear, key=lambda o: abs(o - at)))
        a, b = path_xy[:-1], path_xy[1:]
        crossing = (a[:, axis] - at) * (b[:, axis] - at) <= 0
        doors = []
        for p0, p1 in zip(a[crossing], b[crossing]):
            d = p1[axis] - p0[axis]
            t = 0.5 if d == 0 else (at - p0[axis]) / d
            c = float(p0[across] + t * (p1[across] - p0[across]))
            doors.append((max(c - door_width_m / 2, 0.0), min(c + door_width_m / 2, width_m)))
        merged = []
        for lo, hi in sorted(doors):
            if merged and lo <= merged[-1][1]:
                merged[-1] = (merged[-1][0], max(hi, merged[-1][1]))
            else:
                merged.append((lo, hi))
        out.append(dict(at_m=at, doors=[(round(lo, 3), round(hi, 3)) for lo, hi in merged]))
    return out


def partition_segments(building: Scene) -> list:
    """A building's partitions as wall segments in the map frame, ``[((x0, y0), (x1, y1)), ...]``,
    the doorways left open (for a floor plan)."""
    shift, axis = np.asarray(building.truth["shift_m"], float), int(building.truth.get("partition_axis", 0))
    out = []
    for wall in building.truth.get("partitions") or []:
        edges = [0.0]
        for lo, hi in wall["doors"]:
            edges += [lo, hi]
        edges.append(float(building.room_m[1 - axis]))
        for lo, hi in zip(edges[::2], edges[1::2]):
            if hi > lo:
                a, b = np.zeros(2), np.zeros(2)
                a[axis] = b[axis] = wall["at_m"]
                a[1 - axis], b[1 - axis] = lo, hi
                out.append((tuple((a - shift).tolist()), tuple((b - shift).tolist())))
    return out


def visible_through_doors(sensor_m, point_m, partitions: list[dict], *, axis: int,
                          door_height_m: float = DOOR_HEIGHT_M) -> bool:
    """Whether the straight line from the sensor to a point passes every partition between them
    through a doorway (the partitions floor to ceiling, a doorway ``door_height_m`` high)."""
    s, p = np.asarray(sensor_m, float), np.asarray(point_m, float)
    across = 1 - axis
    for wall in partitions:
        at = wall["at_m"]
        if (s[axis] - at) * (p[axis] - at) > 0 or s[axis] == p[axis]:
            continue  # both on one side (a point on the plane itself must be in a doorway)
        t = (at - s[axis]) / (p[axis] - s[axis])
        c, z = s[across] + t * (p[across] - s[across]), s[2] + t * (p[2] - s[2])
        if not (z <= door_height_m and any(lo <= c <= hi for lo, hi in wall["doors"])):
            return False
    return True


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
                   clear_m: float = 0.8, layout: str = "hall", n_rooms: int | None = None) -> Scene:
    """A hall around the path with the mapped dishes on poles and clutter at least ``clear_m``
    from the path (``layout="aisle"``: with shelf rows, :func:`aisle_shelves`; ``"rooms"``: cut
    into ``n_rooms`` rooms, default one per 12 m of the hall's length, by partitions with
    doorways, :func:`room_partitions`). The returned scene's sensor pose is the path's start;
    :func:`scene_at` moves it."""
    if layout not in LAYOUTS:
        raise InputError(f"unknown building layout {layout!r}", f"use one of {', '.join(LAYOUTS)}")
    rng = np.random.default_rng(seed)
    pts = np.concatenate([truth.xy, world.positions_m[:, :2]])
    lo, hi = pts.min(0) - margin_m, pts.max(0) + margin_m
    shift = -lo  # the scene's room starts at the origin
    # tall enough for its highest dish (a map may hang them high)
    height_m = max(float(height_m), float(world.positions_m[:, 2].max()) + 0.5)
    room = (float(hi[0] - lo[0]), float(hi[1] - lo[1]), height_m)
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
    partitions, axis = [], int(room[1] > room[0])
    if layout == "rooms":
        n = max(2, int(round(room[axis] / 12.0))) if n_rooms is None else n_rooms
        partitions = room_partitions(path, world.positions_m[:, :2] + shift, length_m=room[axis],
                                     width_m=room[1 - axis], axis=axis, n_rooms=n)
        # clutter stays clear of the partitions (a box through a wall would be heard from both rooms)
        clutter = [c for c in clutter if c["kind"] == "wall" or not partitions or
                   min(abs(c["position_m"][axis] - w["at_m"]) for w in partitions) > 0.5]
    first, more = landmarks[0], landmarks[1:]
    scene = Scene(seed=seed, room_m=room, wall_reflection=0.8, sensor_position_m=(float(path[0, 0]), float(path[0, 1]), 0.5),
                  sensor_yaw_deg=float(np.rad2deg(truth.yaw[0])), sensor_pitch_deg=0.0, temperature_c=20.0,
                  humidity_pct=50.0, source_level_db=105.0, landmark={k: v for k, v in first.items() if k != "mount"},
                  mount=first["mount"], clutter=clutter, more_landmarks=more, floor_multipath=True)
    scene.truth = {"shift_m": shift.tolist(), "partitions": partitions, "partition_axis": axis}
    return scene


def scene_at(building: Scene, pose, *, sensor_height_m: float, seed: int) -> Scene:
    """The building seen from one pose (world frame x, y, yaw in radians). In a building with
    rooms: the room the sensor is in as the scene's room, and of the other rooms only what the
    sensor sees through the doorways (dishes with their mounts, clutter)."""
    shift = building.truth["shift_m"]
    sensor = (float(pose[0] + shift[0]), float(pose[1] + shift[1]), float(sensor_height_m))
    s = dataclasses.replace(building, seed=int(seed), sensor_position_m=sensor, sensor_yaw_deg=float(np.rad2deg(pose[2])))
    partitions = building.truth.get("partitions") or []
    if partitions:
        s = _room_view(s, partitions, int(building.truth["partition_axis"]))
    s.truth = scene_truth(s)
    return s


def _room_view(s: Scene, partitions: list[dict], axis: int) -> Scene:
    """:func:`scene_at`'s scene in a building with rooms: the sensor's room, moved to start at the
    origin, and what is visible from the sensor through the doorways."""
    sensor = np.asarray(s.sensor_position_m, float)
    edges = [0.0] + [w["at_m"] for w in partitions] + [float(s.room_m[axis])]
    k = int(np.searchsorted(edges, sensor[axis]) - 1)
    k = min(max(k, 0), len(edges) - 2)
    lo, hi = edges[k], edges[k + 1]
    move = np.zeros(3)
    move[axis] = -lo

    def seen(p) -> bool:
        return visible_through_doors(sensor, p, partitions, axis=axis)

    def moved(p):
        return (np.asarray(p, float) + move[:len(p)]).tolist()

    def moved_mount(m: dict) -> dict:
        m = dict(m)
        for key in ("top_m", "head_m"):
            if key in m:
                m[key] = moved(m[key])
        return m

    landmarks = [(dict(lm), m) for lm, m in s.landmarks if seen(lm["position_m"])]
    for lm, m in landmarks:
        lm["position_m"] = moved(lm["position_m"])
        lm.pop("mount", None)
    clutter = []
    for c in s.clutter:
        if c["kind"] == "wall":  # shelf faces are the aisle's; a building with rooms has none
            clutter.append({**c, "start_m": moved(c["start_m"][:2]), "end_m": moved(c["end_m"][:2])})
            continue
        if seen(c["position_m"]):
            clutter.append({**c, "position_m": moved(c["position_m"])})
    room = list(s.room_m)
    room[axis] = hi - lo
    first = landmarks[0] if landmarks else (None, dict(kind="wall", plane=0))
    more = [{**lm, "mount": moved_mount(m)} for lm, m in landmarks[1:]]
    # the room's end planes are partitions (or the hall's own walls) with the doorways in them
    openings = []
    for plane, wall in ((2 * axis, partitions[k - 1] if k > 0 else None),
                        (2 * axis + 1, partitions[k] if k < len(partitions) else None)):
        for lo_d, hi_d in (wall or {}).get("doors", []):
            openings.append(dict(plane=plane, lo=[lo_d, 0.0], hi=[hi_d, DOOR_HEIGHT_M]))
    clutter += next_room_walls(partitions, edges, k, axis=axis, offset_m=lo, reflection=s.wall_reflection)
    return dataclasses.replace(s, room_m=tuple(room), sensor_position_m=tuple(moved(sensor)), landmark=first[0],
                               mount=moved_mount(first[1]), clutter=clutter, more_landmarks=more, openings=openings)


def _minus(intervals: list, holes: list) -> list:
    """``intervals`` (lo, hi) with ``holes`` taken out."""
    out = list(intervals)
    for h_lo, h_hi in holes:
        cut = []
        for a, b in out:
            if h_hi <= a or h_lo >= b:
                cut.append((a, b))
                continue
            if a < h_lo:
                cut.append((a, h_lo))
            if h_hi < b:
                cut.append((h_hi, b))
        out = cut
    return out


def next_room_walls(partitions: list[dict], edges: list, k: int, *, axis: int, offset_m: float,
                    reflection: float) -> list[dict]:
    """The next rooms' far walls as heard from room ``k`` through its doorways: for each doorway
    of the room's end partitions, the part of the next room's far plane (its other partition, or
    the hall's end wall) straight behind the doorway, as a wall ``DOOR_HEIGHT_M`` high (less that
    partition's own doorways, which reflect nothing), in the room's coordinates (``offset_m`` its
    start along ``axis``).

    A plane parallel to the partition echoes from the foot of the perpendicular from the sensor,
    and that line crosses the partition at the same lateral place and height: so the wall's
    specular echo (:meth:`~echomark.simulate.scene.SceneRenderer.add_wall`) is heard exactly
    when the sensor stands in front of the doorway, below its lintel. Diffraction at the doorway's
    edges and sound that goes on through a second doorway are left out.
    """
    out = []
    for wall_i, far_i, far_plane in ((k - 1, k - 2, edges[k - 1] if k >= 1 else None),
                                     (k, k + 1, edges[k + 2] if k + 2 < len(edges) else None)):
        if not 0 <= wall_i < len(partitions) or far_plane is None:
            continue
        far_doors = partitions[far_i]["doors"] if 0 <= far_i < len(partitions) else []
        at = float(far_plane) - offset_m
        for a, b in _minus([tuple(d) for d in partitions[wall_i]["doors"]], [tuple(d) for d in far_doors]):
            ends = ([at, a], [at, b]) if axis == 0 else ([a, at], [b, at])
            out.append(dict(kind="wall", start_m=ends[0], end_m=ends[1], height_m=DOOR_HEIGHT_M, reflection=reflection))
    return out


def rendered_detections(truth: Trajectory, world: LandmarkMap, detector, *, seed: int,
                        sensor_height_m: float = DEMO_SENSOR_HEIGHT_M, layout: str = "hall",
                        progress: bool = True, on_recording=None, n_rooms: int | None = None
                        ) -> tuple[list[list[Detection]], float]:
    """Detections per pose from rendered measurements, and the detector's median ms per measurement.

    ``on_recording(i, recording)``, if given, receives each rendered measurement (e.g. to save
    the drive as recorded data)."""
    import time

    from ..simulate.scene import render

    building = building_scene(truth, world, seed=seed, layout=layout, n_rooms=n_rooms)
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
