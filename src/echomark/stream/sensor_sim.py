"""A simulated eRTIS on a TCP port: the sensor's serial frames, at the sensor's rate.

Rendering a scene and sigma-delta encoding it take about 0.5 s, far more than a frame period
(36.4 ms at 27.5 Hz), so the simulator renders a pool of measurements first (random scenes of
the ``paper`` or ``robot`` kind) and replays it in a loop. Each frame is header, index, the PDM
words, footer (``echomark.sensor.pdm_file``). Like the sensor, it keeps counting while nobody
listens: the index is the number of frame periods since it started, so a reader that was away
sees the gap.

Faults for tests and demonstrations (:class:`FaultPlan`): bytes removed, bytes flipped, frames
cut short, the connection hung up; ``rate_hz=0`` sends as fast as the link takes (a sender
faster than the processor).
"""

from __future__ import annotations

import json
import socket
import threading
import time
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..sensor.pdm_file import SERIAL_FOOTER, SERIAL_HEADER, WORD_BLOCK

SENSOR_RATE_HZ = 27.5


@dataclass(frozen=True)
class FaultPlan:
    """Damage the simulator does on purpose. Each ``*_every = k`` hits frames k, 2k, 3k, ... (0: never).

    - ``drop_bytes_every``: ``n_bytes`` bytes removed from the middle of the frame;
    - ``flip_every``: ``n_bytes`` bytes anywhere in the frame (header and footer too) inverted;
    - ``cut_every``: only the first half of the frame sent;
    - ``hangup_every``: the connection closed after the frame (the simulator then waits for the
      next connection; its index keeps counting).
    """

    drop_bytes_every: int = 0
    flip_every: int = 0
    cut_every: int = 0
    hangup_every: int = 0
    n_bytes: int = 16
    seed: int = 0

    def __post_init__(self):
        for name in ("drop_bytes_every", "flip_every", "cut_every", "hangup_every", "n_bytes", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise InputError(f"{name} must be a whole number >= 0, got {v!r}", "0 turns the fault off")

    def hits(self, every: int, k: int) -> bool:
        return every > 0 and k > 0 and k % every == 0


@dataclass
class FramePool:
    """Pre-rendered measurements: PDM words (one row each) and each one's truth."""

    words: np.ndarray
    truths: list
    config: dict = field(default_factory=dict)

    def __post_init__(self):
        w = np.asarray(self.words)
        if w.ndim != 2 or w.dtype != np.uint32 or w.shape[0] < 1 or w.shape[1] % WORD_BLOCK:
            raise InputError(f"a frame pool is (frames, words) uint32 with words a multiple of {WORD_BLOCK}, "
                             f"got {w.shape} {w.dtype}", "build it with render_pool()")
        if len(self.truths) != w.shape[0]:
            raise InputError(f"{w.shape[0]} frames but {len(self.truths)} truths", "build it with render_pool()")

    def __len__(self) -> int:
        return self.words.shape[0]

    def save(self, path) -> None:
        """An ``.npz`` (words, truths and config as JSON; no pickles)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".partial.npz")
        np.savez(tmp, words=self.words, truths=np.array(json.dumps(self.truths)), config=np.array(json.dumps(self.config)))
        tmp.replace(path)

    @classmethod
    def load(cls, path) -> "FramePool":
        path = Path(path)
        fix = "make one with `echomark sensor-sim --pool-file NEW.npz`: it is written on the first run"
        try:
            z = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError, zipfile.BadZipFile):  # numpy's own text suggests unpickling: never
            raise InputError("not a frame pool: not an .npz archive of arrays", fix, str(path)) from None
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise InputError("a plain array, not a frame pool: an .npz with words, truths and config", fix,
                             str(path))
        try:
            with z:
                missing = sorted({"words", "truths", "config"} - set(z.files))
                if missing:
                    raise InputError(f"not a frame pool: no {', '.join(missing)} in it", fix, str(path))
                truths, config = json.loads(str(z["truths"])), json.loads(str(z["config"]))
                if not isinstance(truths, list) or not isinstance(config, dict):
                    raise InputError("not a frame pool: its truths or config are not a list and a dict", fix,
                                     str(path))
                return cls(z["words"], truths, config)
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            if isinstance(exc, InputError):
                raise
            raise InputError(f"the frame pool is damaged ({type(exc).__name__})", fix, str(path)) from None

    def mismatch(self, asked: dict) -> str | None:
        """The first setting in ``asked`` this pool was not made with (``"seed 0, not 5"``), or None."""
        for key, value in asked.items():
            if self.config.get(key) != value:
                return f"{key} {self.config.get(key)!r}, not {value!r}"
        return None


def _check_pool_size(n_frames) -> None:
    if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)) or not 1 <= n_frames <= 10_000:
        raise InputError(f"pool size {n_frames!r} is not a whole number within 1..10000", "e.g. --pool 8")


def render_pool(n_frames: int = 8, *, seed: int = 0, scene: str = "paper", empty_fraction: float = 0.25,
                progress: bool = False) -> FramePool:
    """Render ``n_frames`` random scenes (each with its own sensor) and encode them as PDM words."""
    from ..simulate.batch import scene_seed
    from ..simulate.scene import random_scene, render, scene_config
    from ..simulate.sigma_delta import clipped_pcm_to_pdm

    config = scene_config(scene)
    _check_pool_size(n_frames)
    rng = np.random.default_rng([int(seed), 0x5E5])
    words, truths = [], []
    it = range(n_frames)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="rendering the frame pool", unit="frame")
    for k in it:
        sc = random_scene(scene_seed(seed, k), empty=bool(rng.random() < empty_fraction), config=config)
        words.append(clipped_pcm_to_pdm(render(sc).signals)[0])
        truths.append(sc.truth)
    return FramePool(np.stack(words).astype(np.uint32),
                     json.loads(json.dumps(truths, default=float)),
                     dict(seed=int(seed), scene=scene, empty_fraction=float(empty_fraction), n_frames=int(n_frames)))


PATH_KINDS = ("figure8", "loop", "corridor")


def render_path_pool(n_frames: int = 64, *, path: str = "figure8", seed: int = 0, rate_hz: float = SENSOR_RATE_HZ,
                     length_m: float = 89.0, speed_m_s: float = 0.5, n_landmarks: int = 10,
                     progress: bool = False) -> FramePool:
    """The first ``n_frames`` measurements of a drive (``echomark localize --demo``'s hall, dishes
    on poles, clutter), one per sensor period at ``rate_hz``; each truth holds the pose (world
    frame, x, y, yaw rad) and every mapped dish as seen from it (range, azimuth, elevation)."""
    from ..localize import place_landmarks, robot_path
    from ..localize.rendered import building_scene, scene_at
    from ..simulate.scene import render, truth_landmarks
    from ..simulate.sigma_delta import clipped_pcm_to_pdm

    if path not in PATH_KINDS:
        raise InputError(f"path {path!r} is not one of {PATH_KINDS}", "use --path figure8, loop or corridor")
    _check_pool_size(n_frames)
    truth = robot_path(path, length_m=length_m, speed_m_s=speed_m_s, rate_hz=rate_hz or SENSOR_RATE_HZ)
    world = place_landmarks(truth, n_landmarks, seed=seed)
    building = building_scene(truth, world, seed=seed)
    n = min(int(n_frames), len(truth))
    it = range(n)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"rendering {n} poses along the {path}", unit="frame")
    words, truths = [], []
    for i in it:
        pose = (float(truth.x[i]), float(truth.y[i]), float(truth.yaw[i]))
        sc = scene_at(building, pose, sensor_height_m=0.5, seed=seed * 100003 + i)
        words.append(clipped_pcm_to_pdm(render(sc).signals)[0])
        truths.append(dict(pose=list(pose), t_s=float(truth.t_s[i]), landmarks=truth_landmarks(sc.truth)))
    return FramePool(np.stack(words).astype(np.uint32), json.loads(json.dumps(truths, default=float)),
                     dict(seed=int(seed), path=path, rate_hz=float(rate_hz), length_m=float(length_m),
                          speed_m_s=float(speed_m_s), n_frames=n, pool=int(n_frames), map=world.to_dict()))


@dataclass
class SimStats:
    frames_sent: int = 0
    connections: int = 0
    bytes_sent: int = 0
    bytes_removed: int = 0
    frames_flipped: int = 0
    frames_cut: int = 0
    hangups: int = 0
    late_frames: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


class SensorSimulator:
    """Serves a :class:`FramePool` as eRTIS serial frames on a TCP port, one client at a time.

    Parameters
    ----------
    pool : the frames to replay (frame ``i`` is pool entry ``i % len(pool)``)
    host, port : where to listen (port 0: any free port; :attr:`port` tells which)
    rate_hz : frames per second (0: as fast as the link takes)
    frames : stop after this many frames in all (None: until :meth:`stop`)
    faults : :class:`FaultPlan`
    """

    def __init__(self, pool: FramePool, *, host: str = "127.0.0.1", port: int = 0, rate_hz: float = SENSOR_RATE_HZ,
                 frames: int | None = None, faults: FaultPlan = FaultPlan()):
        if not (isinstance(rate_hz, (int, float)) and np.isfinite(rate_hz) and 0 <= rate_hz <= 1000):
            raise InputError(f"rate {rate_hz!r} Hz is not within 0..1000", "the eRTIS runs at up to 27.5 Hz; 0 = flat out")
        if frames is not None and (isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1):
            raise InputError(f"frame count {frames!r} is not a whole number >= 1", "give --frames N, or leave it out")
        self.pool, self.rate_hz, self.frames, self.faults = pool, float(rate_hz), frames, faults
        self._bodies = [np.ascontiguousarray(w, "<u4").tobytes() for w in pool.words]
        self._rng = np.random.default_rng([faults.seed, 0xFA17])
        self.stats = SimStats()
        self._stop = threading.Event()
        self._listener = socket.create_server((host, port))
        self._listener.settimeout(0.2)
        self.host, self.port = self._listener.getsockname()[:2]
        self._sent = 0  # frames handed to a connection (faulted ones included)
        self._t0: float | None = None

    @property
    def address(self) -> str:
        return f"tcp://{self.host}:{self.port}"

    def frame_bytes(self, k: int, index: int) -> bytes:
        """Frame ``k`` of the run as sent, index ``index``, with the planned faults applied."""
        f = self.faults
        data = bytearray(SERIAL_HEADER.to_bytes(4, "little") + (index & 0xFFFFFFFF).to_bytes(4, "little")
                         + self._bodies[k % len(self._bodies)] + SERIAL_FOOTER.to_bytes(4, "little"))
        if f.hits(f.flip_every, k):
            at = self._rng.integers(0, len(data), f.n_bytes)
            at[0] = self._rng.integers(0, 12)  # one of them in the header, the index or the start of the words
            for i in at:
                data[int(i)] ^= 0xFF
            self.stats.frames_flipped += 1
        if f.hits(f.drop_bytes_every, k):
            mid = len(data) // 2
            del data[mid:mid + f.n_bytes]
            self.stats.bytes_removed += f.n_bytes
        if f.hits(f.cut_every, k):
            data = data[: len(data) // 2]
            self.stats.frames_cut += 1
        return bytes(data)

    def _index_now(self) -> int:
        if self.rate_hz == 0:
            return self._sent
        return int((time.monotonic() - self._t0) * self.rate_hz)

    def _serve_client(self, conn: socket.socket) -> None:
        period = 1.0 / self.rate_hz if self.rate_hz else 0.0
        conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 22)
        last_index = -1
        with conn:
            while not self._stop.is_set() and (self.frames is None or self._sent < self.frames):
                index = self._index_now()
                if index <= last_index:  # wait for the next frame period
                    self._stop.wait(max(self._t0 + (last_index + 1) * period - time.monotonic(), 0.0))
                    continue
                if last_index >= 0 and index > last_index + 1:
                    self.stats.late_frames += index - last_index - 1
                k = self._sent
                data = self.frame_bytes(k, index)
                try:
                    conn.sendall(data)
                except OSError:  # the reader went away: wait for the next one
                    return
                self._sent += 1
                self.stats.frames_sent += 1
                self.stats.bytes_sent += len(data)
                last_index = index
                if self.faults.hits(self.faults.hangup_every, k + 1):
                    self.stats.hangups += 1
                    return

    def serve(self) -> SimStats:
        """Accept readers and send them frames until ``frames`` are sent or :meth:`stop` is called."""
        self._t0 = time.monotonic()
        try:
            while not self._stop.is_set() and (self.frames is None or self._sent < self.frames):
                try:
                    conn, _ = self._listener.accept()
                except socket.timeout:
                    continue
                self.stats.connections += 1
                self._serve_client(conn)
        finally:
            self._listener.close()
        return self.stats

    def start(self) -> threading.Thread:
        """Serve on a background thread (tests, benchmarks, the demo)."""
        t = threading.Thread(target=self.serve, name="echomark-sensor-sim", daemon=True)
        t.start()
        return t

    def stop(self) -> None:
        self._stop.set()
