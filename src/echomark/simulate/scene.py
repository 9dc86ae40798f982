"""Scenes and their measurements: a landmark on a tripod in a cluttered room, seen by an eRTIS sensor.

A scene is a plain description (room, sensor pose, landmark and mount, clutter, air) with its
ground truth; :func:`render` turns it into a 32-channel recording. Everything random takes a
seed; the same seed gives the same scene and the same recording.

Echo synthesis, per microphone m and frequency f (band 15-90 kHz, where the call lives)::

    X_m(f) = S(f) * sum_paths  D_e(f, departure) * F_path(f) * exp(-j 2 pi f L_m / c) * a(f, L_m) / G_m

* S: the call's spectrum at 1 m on the emitter's axis (source level, Pa);
* D_e: the emitter's directivity, a baffled piston of radius ``emitter_radius_m``;
* F_path: the scatterer's far-field backscatter f (m) from its precomputed table at the angle
  between its axis and the bisector of the emitter and array-centre directions (dishes, the
  mount's cylinders), the PO facet formula for box faces, a power law for small scatterers and
  edges, or a reflection coefficient for a wall image source;
* exact path lengths L_m = |E - P| + |P - M_m| (image sources: |E' - M_m|), spherical spreading
  G_m = |E - P| |P - M_m|, ISO 9613-1 absorption a over the path;
* plus the direct emitter-to-microphone burst, per-microphone gain (+/- 1 dB) and delay mismatch,
  and MEMS self-noise at the datasheet level (64 dB(A) SNR, -26 dBFS/Pa), optionally 1-bit PDM.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numba
import numpy as np
from scipy import fft as sfft

from ..dsp.grids import sensor_rotation
from ..errors import InputError
from ..sensor.call import Call, speed_of_sound
from ..sensor.directivity import Directivity, piston_directivity
from ..sensor.geometry import ArrayGeometry, ertis_v3d1
from ..sensor.recording import Recording
from .landmarks import PAPER_RADII_MM, Dish
from .propagation import absorption_db_per_m
from .tables import cylinder_table, dish_table

P_REF = 20e-6
#: table and chair legs come in a few sizes (each size is one cached table)
LEG_RADII_M = (0.01, 0.015, 0.02, 0.025)


@dataclass(frozen=True)
class SensorModel:
    """The eRTIS-like sensor: geometry, call, emitter and microphones.

    source_level_db: peak sound pressure of the call at 1 m on axis, dB re 20 uPa.
    sensitivity_dbfs_per_pa, snr_dba: digital MEMS datasheet figures (full scale = +/-1).
    """

    geometry: ArrayGeometry = field(default_factory=ertis_v3d1)
    call: Call | None = None
    fs_hz: float = 450e3
    n_samples: int = 16384
    emitter_radius_m: float = 0.005
    source_level_db: float = 105.0
    sensitivity_dbfs_per_pa: float = -26.0
    snr_dba: float = 64.0
    gain_mismatch_db: float = 1.0
    delay_mismatch_s: float = 0.2e-6
    #: the direct emitter-to-microphone burst relative to free-field radiation: the housing and
    #: the board shield the microphones from the emitter's side (-34 dB keeps it near 0.3 FS)
    direct_path_gain: float = 0.02
    #: emitter frequency response: (freqs_hz, gains_db) breakpoints, linear in dB between; None = flat
    emitter_response_db: tuple | None = None
    #: microphone directivity: a baffled piston of this port radius facing +x; 0 = omnidirectional
    mic_port_radius_m: float = 0.0

    def __post_init__(self):
        if self.emitter_radius_m <= 0 or self.mic_port_radius_m < 0:
            raise InputError("emitter radius must be positive and the microphone port radius not negative",
                             "give emitter_radius_m > 0, e.g. 0.005, and mic_port_radius_m >= 0 (0 = omnidirectional)")
        if self.n_samples < 1024:
            raise InputError(f"n_samples must be at least 1024, got {self.n_samples}",
                             "give n_samples >= 1024, e.g. 16384 (the default)")

    def the_call(self) -> Call:
        return self.call or Call.default(self.fs_hz)

    def directivity(self) -> Directivity:
        """This sensor's emitter and microphone directivity, as the front end's equaliser takes it."""
        return Directivity(emitter_radius_m=self.emitter_radius_m, mic_port_radius_m=self.mic_port_radius_m)

    @property
    def fs_per_pa(self) -> float:
        """Digital output (full scale 1) per pascal, peak for peak."""
        return 10 ** (self.sensitivity_dbfs_per_pa / 20)

    @property
    def noise_rms(self) -> float:
        """Self-noise RMS in full-scale units over 0 - fs/2 (flat density, A-weighted figure over 20 kHz)."""
        dbfs_20k = self.sensitivity_dbfs_per_pa - self.snr_dba
        return (10 ** (dbfs_20k / 20) / np.sqrt(2)) * np.sqrt(self.fs_hz / 2 / 20e3)


@dataclass
class Scene:
    """A scene and its ground truth (metres, degrees, world frame z up)."""

    seed: int
    room_m: tuple
    wall_reflection: float
    sensor_position_m: tuple
    sensor_yaw_deg: float
    sensor_pitch_deg: float
    temperature_c: float
    humidity_pct: float
    source_level_db: float
    landmark: dict | None  # class_index, radius_mm, tolerance_mm, position_m, orientation_deg, axis
    mount: dict  # the first landmark's (an empty scene's lone tripod); "kind": tripod (default), pole, wall
    clutter: list
    truth: dict = field(default_factory=dict)
    #: the second to fourth landmark of a robot scene, each with its own "mount"
    more_landmarks: list = field(default_factory=list)
    sensor_roll_deg: float = 0.0
    #: the landmarks' echoes also by way of the floor (one bounce on either leg, and both): the
    #: ghosts at a mirrored elevation a robot must not map, and a late echo from the dish itself
    floor_multipath: bool = False
    #: this scene's sensor: SensorModel fields that differ from the defaults (see :meth:`sensor_model`)
    sensor: dict = field(default_factory=dict)
    #: openings in the room's planes (doorways): ``{"plane": p, "lo": [u, v], "hi": [u, v]}`` with
    #: p in :data:`ROOM_PLANE_AXES` order and (u, v) the plane's other two coordinates in axis
    #: order; a room image whose path meets a plane inside one of its openings is left out (the
    #: sound goes through; what lies beyond is the caller's to add)
    openings: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)

    def sensor_model(self, base: "SensorModel | None" = None) -> "SensorModel":
        """The sensor this scene was drawn with: ``base`` (default :class:`SensorModel`) with the
        scene's own noise, burst, mismatch and emitter response."""
        from dataclasses import replace

        kw = dict(self.sensor)
        if "emitter_response_db" in kw:
            kw["emitter_response_db"] = tuple(tuple(v) for v in kw["emitter_response_db"])
        return replace(base or SensorModel(), **kw)

    @property
    def landmarks(self) -> list[tuple[dict, dict]]:
        """Every landmark with its mount: ``[(landmark, mount), ...]`` (empty for an empty scene)."""
        first = [] if self.landmark is None else [(self.landmark, self.mount)]
        return first + [(lm, lm["mount"]) for lm in self.more_landmarks]


@dataclass(frozen=True)
class SceneConfig:
    """Ranges of the randomised quantities (uniform unless said otherwise)."""

    room_x_m: tuple = (4.0, 9.0)
    room_y_m: tuple = (3.0, 7.0)
    room_z_m: tuple = (2.5, 3.5)
    wall_reflection: tuple = (0.8, 0.97)
    sensor_height_m: tuple = (0.6, 1.6)
    range_m: tuple = (0.5, 3.0)
    orientation_deg: tuple = (-60.0, 60.0)
    bearing_deg: tuple = (0.0, 0.0)
    elevation_deg: tuple = (0.0, 0.0)
    temperature_c: tuple = (15.0, 30.0)
    humidity_pct: tuple = (25.0, 75.0)
    source_level_db: tuple = (102.0, 108.0)
    tolerance_mm: float = 0.2
    n_legs: tuple = (0, 8)
    n_boxes: tuple = (0, 4)
    n_points: tuple = (5, 40)
    n_wall_points: tuple = (10, 60)
    classes_mm: tuple = PAPER_RADII_MM
    # -- as a robot meets landmarks (the defaults are the paper's set-up; these draw from their own
    #    random stream, so the paper's scenes stay what they were) --
    #: landmarks in a landmark scene, (min, max) inclusive
    n_landmarks: tuple = (1, 1)
    #: the chance that a further landmark stands near one already placed (6-20 deg, +/-0.3 m away)
    cluster_fraction: float = 0.0
    sensor_pitch_deg: tuple = (0.0, 0.0)
    sensor_roll_deg: tuple = (0.0, 0.0)
    #: the dish's axis tilted up or down from the horizontal
    tilt_deg: tuple = (0.0, 0.0)
    #: of the landmarks, the fraction on a pole and the fraction flat on a wall (the rest on tripods)
    pole_fraction: float = 0.0
    wall_fraction: float = 0.0
    #: whether the landmarks' echoes also arrive by way of the floor (see :class:`Scene`)
    floor_multipath: bool = False
    # -- the sensor, drawn per scene (defaults: the datasheet's sensor, SensorModel()); the one real
    #    recording is noisier and has a stronger direct burst (SENSOR_FACTS), so a robot set spans both --
    #: microphone self-noise above the datasheet's (dB)
    noise_excess_db: tuple = (0.0, 0.0)
    direct_path_gain: tuple = (0.02, 0.02)
    gain_mismatch_db: tuple = (1.0, 1.0)
    delay_mismatch_us: tuple = (0.2, 0.2)
    #: the emitter's response tilted across 20-90 kHz by this many dB (high end minus low end)
    emitter_slope_db: tuple = (0.0, 0.0)

    def __post_init__(self):
        if not 0 < self.range_m[0] <= self.range_m[1]:
            raise InputError(f"landmark range must be positive, got {self.range_m}",
                             "give range_m as (min, max) in metres with 0 < min <= max, e.g. (0.5, 3.0)")
        if max(abs(self.bearing_deg[0]), abs(self.bearing_deg[1])) >= 90 or \
                max(abs(self.elevation_deg[0]), abs(self.elevation_deg[1])) >= 90:
            raise InputError(f"bearing {self.bearing_deg} / elevation {self.elevation_deg} puts the landmark behind "
                             "the sensor", "keep both within (-90, 90) degrees")
        lo, hi = self.n_landmarks
        if not (float(lo).is_integer() and float(hi).is_integer() and 1 <= lo <= hi <= 8):
            raise InputError(f"n_landmarks must be whole numbers 1 <= min <= max <= 8, got {self.n_landmarks}",
                             "e.g. n_landmarks=(1, 4)")
        fractions = (self.cluster_fraction, self.pole_fraction, self.wall_fraction)
        if not all(0 <= f <= 1 for f in fractions) or self.pole_fraction + self.wall_fraction > 1:
            raise InputError(f"cluster / pole / wall fractions must be within 0..1 (pole + wall <= 1), got {fractions}",
                             "e.g. cluster_fraction=0.3, pole_fraction=0.25, wall_fraction=0.25")
        for name in ("sensor_pitch_deg", "sensor_roll_deg", "tilt_deg"):
            if max(abs(v) for v in getattr(self, name)) > 45:
                raise InputError(f"{name} {getattr(self, name)} is beyond +/-45 deg", f"e.g. {name}=(-10.0, 10.0)")
        if not self.classes_mm or min(self.classes_mm) <= 0:
            raise InputError(f"classes must be positive radii in mm, got {self.classes_mm}",
                             "give classes_mm as one or more radii > 0, e.g. the paper's PAPER_RADII_MM (10-55 mm)")


#: Scenes as a robot meets landmarks: any bearing, elevation and range in view, 1-4
#: landmarks (some close together) on tripods, poles and walls, turned and tilted, the sensor low
#: or high, pitched and rolled, in rooms and halls up to 14 m, 0-40 degC air, and a sensor whose
#: noise, direct burst, mismatch and emitter response span the datasheet's and the real sample's.
ROBOT_SCENE = dict(room_x_m=(6.0, 14.0), room_y_m=(3.0, 10.0), room_z_m=(2.6, 4.5), wall_reflection=(0.6, 0.97),
                   sensor_height_m=(0.2, 1.5), range_m=(0.5, 5.0), bearing_deg=(-70.0, 70.0),
                   elevation_deg=(-40.0, 40.0), temperature_c=(0.0, 40.0), humidity_pct=(10.0, 95.0),
                   source_level_db=(100.0, 110.0), n_legs=(0, 12), n_boxes=(0, 6), n_points=(5, 60),
                   n_wall_points=(10, 100), n_landmarks=(1, 4), cluster_fraction=0.3,
                   sensor_pitch_deg=(-10.0, 10.0), sensor_roll_deg=(-10.0, 10.0), tilt_deg=(-15.0, 15.0),
                   pole_fraction=0.25, wall_fraction=0.25, floor_multipath=True, noise_excess_db=(0.0, 15.0),
                   direct_path_gain=(0.02, 0.25), gain_mismatch_db=(0.5, 2.0), delay_mismatch_us=(0.1, 0.5),
                   emitter_slope_db=(-6.0, 6.0))
#: the kinds of scene the demo and the simulated sensor draw: the paper's set-up, or as a robot meets them
SCENE_KINDS = ("paper", "robot")


def scene_config(kind: str) -> "SceneConfig":
    """The :class:`SceneConfig` of a scene kind (:data:`SCENE_KINDS`): ``"paper"`` the defaults,
    ``"robot"`` :data:`ROBOT_SCENE`."""
    if kind not in SCENE_KINDS:
        raise InputError(f"scene kind {kind!r} is not one of {SCENE_KINDS}", "use paper or robot (--scene)")
    return SceneConfig(**ROBOT_SCENE) if kind == "robot" else SceneConfig()


#: the mount kinds a landmark stands on
MOUNT_KINDS = ("tripod", "pole", "wall")
#: dish centres closer than this would overlap (the largest dish with its plate is 0.13 m across)
MIN_LANDMARK_SEPARATION_M = 0.25


def _wall_hit(origin, direction, room) -> tuple[np.ndarray, int] | None:
    """Where a ray from inside the room first meets a side wall (x or y plane): (point, plane);
    None when it meets the floor or ceiling first."""
    best = None
    for plane in range(6):
        ax = ROOM_PLANE_AXES[plane]
        at = 0.0 if plane % 2 == 0 else room[ax]
        if abs(direction[ax]) < 1e-12:
            continue
        t = (at - origin[ax]) / direction[ax]
        if t > 1e-9 and (best is None or t < best[0]):
            best = (t, plane)
    if best is None or ROOM_PLANE_AXES[best[1]] == 2:
        return None
    return origin + best[0] * direction, best[1]


def _inward_normal(plane: int) -> np.ndarray:
    """The unit normal of a room plane (:data:`ROOM_PLANE_AXES` order) pointing into the room."""
    n = np.zeros(3)
    n[ROOM_PLANE_AXES[plane]] = 1.0 if plane % 2 == 0 else -1.0
    return n


def _signed_turn_deg(axis, towards_sensor) -> float:
    """The dish's turn about the vertical away from facing the sensor (deg, counter-clockwise +)."""
    a = np.arctan2(axis[1], axis[0]) - np.arctan2(towards_sensor[1], towards_sensor[0])
    return float(np.rad2deg((a + np.pi) % (2 * np.pi) - np.pi))


def _tilted(axis_h, tilt_deg) -> np.ndarray:
    t = np.deg2rad(tilt_deg)
    return np.cos(t) * axis_h + np.sin(t) * np.array([0.0, 0.0, 1.0])


def _mount_kind(extra, config) -> str:
    x = extra.random()
    return "pole" if x < config.pole_fraction else ("wall" if x < config.pole_fraction + config.wall_fraction
                                                     else "tripod")


def _mount_for(kind: str, lm: np.ndarray, axis: np.ndarray, depth_m: float, plane: int | None) -> dict:
    back = lm - axis * (depth_m + 0.02)  # behind the backplate
    if kind == "tripod":
        return dict(kind="tripod", head_m=back.tolist(), head_radius_m=0.03, head_length_m=0.06)
    if kind == "pole":
        return dict(kind="pole", top_m=back.tolist(), radius_m=0.02)
    return dict(kind="wall", plane=int(plane))


def random_scene(seed: int, *, empty: bool = False, config: SceneConfig = SceneConfig()) -> Scene:
    """Draw a scene. ``empty``: no landmark (the mount still stands somewhere), the sensor at a random
    place looking in a random direction.

    With the default config it is the paper's set-up: one dish on a tripod, facing the sensor at
    its own height, turned about the vertical. The robot fields of :class:`SceneConfig` add more
    landmarks, sensor pitch and roll, tilted dishes, poles and wall mounts; they draw from a second
    random stream, so that the paper's scenes do not change with them.
    """
    from ..dsp.grids import unit_vectors

    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"a scene seed is a whole number >= 0, got {seed!r}", "e.g. random_scene(7)")
    rng = np.random.default_rng(seed)
    extra = np.random.default_rng([int(seed), 0x5EC0])  # the robot fields' own stream
    u = lambda r: float(rng.uniform(*r))  # noqa: E731
    ue = lambda r: float(extra.uniform(*r))  # noqa: E731
    room = (u(config.room_x_m), u(config.room_y_m), u(config.room_z_m))
    margin = 0.4
    h = min(u(config.sensor_height_m), room[2] - 0.3)
    roll = ue(config.sensor_roll_deg)
    paper = [float(r) for r in PAPER_RADII_MM]

    def inside(p) -> bool:
        return margin < p[0] < room[0] - margin and margin < p[1] < room[1] - margin and 0.3 < p[2] < room[2] - 0.2

    def place(kind, s_pos, R, r, bearing, elev, radius_mm):
        """The dish's rim-plane centre for a landmark drawn at (r, bearing, elev), or None."""
        d = R @ unit_vectors(bearing, elev)
        if kind != "wall":
            lm = s_pos + r * d
            return (lm, None) if inside(lm) else None
        hit = _wall_hit(s_pos, d, room)
        if hit is None:
            return None
        point, plane = hit
        dish = Dish.paper(radius_mm)
        lm = point + _inward_normal(plane) * (dish.depth_m + dish.plate_thickness_m)
        r_lm = np.linalg.norm(lm - s_pos)
        ok = config.range_m[0] <= r_lm <= config.range_m[1] and 0.3 < lm[2] < room[2] - 0.2
        return (lm, plane) if ok else None

    def landmark_dict(k, lm, s_pos, kind, plane, gamma, tolerance):
        radius = float(config.classes_mm[k])
        to_sensor = s_pos - lm
        if kind == "wall":  # the plate flat on the wall: the rim plane a dish's depth and a plate in front
            ax = ROOM_PLANE_AXES[plane]
            inward = _inward_normal(plane)
            dish = Dish.paper(radius)
            lm = lm.copy()
            lm[ax] = (0.0 if plane % 2 == 0 else room[ax]) + inward[ax] * (dish.depth_m + dish.plate_thickness_m)
            to_sensor = s_pos - lm
            axis, gamma, tilt = inward, _signed_turn_deg(inward, to_sensor), 0.0
        else:
            heading = np.rad2deg(np.arctan2(to_sensor[1], to_sensor[0]))
            tilt = ue(config.tilt_deg)
            axis = _tilted(sensor_rotation(heading + gamma, 0.0) @ np.array([1.0, 0, 0]), tilt)
        # the class is the paper's class index whenever the radius is one of the ten (datasets use
        # those names), else the index within config.classes_mm
        out = dict(class_index=paper.index(radius) if radius in paper else k, radius_mm=radius,
                   tolerance_mm=tolerance, position_m=lm.tolist(), orientation_deg=gamma, axis=axis.tolist())
        if tilt or kind != "tripod":
            out["tilt_deg"] = tilt
        return out, _mount_for(kind, lm, axis, Dish.paper(radius).depth_m, plane)

    landmark, more = None, []
    if not empty:
        pitch = ue(config.sensor_pitch_deg)
        kind = _mount_kind(extra, config)
        # the sensor faces the landmark; both inside the room with a margin
        for _ in range(200):
            r = u(config.range_m)
            yaw = float(rng.uniform(-180, 180))
            bearing, elev = u(config.bearing_deg), u(config.elevation_deg)
            s_pos = np.array([rng.uniform(margin, room[0] - margin), rng.uniform(margin, room[1] - margin), h])
            R = sensor_rotation(yaw, pitch, roll)
            placed = place(kind, s_pos, R, r, bearing, elev, config.classes_mm[0] if kind != "wall" else 55.0)
            if placed is not None:
                lm, plane = placed
                if kind == "wall":  # a plate flat on the wall turns as the sensor sees it: keep it in range
                    turn = _signed_turn_deg(_inward_normal(plane), s_pos - lm)
                    if not config.orientation_deg[0] <= turn <= config.orientation_deg[1]:
                        continue
                break
        else:
            raise InputError("could not place the landmark inside the room", "widen the room or shorten the range")
        k = int(rng.integers(len(config.classes_mm)))
        gamma = u(config.orientation_deg)
        landmark, mount = landmark_dict(k, lm, s_pos, kind, plane, gamma, float(rng.normal(0, config.tolerance_mm / 2)))
        if kind == "tripod" and not landmark.get("tilt_deg"):
            mount.pop("kind")  # the paper's mount, as it always was
        placed_at = [(lm, r, bearing, elev)]
        n_more = int(extra.integers(config.n_landmarks[0], config.n_landmarks[1] + 1)) - 1
        for _ in range(n_more):
            for _try in range(100):
                if extra.random() < config.cluster_fraction:
                    _, r0, b0, e0 = placed_at[int(extra.integers(len(placed_at)))]
                    r_j = float(np.clip(r0 + ue((-0.3, 0.3)), *config.range_m))
                    b_j = float(np.clip(b0 + extra.choice([-1, 1]) * ue((6.0, 20.0)), *config.bearing_deg))
                    e_j = float(np.clip(e0 + ue((-5.0, 5.0)), *config.elevation_deg))
                else:
                    r_j, b_j, e_j = ue(config.range_m), ue(config.bearing_deg), ue(config.elevation_deg)
                kind_j = _mount_kind(extra, config)
                k_j = int(extra.integers(len(config.classes_mm)))
                got = place(kind_j, s_pos, R, r_j, b_j, e_j, config.classes_mm[k_j])
                if got is None or min(np.linalg.norm(got[0] - p[0]) for p in placed_at) < MIN_LANDMARK_SEPARATION_M:
                    continue
                lm_j, plane_j = got
                gamma_j = ue(config.orientation_deg)
                lmd, mount_j = landmark_dict(k_j, lm_j, s_pos, kind_j, plane_j, gamma_j,
                                             float(extra.normal(0, config.tolerance_mm / 2)))
                if not config.orientation_deg[0] <= lmd["orientation_deg"] <= config.orientation_deg[1]:
                    continue
                lmd["mount"] = mount_j
                more.append(lmd)
                placed_at.append((lm_j, r_j, b_j, e_j))
                break
    else:
        s_pos = np.array([rng.uniform(margin, room[0] - margin), rng.uniform(margin, room[1] - margin), h])
        yaw = float(rng.uniform(-180, 180))
        pitch = float(rng.uniform(-10, 10))
        mount_top = np.array([rng.uniform(margin, room[0] - margin), rng.uniform(margin, room[1] - margin),
                              u(config.sensor_height_m)])
        mount = dict(head_m=mount_top.tolist(), head_radius_m=0.03, head_length_m=0.06)
    clutter = []
    for _ in range(int(rng.integers(*config.n_legs))):
        clutter.append(dict(kind="leg", position_m=[rng.uniform(0, room[0]), rng.uniform(0, room[1]), 0.0],
                            radius_m=float(rng.choice(LEG_RADII_M)), length_m=float(rng.uniform(0.4, 0.9))))
    for _ in range(int(rng.integers(*config.n_boxes))):
        clutter.append(dict(kind="box", position_m=[rng.uniform(0, room[0]), rng.uniform(0, room[1]), 0.0],
                            size_m=[float(rng.uniform(0.2, 0.8)), float(rng.uniform(0.2, 0.8)),
                                    float(rng.uniform(0.2, 1.0))], yaw_deg=float(rng.uniform(0, 90))))
    for _ in range(int(rng.integers(*config.n_wall_points))):
        # rough wall surfaces: weak scatterers on the planes, strength rising with frequency
        axis_i = int(rng.integers(3))
        p = [rng.uniform(0, room[0]), rng.uniform(0, room[1]), rng.uniform(0, room[2])]
        p[axis_i] = room[axis_i] * int(rng.integers(2))
        clutter.append(dict(kind="point", position_m=p, amplitude_m=float(rng.rayleigh(0.001)),
                            exponent=float(rng.uniform(1.0, 2.0)), phase=float(rng.uniform(0, 2 * np.pi))))
    for _ in range(int(rng.integers(*config.n_points))):
        clutter.append(dict(kind="point", position_m=[rng.uniform(0, room[0]), rng.uniform(0, room[1]),
                                                      rng.uniform(0, room[2])],
                            amplitude_m=float(rng.rayleigh(0.003)), exponent=float(rng.uniform(0.0, 2.0)),
                            phase=float(rng.uniform(0, 2 * np.pi))))
    sensor = {}
    defaults = SceneConfig()
    if config.noise_excess_db != defaults.noise_excess_db:
        sensor["snr_dba"] = SensorModel.snr_dba - ue(config.noise_excess_db)
    if config.direct_path_gain != defaults.direct_path_gain:
        sensor["direct_path_gain"] = ue(config.direct_path_gain)
    if config.gain_mismatch_db != defaults.gain_mismatch_db:
        sensor["gain_mismatch_db"] = ue(config.gain_mismatch_db)
    if config.delay_mismatch_us != defaults.delay_mismatch_us:
        sensor["delay_mismatch_s"] = ue(config.delay_mismatch_us) * 1e-6
    if config.emitter_slope_db != defaults.emitter_slope_db:
        slope = ue(config.emitter_slope_db)
        sensor["emitter_response_db"] = ((20e3, 90e3), (-slope / 2, slope / 2))
    scene = Scene(seed, room, u(config.wall_reflection), tuple(s_pos.tolist()), yaw, pitch, u(config.temperature_c),
                  u(config.humidity_pct), u(config.source_level_db), landmark, mount, clutter,
                  more_landmarks=more, sensor_roll_deg=roll, floor_multipath=bool(config.floor_multipath),
                  sensor=sensor)
    scene.truth = scene_truth(scene)
    return scene


def landmark_truth(scene: Scene, landmark: dict, mount: dict | None = None) -> dict:
    """One landmark's class, pose and range / azimuth / elevation from the sensor (array centre)."""
    R = sensor_rotation(scene.sensor_yaw_deg, scene.sensor_pitch_deg, scene.sensor_roll_deg)
    local = R.T @ (np.asarray(landmark["position_m"]) - np.asarray(scene.sensor_position_m))
    rng = float(np.linalg.norm(local))
    out = dict(class_index=landmark["class_index"], class_name=f"R{landmark['radius_mm']:.0f}",
               radius_mm=landmark["radius_mm"], orientation_deg=landmark["orientation_deg"],
               range_m=rng, azimuth_deg=float(np.rad2deg(np.arctan2(local[1], local[0]))),
               elevation_deg=float(np.rad2deg(np.arcsin(local[2] / rng))))
    if "tilt_deg" in landmark or (mount or {}).get("kind", "tripod") != "tripod":
        out.update(tilt_deg=float(landmark.get("tilt_deg", 0.0)), mount=(mount or {}).get("kind", "tripod"),
                   position_sensor_m=local.tolist())
    if scene.floor_multipath:  # where the dish's image in the floor appears (its ghost, see Scene)
        image = np.asarray(landmark["position_m"], dtype=np.float64) * np.array([1.0, 1.0, -1.0])
        ghost = R.T @ (image - np.asarray(scene.sensor_position_m))
        # one bounce: (direct + image distance) / 2, from the image and from the dish; two: the image's
        out.update(ghost_range_m=float((rng + np.linalg.norm(ghost)) / 2),
                   ghost_azimuth_deg=float(np.rad2deg(np.arctan2(ghost[1], ghost[0]))),
                   ghost_elevation_deg=float(np.rad2deg(np.arcsin(ghost[2] / np.linalg.norm(ghost)))),
                   image_range_m=float(np.linalg.norm(ghost)))
    return out


def scene_truth(scene: Scene) -> dict:
    """The (first) landmark's truth (:func:`landmark_truth`), and under ``"landmarks"`` every
    landmark's when the scene has more than one."""
    if scene.landmark is None:
        return dict(class_index=-1, class_name="empty")
    out = landmark_truth(scene, scene.landmark, scene.mount)
    if scene.more_landmarks:
        out["landmarks"] = [landmark_truth(scene, lm, m) for lm, m in scene.landmarks]
    return out


def truth_landmarks(truth: dict) -> list[dict]:
    """Every landmark of a scene's truth (the one of a paper scene, all of a robot scene)."""
    if truth.get("class_index", -1) < 0:
        return []
    return truth.get("landmarks", [truth])


@numba.njit(parallel=True, cache=True)
def _accumulate(Fr, Fi, Ar, tau, f0, df):  # pragma: no cover - compiled
    # No fastmath here: with it a freshly compiled build and numba's cached build of this kernel
    # differ in the last bit, and recordings would not be bitwise reproducible across processes.
    # X[k, m] = sum_c F[c, k] A[c, m] exp(-2j pi (f0 + k df) tau[c, m]). The phase advances by a
    # complex recurrence per bin, vectorised over microphones (independent chains); bins are split
    # into two halves, one per thread, each seeded with the exact phase.
    C, K = Fr.shape
    M = Ar.shape[1]
    Xr = np.zeros((K, M))
    Xi = np.zeros((K, M))
    n_blocks = 2
    size = (K + n_blocks - 1) // n_blocks
    for b in numba.prange(n_blocks):
        k_start = b * size
        k_stop = min(K, k_start + size)
        zr = np.empty(M)
        zi = np.empty(M)
        sr = np.empty(M)
        si = np.empty(M)
        for c in range(C):
            for m in range(M):
                ph = -2 * np.pi * (f0 + k_start * df) * tau[c, m]
                zr[m] = Ar[c, m] * np.cos(ph)
                zi[m] = Ar[c, m] * np.sin(ph)
                st = -2 * np.pi * df * tau[c, m]
                sr[m] = np.cos(st)
                si[m] = np.sin(st)
            for k in range(k_start, k_stop):
                fr = Fr[c, k]
                fi = Fi[c, k]
                for m in range(M):
                    a = zr[m]
                    e = zi[m]
                    Xr[k, m] += fr * a - fi * e
                    Xi[k, m] += fr * e + fi * a
                    zr[m] = a * sr[m] - e * si[m]
                    zi[m] = a * si[m] + e * sr[m]
    return Xr, Xi


#: image sources of the room's planes: every plane once (order 1) and every pair of perpendicular
#: planes once (order 2: the corner reflections). Mirrors in perpendicular planes commute, so the
#: pair (a, b) and the pair (b, a) are the same image; listing both would double every corner echo.
#: the axis each room plane is perpendicular to: x = 0, x = Lx, y = 0, y = Ly, z = 0, z = Lz
ROOM_PLANE_AXES = (0, 0, 1, 1, 2, 2)
IMAGE_ORDERS = tuple((p,) for p in range(6)) + tuple(
    (a, b) for a in range(6) for b in range(a + 1, 6) if ROOM_PLANE_AXES[a] != ROOM_PLANE_AXES[b])


class _Paths:
    """Collects propagation paths: spectral factor (K,), amplitude and delay per microphone."""

    def __init__(self, n_mics):
        self.F, self.A, self.tau = [], [], []
        self.n_mics = n_mics

    def add(self, F, A, tau):
        self.F.append(F)
        self.A.append(np.broadcast_to(A, (self.n_mics,)))
        self.tau.append(np.broadcast_to(tau, (self.n_mics,)))


def render(scene: Scene, sensor: SensorModel | None = None, *, noise_seed: int | None = None,
           band_hz=(15e3, 90e3)) -> Recording:
    """Simulate the measurement of a scene: a :class:`Recording` with the scene in its provenance.

    ``sensor``: default the scene's own (:meth:`Scene.sensor_model`; the datasheet sensor unless
    the scene was drawn with sensor ranges). ``noise_seed`` (default the scene's seed) draws the
    microphones' noise and mismatch.
    """
    sensor = scene.sensor_model() if sensor is None else sensor
    return SceneRenderer(scene, sensor, band_hz=band_hz).recording(noise_seed=noise_seed)


class SceneRenderer:
    """The propagation paths of one scene seen by one sensor, and the recording they make.

    Every scatterer becomes one or more paths (a spectral factor and per-microphone amplitudes
    and delays, see the module docstring); :meth:`recording` sums them on the band's bins and
    adds the sensor's noise.
    """

    def __init__(self, scene: Scene, sensor: SensorModel | None = None, *, band_hz=(15e3, 90e3)):
        sensor = scene.sensor_model() if sensor is None else sensor
        self.scene, self.sensor = scene, sensor
        self.call = sensor.the_call()
        fs, n = sensor.fs_hz, sensor.n_samples
        self.c = speed_of_sound(scene.temperature_c)
        R = sensor_rotation(scene.sensor_yaw_deg, scene.sensor_pitch_deg, scene.sensor_roll_deg)
        self.sensor_m = np.asarray(scene.sensor_position_m, dtype=np.float64)
        self.mics = self.sensor_m + sensor.geometry.positions_m @ R.T
        self.emitter = self.sensor_m + R @ sensor.geometry.emitter_m
        self.forward = R @ np.array([1.0, 0, 0])
        self.n_fft = sfft.next_fast_len(n + 2 * self.call.samples.size, real=True)
        self.df = fs / self.n_fft
        self.k0, self.k1 = int(np.ceil(band_hz[0] / self.df)), int(np.floor(band_hz[1] / self.df)) + 1
        self.freqs = np.arange(self.k0, self.k1) * self.df
        self.k = 2 * np.pi * self.freqs / self.c
        self.alpha_np = absorption_db_per_m(self.freqs, temperature_c=scene.temperature_c,
                                            humidity_pct=scene.humidity_pct) / 8.686
        self.t_max = n / fs
        self._ka = self.k * sensor.emitter_radius_m
        self._cylinder_tables: dict = {}
        self.paths = _Paths(len(self.mics))
        for lm, mount in scene.landmarks:
            self.add_landmark(lm)
            if scene.floor_multipath:
                self.add_landmark_via_floor(lm)
            self.add_mount(mount)
        if scene.landmark is None:
            self.add_mount(scene.mount)
        for obj in scene.clutter:
            self.add_clutter(obj)
        self.add_room_images()
        self.add_direct_burst()

    # -- directivity and geometry ---------------------------------------------------------------
    def _sin_off_axis(self, direction) -> float | None:
        """sin of the angle between ``direction`` and the sensor's axis; None behind the baffle."""
        cos = float(np.clip(direction @ self.forward / np.linalg.norm(direction), -1, 1))
        if cos < -1e-9:
            return None  # behind the baffle (90 deg, in its plane, still radiates)
        return float(np.sqrt(max(1 - cos**2, 0.0)))

    def emitter_directivity(self, direction) -> np.ndarray:
        """The emitter's far-field factor (K,) toward ``direction`` (a baffled piston)."""
        s = self._sin_off_axis(direction)
        return np.zeros_like(self._ka) if s is None else piston_directivity(self._ka, s)

    def mic_directivity(self, direction):
        """The microphones' factor for sound arriving from ``direction`` (1 when omnidirectional)."""
        if self.sensor.mic_port_radius_m == 0:
            return 1.0
        s = self._sin_off_axis(direction)
        return np.zeros_like(self._ka) if s is None else piston_directivity(self.k * self.sensor.mic_port_radius_m, s)

    def bisector(self, P, source=None, receiver=None) -> np.ndarray:
        """Unit bisector at P of the directions to ``source`` and to ``receiver`` (default the
        emitter and the array centre: the monostatic echo)."""
        src = self.emitter if source is None else source
        rcv = self.sensor_m if receiver is None else receiver
        v = (src - P) / np.linalg.norm(src - P) + (rcv - P) / np.linalg.norm(rcv - P)
        return v / np.linalg.norm(v)

    def axis_angle(self, P, axis, source=None, receiver=None) -> float:
        """Degrees between a scatterer's axis at P and the bisector (its tables' aspect angle)."""
        return float(np.rad2deg(np.arccos(np.clip(self.bisector(P, source, receiver) @ axis, -1, 1))))

    def dish_response(self, lm: dict, aspect_deg: float) -> np.ndarray:
        """The dish's backscatter (K,) at an aspect angle: its class table, scaled for the print
        tolerance (PO is similar under scaling)."""
        scale = 1 + lm["tolerance_mm"] / lm["radius_mm"]
        return scale * dish_table(Dish.paper(lm["radius_mm"]))(
            self.freqs * scale, aspect_deg, range_m=float(np.linalg.norm(np.asarray(lm["position_m"]) - self.sensor_m)))

    # -- scatterers -----------------------------------------------------------------------------
    def add_point(self, P, backscatter) -> None:
        """A scatterer at P whose backscatter f (K,) is ``backscatter(P)``; exact per-mic paths."""
        d_e = np.linalg.norm(P - self.emitter)
        d_m = np.linalg.norm(self.mics - P, axis=1)
        if (d_e + d_m.min()) / self.c > self.t_max:
            return
        F = (backscatter(P) * self.emitter_directivity(P - self.emitter) * self.mic_directivity(P - self.sensor_m)
             * np.exp(-self.alpha_np * (d_e + d_m.mean())))
        self.paths.add(F, 1.0 / (d_e * d_m), (d_e + d_m) / self.c)

    def add_landmark(self, lm: dict) -> None:
        """The dish (:meth:`dish_response` at the monostatic aspect)."""
        axis = np.asarray(lm["axis"])
        self.add_point(np.asarray(lm["position_m"]), lambda P: self.dish_response(lm, self.axis_angle(P, axis)))

    def add_cylinder(self, centre, axis, radius, length, segment_m: float = 0.05) -> None:
        """A cylinder as short open segments from a cached table (a long cylinder's echo is near-field)."""
        n_seg = max(1, int(round(length / segment_m)))  # whole segments: one table per radius
        length = n_seg * segment_m
        key = (round(radius, 4), segment_m)
        if key not in self._cylinder_tables:
            self._cylinder_tables[key] = cylinder_table(key[0], key[1])
        table = self._cylinder_tables[key]
        for s in range(n_seg):
            P = centre + axis * ((s + 0.5) * segment_m - length / 2)
            self.add_point(P, lambda P: table(self.freqs, self.axis_angle(P, axis)))

    def add_landmark_via_floor(self, lm: dict) -> None:
        """The dish's echoes by way of the floor (z = 0, the scene's wall reflection coefficient
        per bounce), the image-source solution for a dish over a reflecting plane:

        * emitter -> dish -> floor -> microphones: arrives from the dish's image under the floor;
        * emitter -> floor -> dish -> microphones: arrives from the dish itself, as late as the first;
        * emitter -> floor -> dish -> floor -> microphones: the image's own monostatic echo, from
          the image, at the image's distance (two bounces).

        The two one-bounce echoes are bistatic; the dish's monostatic table is read at the bisector
        of their incoming and outgoing directions (the bistatic-equivalence approximation of
        physical optics)."""
        axis, P = np.asarray(lm["axis"]), np.asarray(lm["position_m"])
        mirror = np.array([1.0, 1.0, -1.0])
        centre = self.sensor_m
        image_emitter, image_mics, image_centre = self.emitter * mirror, self.mics * mirror, centre * mirror
        for src, rcv_mics, rcv_centre, bounces in ((self.emitter, image_mics, image_centre, 1),
                                                   (image_emitter, self.mics, centre, 1),
                                                   (image_emitter, image_mics, image_centre, 2)):
            d_in = np.linalg.norm(P - src)
            d_m = np.linalg.norm(rcv_mics - P, axis=1)
            if (d_in + d_m.min()) / self.c > self.t_max:
                continue
            f = self.dish_response(lm, self.axis_angle(P, axis, src, rcv_centre))
            # the beams seen from the real array: the emitter toward the first leg (the dish, or
            # the floor point on the way, i.e. the dish's image), the microphones toward the last
            first_leg = P - self.emitter if src is self.emitter else P * mirror - self.emitter
            arrival = P * mirror - centre if rcv_centre is image_centre else P - centre
            F = (self.scene.wall_reflection ** bounces * f * self.emitter_directivity(first_leg)
                 * self.mic_directivity(arrival) * np.exp(-self.alpha_np * (d_in + d_m.mean())))
            self.paths.add(F, 1.0 / (d_in * d_m), (d_in + d_m) / self.c)

    def add_mount(self, mount: dict) -> None:
        """A landmark's mount: a tripod (default), a pole, or nothing for a plate on the wall (the
        wall is one of the room's planes)."""
        kind = mount.get("kind", "tripod")
        if kind == "wall":
            return
        if kind == "pole":
            top = np.asarray(mount["top_m"], dtype=np.float64)
            self.add_cylinder(np.array([top[0], top[1], top[2] / 2]), np.array([0, 0, 1.0]), mount["radius_m"],
                              max(top[2], 0.05))
            return
        if kind != "tripod":
            raise InputError(f"unknown mount kind {kind!r}", f"use one of {', '.join(MOUNT_KINDS)}")
        self.add_tripod(mount)

    def add_tripod(self, mount: dict) -> None:
        """The pan-tilt head (vertical cylinder), column and three legs, as cylinder segments."""
        head = np.asarray(mount["head_m"])
        z = np.array([0, 0, 1.0])
        self.add_cylinder(head - z * mount["head_length_m"] / 2, z, mount["head_radius_m"], mount["head_length_m"])
        column_top = head - z * mount["head_length_m"]
        column_len = max(column_top[2] - 0.6, 0.05)
        self.add_cylinder(column_top - z * column_len / 2, z, 0.015, column_len)
        hub = column_top - z * column_len
        for i in range(3):
            foot = np.array([hub[0], hub[1], 0.0]) + 0.45 * np.array([np.cos(2 * np.pi * i / 3),
                                                                       np.sin(2 * np.pi * i / 3), 0])
            leg = foot - hub
            L = np.linalg.norm(leg)
            self.add_cylinder(hub + leg / 2, leg / L, 0.012, L)

    def add_clutter(self, obj: dict) -> None:
        """A furniture leg (cylinder), a small scatterer (power law in frequency), a box or a wall."""
        if obj["kind"] == "wall":
            self.add_wall(obj)
            return
        pos = np.asarray(obj["position_m"], dtype=np.float64)
        if obj["kind"] == "leg":
            self.add_cylinder(pos + np.array([0, 0, 1.0]) * obj["length_m"] / 2, np.array([0, 0, 1.0]),
                              obj["radius_m"], obj["length_m"])
        elif obj["kind"] == "point":
            amp, ex, ph, freqs = obj["amplitude_m"], obj["exponent"], obj["phase"], self.freqs
            self.add_point(pos, lambda P: amp * (freqs / 50e3) ** ex * np.exp(1j * ph))
        elif obj["kind"] == "box":
            self.add_box(obj)
        else:
            raise InputError(f"unknown clutter kind {obj['kind']!r}", "use 'leg', 'point', 'box' or 'wall'")

    def add_wall(self, obj: dict) -> None:
        """A vertical wall (a partition, a shelf's face) from ``start_m`` to ``end_m`` on the floor,
        ``height_m`` high, reflecting ``reflection`` of the pressure: the emitter's image in its
        plane, heard where the specular point to the array centre lies on the wall (the image
        method over a finite plane, as for the room's planes; its edges' diffraction, far weaker
        than the specular echo, is left out). Either face reflects."""
        p0 = np.array([*obj["start_m"][:2], 0.0], dtype=np.float64)
        p1 = np.array([*obj["end_m"][:2], 0.0], dtype=np.float64)
        along = p1 - p0
        length = float(np.linalg.norm(along))
        if length <= 0 or obj["height_m"] <= 0:
            raise InputError("a wall needs two different ends and a positive height", "e.g. start_m=[0, 2], end_m=[5, 2], "
                             "height_m=2.0")
        along /= length
        n = np.array([-along[1], along[0], 0.0])
        centre = self.mics.mean(axis=0)
        side_e, side_c = float((self.emitter - p0) @ n), float((centre - p0) @ n)
        if side_e * side_c <= 0:
            return  # the wall passes between the emitter and the array
        img = self.emitter - 2 * side_e * n
        t = side_c / (side_c - float((img - p0) @ n))  # where the image-to-centre line meets the plane
        spec = centre + t * (img - centre)
        u = float((spec - p0) @ along)
        if not (0.0 <= u <= length and 0.0 <= spec[2] <= obj["height_m"]):
            return
        L = np.linalg.norm(self.mics - img, axis=1)
        if L.min() / self.c > self.t_max:
            return
        F = (obj.get("reflection", self.scene.wall_reflection) * self.emitter_directivity(spec - self.emitter)
             * self.mic_directivity(spec - self.sensor_m) * np.exp(-self.alpha_np * L.mean()))
        self.paths.add(F, 1.0 / L, L / self.c)

    def add_box(self, obj: dict) -> None:
        """A box's vertical faces and top as flat facets (PO of a rectangle, far field) at their centres."""
        sx, sy, sz = obj["size_m"]
        Rz = sensor_rotation(obj["yaw_deg"], 0.0)  # a yaw alone
        base = np.asarray(obj["position_m"])
        k = self.k
        for normal, (w, h), off in (((1, 0, 0), (sy, sz), sx / 2), ((-1, 0, 0), (sy, sz), sx / 2),
                                    ((0, 1, 0), (sx, sz), sy / 2), ((0, -1, 0), (sx, sz), sy / 2),
                                    ((0, 0, 1), (sx, sy), None)):
            n = Rz @ np.asarray(normal, dtype=np.float64)
            P = base + np.array([0, 0, sz / 2 if off is not None else sz]) + (n * off if off is not None else 0)
            # in-plane axes: for a side face the horizontal edge (width w) and the vertical (h);
            # for the top face the box's own x (w = sx) and y (h = sy)
            tw = np.cross(n, [0.0, 0.0, 1.0]) if normal[2] == 0 else Rz @ np.array([1.0, 0.0, 0.0])
            tw = tw / np.linalg.norm(tw)
            th = np.cross(n, tw)

            def facet(P, n=n, w=w, h=h, tw=tw, th=th):
                u = self.bisector(P)
                cos = float(u @ n)
                if cos <= 0:
                    return np.zeros_like(k)
                # rectangle w x h: f = j k A cos / (2 pi) sinc(k w u_w) sinc(k h u_h) (two-way phase)
                return 1j * k * w * h * cos / (2 * np.pi) * np.sinc(k * w * (u @ tw) / np.pi) * \
                    np.sinc(k * h * (u @ th) / np.pi)

            self.add_point(P, facet)

    def _plane_at(self) -> tuple:
        """Each room plane's coordinate along its axis (:data:`ROOM_PLANE_AXES` order)."""
        Lx, Ly, Lz = self.scene.room_m
        return (0.0, Lx, 0.0, Ly, 0.0, Lz)

    def _image_chain(self, seq) -> list[np.ndarray]:
        """The emitter and its successive images in the planes of ``seq``, in order."""
        at, chain = self._plane_at(), [self.emitter.copy()]
        for p in seq:
            img = chain[-1].copy()
            img[ROOM_PLANE_AXES[p]] = 2 * at[p] - img[ROOM_PLANE_AXES[p]]
            chain.append(img)
        return chain

    def room_images(self) -> list[tuple[tuple[int, ...], np.ndarray]]:
        """The emitter's image sources in the room's planes: ``[(planes, position), ...]`` for
        :data:`IMAGE_ORDERS` (6 of order 1, 12 distinct corners of order 2)."""
        return [(seq, self._image_chain(seq)[-1]) for seq in IMAGE_ORDERS]

    def bounce_points(self, seq) -> list[np.ndarray]:
        """Where the path of the emitter's image in ``seq`` (planes in the order the sound meets
        them) reflects on each plane, first bounce first: unfolded from the array centre back
        through the successive images."""
        at, images = self._plane_at(), self._image_chain(seq)
        point, out = self.mics.mean(axis=0), []
        for k in range(len(seq) - 1, -1, -1):  # the last bounce first, from the receiver
            ax, target = ROOM_PLANE_AXES[seq[k]], images[k + 1]
            d = target - point
            t = (at[seq[k]] - point[ax]) / d[ax] if d[ax] != 0 else 0.0
            point = point + t * d
            out.append(point.copy())
        return out[::-1]

    def _through_an_opening(self, seq) -> bool:
        if not self.scene.openings:
            return False
        for p, b in zip(seq, self.bounce_points(seq)):
            uv = np.delete(b, ROOM_PLANE_AXES[p])
            for o in self.scene.openings:
                if o["plane"] == p and np.all(uv >= np.asarray(o["lo"])) and np.all(uv <= np.asarray(o["hi"])):
                    return True
        return False

    def add_room_images(self) -> None:
        """Walls, floor and ceiling: the paths of :meth:`room_images`, each reflection scaled by
        the scene's wall reflection coefficient; none that meets a plane in one of the scene's
        ``openings`` (a doorway reflects nothing)."""
        centre = self.mics.mean(axis=0)
        for seq, img in self.room_images():
            L = np.linalg.norm(self.mics - img, axis=1)
            if L.min() / self.c > self.t_max or self._through_an_opening(seq):
                continue
            # departure direction from the emitter: unfold the path from the array centre backwards
            d = centre - img
            for p in reversed(seq):
                d[ROOM_PLANE_AXES[p]] *= -1
            F = self.scene.wall_reflection ** len(seq) * self.emitter_directivity(d) * np.exp(-self.alpha_np * L.mean())
            self.paths.add(F, 1.0 / L, L / self.c)

    def add_direct_burst(self) -> None:
        """The call leaking straight from the emitter into every microphone."""
        d_direct = np.linalg.norm(self.mics - self.emitter, axis=1)
        for mi in range(len(self.mics)):
            A = np.zeros(len(self.mics))
            A[mi] = self.sensor.direct_path_gain / d_direct[mi]
            self.paths.add(self.emitter_directivity(self.mics[mi] - self.emitter) * np.exp(-self.alpha_np * d_direct[mi]),
                           A, d_direct / self.c)

    # -- the measurement ------------------------------------------------------------------------
    def call_spectrum(self) -> np.ndarray:
        """The call's spectrum at 1 m on the emitter's axis (Pa) over the band's bins."""
        S = sfft.rfft(self.call.samples, self.n_fft)[self.k0:self.k1] * (P_REF * 10 ** (self.scene.source_level_db / 20))
        if self.sensor.emitter_response_db is not None:
            fr, gdb = (np.asarray(v, dtype=np.float64) for v in self.sensor.emitter_response_db)
            S = S * 10 ** (np.interp(self.freqs, fr, gdb) / 20)
        return S

    def recording(self, *, noise_seed: int | None = None) -> Recording:
        """Sum the paths, add mismatch and microphone noise, clip at full scale."""
        sensor, scene, paths = self.sensor, self.scene, self.paths
        n_mics = len(self.mics)
        rng = np.random.default_rng(scene.seed if noise_seed is None else noise_seed)
        gains = 10 ** (rng.uniform(-1, 1, n_mics) * sensor.gain_mismatch_db / 20)
        extra_delay = rng.normal(0, sensor.delay_mismatch_s, n_mics)
        F = np.array(paths.F) * self.call_spectrum()[None, :]
        A = np.ascontiguousarray(np.array(paths.A) * gains[None, :], dtype=np.float64)
        tau = np.ascontiguousarray(np.array(paths.tau) + extra_delay[None, :], dtype=np.float64)
        Xr, Xi = _accumulate(np.ascontiguousarray(F.real), np.ascontiguousarray(F.imag), A, tau, float(self.freqs[0]),
                             float(self.df))
        full = np.zeros((n_mics, self.n_fft // 2 + 1), np.complex128)
        full[:, self.k0:self.k1] = (Xr + 1j * Xi).T
        x = sfft.irfft(full, self.n_fft, axis=1)[:, :sensor.n_samples] * sensor.fs_per_pa
        x += rng.normal(0, sensor.noise_rms, x.shape)
        clipped = np.flatnonzero(np.abs(x).max(axis=1) >= 1.0).tolist()
        np.clip(x, -1.0, 1.0, out=x)  # a digital microphone saturates at full scale
        prov = dict(clipped_channels=clipped, generator="echomark.simulate.render", scene=scene.to_dict(),
                    truth=scene.truth,
                    sensor=dict(source_level_db=scene.source_level_db, noise_rms=sensor.noise_rms,
                                sensitivity_dbfs_per_pa=sensor.sensitivity_dbfs_per_pa, snr_dba=sensor.snr_dba,
                                emitter_radius_m=sensor.emitter_radius_m), n_paths=len(paths.F))
        return Recording(x.astype(np.float32), sensor.fs_hz, sensor.geometry, self.call, scene.temperature_c, prov)
