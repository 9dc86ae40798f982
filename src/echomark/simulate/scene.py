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
    mount: dict
    clutter: list
    truth: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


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

    def __post_init__(self):
        if not 0 < self.range_m[0] <= self.range_m[1]:
            raise InputError(f"landmark range must be positive, got {self.range_m}",
                             "give range_m as (min, max) in metres with 0 < min <= max, e.g. (0.5, 3.0)")
        if max(abs(self.bearing_deg[0]), abs(self.bearing_deg[1])) >= 90 or \
                max(abs(self.elevation_deg[0]), abs(self.elevation_deg[1])) >= 90:
            raise InputError(f"bearing {self.bearing_deg} / elevation {self.elevation_deg} puts the landmark behind "
                             "the sensor", "keep both within (-90, 90) degrees")
        if not self.classes_mm or min(self.classes_mm) <= 0:
            raise InputError(f"classes must be positive radii in mm, got {self.classes_mm}",
                             "give classes_mm as one or more radii > 0, e.g. the paper's PAPER_RADII_MM (10-55 mm)")


def _rot_z(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def _rot_y(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1.0, 0], [-np.sin(a), 0, np.cos(a)]])


def sensor_rotation(yaw_deg, pitch_deg) -> np.ndarray:
    """Sensor-to-world rotation: yaw about z (toward +y), then pitch up (toward +z)."""
    return _rot_z(yaw_deg) @ _rot_y(-pitch_deg)


def random_scene(seed: int, *, empty: bool = False, config: SceneConfig = SceneConfig()) -> Scene:
    """Draw a scene. ``empty``: no landmark (the mount still stands somewhere), the sensor at a random
    place looking in a random direction."""
    rng = np.random.default_rng(seed)
    u = lambda r: float(rng.uniform(*r))  # noqa: E731
    room = (u(config.room_x_m), u(config.room_y_m), u(config.room_z_m))
    margin = 0.4
    h = min(u(config.sensor_height_m), room[2] - 0.3)
    landmark = None
    if not empty:
        # the sensor faces the landmark; both inside the room with a margin
        for _ in range(100):
            r = u(config.range_m)
            yaw = float(rng.uniform(-180, 180))
            bearing, elev = u(config.bearing_deg), u(config.elevation_deg)
            s_pos = np.array([rng.uniform(margin, room[0] - margin), rng.uniform(margin, room[1] - margin), h])
            R = sensor_rotation(yaw, 0.0)
            from ..dsp.grids import unit_vectors

            lm = s_pos + R @ (r * unit_vectors(bearing, elev))
            if margin < lm[0] < room[0] - margin and margin < lm[1] < room[1] - margin and 0.3 < lm[2] < room[2] - 0.2:
                break
        else:
            raise InputError("could not place the landmark inside the room", "widen the room or shorten the range")
        k = int(rng.integers(len(config.classes_mm)))
        gamma = u(config.orientation_deg)
        to_sensor = s_pos - lm
        heading = np.rad2deg(np.arctan2(to_sensor[1], to_sensor[0]))
        axis = _rot_z(heading + gamma) @ np.array([1.0, 0, 0])
        radius = float(config.classes_mm[k])
        # the class is the paper's class index whenever the radius is one of the ten (datasets use
        # those names), else the index within config.classes_mm
        paper = [float(r) for r in PAPER_RADII_MM]
        landmark = dict(class_index=paper.index(radius) if radius in paper else k, radius_mm=radius,
                        tolerance_mm=float(rng.normal(0, config.tolerance_mm / 2)), position_m=lm.tolist(),
                        orientation_deg=gamma, axis=axis.tolist())
        mount_top = lm - axis * (Dish.paper(config.classes_mm[k]).depth_m + 0.02)
        pitch = 0.0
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
    scene = Scene(seed, room, u(config.wall_reflection), tuple(s_pos.tolist()), yaw, pitch, u(config.temperature_c),
                  u(config.humidity_pct), u(config.source_level_db), landmark, mount, clutter)
    scene.truth = scene_truth(scene)
    return scene


def scene_truth(scene: Scene) -> dict:
    """The landmark's class, pose and range / azimuth / elevation from the sensor (array centre)."""
    if scene.landmark is None:
        return dict(class_index=-1, class_name="empty")
    R = sensor_rotation(scene.sensor_yaw_deg, scene.sensor_pitch_deg)
    local = R.T @ (np.asarray(scene.landmark["position_m"]) - np.asarray(scene.sensor_position_m))
    rng = float(np.linalg.norm(local))
    return dict(class_index=scene.landmark["class_index"], class_name=f"R{scene.landmark['radius_mm']:.0f}",
                radius_mm=scene.landmark["radius_mm"], orientation_deg=scene.landmark["orientation_deg"],
                range_m=rng, azimuth_deg=float(np.rad2deg(np.arctan2(local[1], local[0]))),
                elevation_deg=float(np.rad2deg(np.arcsin(local[2] / rng))))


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


def render(scene: Scene, sensor: SensorModel = SensorModel(), *, noise_seed: int | None = None,
           band_hz=(15e3, 90e3)) -> Recording:
    """Simulate the measurement of a scene: a :class:`Recording` with the scene in its provenance.

    ``noise_seed`` (default the scene's seed) draws the microphones' noise and mismatch.
    """
    return SceneRenderer(scene, sensor, band_hz=band_hz).recording(noise_seed=noise_seed)


class SceneRenderer:
    """The propagation paths of one scene seen by one sensor, and the recording they make.

    Every scatterer becomes one or more paths (a spectral factor and per-microphone amplitudes
    and delays, see the module docstring); :meth:`recording` sums them on the band's bins and
    adds the sensor's noise.
    """

    def __init__(self, scene: Scene, sensor: SensorModel = SensorModel(), *, band_hz=(15e3, 90e3)):
        self.scene, self.sensor = scene, sensor
        self.call = sensor.the_call()
        fs, n = sensor.fs_hz, sensor.n_samples
        self.c = speed_of_sound(scene.temperature_c)
        R = sensor_rotation(scene.sensor_yaw_deg, scene.sensor_pitch_deg)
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
        if scene.landmark is not None:
            self.add_landmark(scene.landmark)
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

    def bisector(self, P) -> np.ndarray:
        """Unit bisector at P of the directions to the emitter and to the array centre."""
        v = (self.emitter - P) / np.linalg.norm(self.emitter - P) + (self.sensor_m - P) / np.linalg.norm(self.sensor_m - P)
        return v / np.linalg.norm(v)

    def axis_angle(self, P, axis) -> float:
        """Degrees between a scatterer's axis at P and the bisector (its tables' aspect angle)."""
        return float(np.rad2deg(np.arccos(np.clip(self.bisector(P) @ axis, -1, 1))))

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
        """The dish: its class table, scaled for the print tolerance (PO is similar under scaling)."""
        table = dish_table(Dish.paper(lm["radius_mm"]))
        scale = 1 + lm["tolerance_mm"] / lm["radius_mm"]
        axis = np.asarray(lm["axis"])
        freqs = self.freqs
        self.add_point(np.asarray(lm["position_m"]),
                       lambda P: scale * table(freqs * scale, self.axis_angle(P, axis),
                                               range_m=float(np.linalg.norm(P - self.sensor_m))))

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

    def add_mount(self, mount: dict) -> None:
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
        """A furniture leg (cylinder), a small scatterer (power law in frequency) or a box."""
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
            raise InputError(f"unknown clutter kind {obj['kind']!r}", "use 'leg', 'point' or 'box'")

    def add_box(self, obj: dict) -> None:
        """A box's vertical faces and top as flat facets (PO of a rectangle, far field) at their centres."""
        sx, sy, sz = obj["size_m"]
        Rz = _rot_z(obj["yaw_deg"])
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

    def room_images(self) -> list[tuple[tuple[int, ...], np.ndarray]]:
        """The emitter's image sources in the room's planes: ``[(planes, position), ...]`` for
        :data:`IMAGE_ORDERS` (6 of order 1, 12 distinct corners of order 2)."""
        Lx, Ly, Lz = self.scene.room_m
        at = (0.0, Lx, 0.0, Ly, 0.0, Lz)
        out = []
        for seq in IMAGE_ORDERS:
            img = self.emitter.copy()
            for p in seq:
                ax = ROOM_PLANE_AXES[p]
                img[ax] = 2 * at[p] - img[ax]
            out.append((seq, img))
        return out

    def add_room_images(self) -> None:
        """Walls, floor and ceiling: the paths of :meth:`room_images`, each reflection scaled by
        the scene's wall reflection coefficient."""
        centre = self.mics.mean(axis=0)
        for seq, img in self.room_images():
            L = np.linalg.norm(self.mics - img, axis=1)
            if L.min() / self.c > self.t_max:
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
