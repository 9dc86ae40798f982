"""The live detector: frames from a source -> landmarks -> JSON lines and an MCAP log.

>>> from echomark.stream.live import frame_record
>>> frame_record(index=4, stamp_s=1.0, missing_before=0, latency_ms=12.5, landmarks=[], n_candidates=3)["type"]
'frame'
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from ..errors import EchomarkError
from ..sensor.pdm import DECIMATION, PCM_FS_HZ, decode_pdm, stuck_bits
from ..sensor.pdm_file import DEFAULT_WORDS
from ..sensor.recording import Recording
from .runner import StreamStats, run_stream


def stuck_channels(words, n_channels: int) -> tuple[int, ...]:
    """Channels whose PDM bit never changes over the frame (:func:`echomark.sensor.pdm.stuck_bits`):
    a dead or disconnected microphone, or a link sending a constant."""
    if words.size == 0:
        return tuple(range(n_channels))
    return tuple(int(c) for c in np.flatnonzero(stuck_bits(words)[:n_channels]))


class HealthTracker:
    """Channel health over a stream: what changed (to report once, not every frame) and totals."""

    def __init__(self):
        self.state = None  # (blank, stuck, dead, clipped) of the latest frame; None: healthy
        self.frames_bad = self.blank_frames = self.changes = 0
        self.dead: set[int] = set()
        self.clipped: set[int] = set()
        self.stuck: set[int] = set()
        self.latest = "all channels healthy"

    def update(self, *, blank: bool, stuck=(), dead=(), clipped=()) -> bool:
        """Record one frame; True when its health differs from the frame before."""
        state = (blank, tuple(stuck), tuple(dead), tuple(clipped))
        bad = blank or any(state[1:])
        self.blank_frames += blank
        self.frames_bad += bad and not blank
        self.stuck.update(stuck)
        self.dead.update(dead)
        self.clipped.update(clipped)
        state = state if bad else None
        changed, self.state = state != self.state, state
        if changed:
            self.changes += 1
            self.latest = self.describe()
        return changed

    def describe(self) -> str:
        if self.state is None:
            return "all channels healthy"
        blank, stuck, dead, clipped = self.state
        if blank:
            return "a blank frame: every microphone's PDM bit is constant (no signal: microphones off or " \
                   "unpowered, or a link sending a constant)"
        parts = [f"dead channels {list(dead)}"] if dead else []
        if clipped:
            parts.append(f"clipped channels {list(clipped)}")
        if stuck:
            parts.append(f"stuck channels {list(stuck)} (PDM bit constant)")
        return ", ".join(parts)

    def to_dict(self) -> dict:
        return dict(frames_with_bad_channels=self.frames_bad, blank_frames=self.blank_frames, changes=self.changes,
                    dead_channels=sorted(self.dead), clipped_channels=sorted(self.clipped),
                    stuck_channels=sorted(self.stuck), latest=self.latest)


def frame_record(*, index, stamp_s, missing_before, latency_ms, landmarks, n_candidates,
                 previous_index_damaged: bool = False) -> dict:
    """The JSON line of a processed frame."""
    return {"type": "frame", "index": int(index), "timestamp_s": stamp_s, "missing_before": int(missing_before),
            "previous_index_damaged": bool(previous_index_damaged), "latency_ms": round(latency_ms, 3),
            "n_candidates": int(n_candidates), "landmarks": [lm.to_dict() for lm in landmarks]}


class LiveDetector:
    """Handles a stream's events: decode, detect, write JSON lines and the MCAP log.

    Parameters
    ----------
    detector : :class:`echomark.Detector`
    json_out : text stream or None
        One JSON object per line for every frame received (processed, dropped or failed), every
        reconnection, and a final ``{"type": "summary", ...}``.
    mcap : :class:`echomark.ros2.McapLog` or None
    on_result : callable(arrival, front_end_result, landmarks), optional
        Called for every processed frame after the log (e.g. to publish on ROS 2, see
        :mod:`echomark.ros2.node`).
    temperature_c : air temperature for the speed of sound
    geometry : the array's layout (default eRTIS v3D1)
    text_out : text stream or None
        A line per processed frame (when there is no ``json_out``) and per failed frame.
    warn_out : text stream or None
        ``echomark: warning:`` lines for what the user must know whatever the output: a change
        of channel health, a blank frame, a stalled source, each reconnection attempt.
    source_name : named in the warning lines
    """

    def __init__(self, detector, *, json_out=None, mcap=None, temperature_c: float = 20.0, geometry=None,
                 text_out=None, on_result=None, warn_out=None, source_name: str = "source"):
        from ..sensor.geometry import ertis_v3d1

        self.detector, self.json_out, self.mcap, self.text_out = detector, json_out, mcap, text_out
        self.on_result = on_result
        self.temperature_c = temperature_c
        self.geometry = geometry or ertis_v3d1()
        self.warn_out, self.source_name = warn_out, source_name
        self.health = HealthTracker()

    def _warn(self, what: str) -> None:
        if self.warn_out is not None:
            print(f"echomark: warning: {self.source_name}: {what}", file=self.warn_out, flush=True)

    def _health(self, item, **state) -> None:
        if self.health.update(**state):
            bad = self.health.state is not None
            self._emit({"type": "health", "index": item.index, "timestamp_s": item.stamp_s, "ok": not bad,
                        "blank": state.get("blank", False), "dead": list(state.get("dead", ())),
                        "clipped": list(state.get("clipped", ())), "stuck": list(state.get("stuck", ())),
                        "describe": self.health.describe()})
            self._warn(f"frame {item.index}: {self.health.describe()}" + (
                " (reported again when it changes)" if bad else " again"))

    def _emit(self, record: dict) -> None:
        if self.json_out is not None:
            self.json_out.write(json.dumps(record) + "\n")
            self.json_out.flush()

    def on_frame(self, arrival) -> None:
        """Called by the reader as each frame arrives: the raw log (so that it holds every frame)."""
        if self.mcap is not None and self.mcap.raw:
            self.mcap.write_raw(arrival.words, index=arrival.index, stamp_s=arrival.stamp_s,
                                temperature_c=self.temperature_c, n_channels=self.geometry.n_channels,
                                layout=self.geometry.name)

    def handle(self, kind: str, item) -> bool:
        if kind == "dropped":
            self._emit({"type": "dropped", "index": item.index, "timestamp_s": item.stamp_s,
                        "missing_before": item.missing_before,
                        "reason": "processing fell behind: the oldest unprocessed frame was dropped"})
            return False
        if kind == "reconnected":
            self._emit({"type": "reconnected", "disconnected_s": round(item, 3)})
            self._warn(f"reconnected after {item:.1f} s")
            return False
        if kind == "reconnecting":
            self._emit({"type": "reconnecting", **item})
            of = f" of {item['limit']}" if item.get("limit") is not None else ""
            self._warn(f"{item['reason']}; reconnecting in {item['delay_s']:g} s (attempt {item['attempt']}{of})")
            return False
        if kind == "stalled":
            self._emit({"type": "stalled", **item})
            self._warn(f"{item['reason']}; {item['action']}")
            return False
        stuck = stuck_channels(item.words, self.geometry.n_channels)
        if len(stuck) == self.geometry.n_channels:  # nothing to detect in: not a valid frame
            self._health(item, blank=True, stuck=stuck)
            self._emit({"type": "blank", "index": item.index, "timestamp_s": item.stamp_s,
                        "missing_before": item.missing_before, "reason": self.health.describe()})
            return False
        try:
            src = f"frame {item.index}"
            rec = Recording(decode_pdm(item.words, n_channels=self.geometry.n_channels, source=src), PCM_FS_HZ,
                            geometry=self.geometry, temperature_c=self.temperature_c, source=src,
                            timestamp_s=item.stamp_s)
            res, found, _ = self.detector.analyse(rec)
            latency_ms = (time.monotonic() - item.arrived_s) * 1e3
            # a stuck bit decodes to silence, which the front end calls dead: report it once, as stuck
            dead = tuple(c for c in res.health.dead if c not in stuck)
            self._health(item, blank=False, stuck=stuck, dead=dead, clipped=res.health.clipped)
            if self.mcap is not None:
                self.mcap.write_result(stamp_s=item.stamp_s, landmarks=found, result=res, index=item.index)
            if self.on_result is not None:
                self.on_result(item, res, found)
        except Exception as exc:  # one bad frame must not end a live run: say which and why, go on
            msg = str(exc) if isinstance(exc, EchomarkError) else f"{type(exc).__name__}: {exc}"
            self._emit({"type": "error", "index": item.index, "timestamp_s": item.stamp_s, "error": msg})
            if self.text_out is not None:
                print(f"echomark: warning: frame {item.index}: {msg}", file=self.text_out)
            return False
        self._emit(frame_record(index=item.index, stamp_s=item.stamp_s, missing_before=item.missing_before,
                                latency_ms=latency_ms, landmarks=found, n_candidates=len(res.echoes),
                                previous_index_damaged=item.previous_index_damaged))
        if self.text_out is not None and self.json_out is None:
            names = ", ".join(f"{lm.class_name} {lm.range_m:.2f} m {lm.azimuth_deg:+.0f} deg" for lm in found
                              if not lm.low_confidence) or "no landmark"
            print(f"frame {item.index}: {names} ({latency_ms:.1f} ms)", file=self.text_out)
        return float(latency_ms)

    def warm_up(self, frame_words: int = DEFAULT_WORDS) -> None:
        """Process a few recordings of point echoes (and decode a frame of PDM words) before the
        first frame, so that it does not pay for the front end's first full run, the kernels'
        first calls and the networks' first batches (50-80 ms, enough to drop frames).

        The echoes are the sensor's call delayed along each point's exact two-way path, made
        here rather than by the simulator, which run time does not import."""
        from scipy import fft as sfft

        from ..dsp.grids import unit_vectors
        from ..sensor.call import Call, speed_of_sound

        words = np.random.default_rng(0).integers(0, 2**32, frame_words, dtype=np.uint64).astype(np.uint32)
        decode_pdm(words, n_channels=self.geometry.n_channels)
        n_samples = frame_words // DECIMATION
        g, call, c = self.geometry, Call.default(PCM_FS_HZ), speed_of_sound(self.temperature_c)
        n_fft = sfft.next_fast_len(n_samples + call.samples.size, real=True)
        f = sfft.rfftfreq(n_fft, 1 / PCM_FS_HZ)
        for k, n in enumerate((3, 12, 24)):  # candidate batches of several sizes
            rng = np.random.default_rng(k)
            total = np.zeros((g.n_channels, f.size), np.complex128)
            for _ in range(n):  # a point in view: range, azimuth, echo amplitude at the microphones
                r, az, amp = rng.uniform(0.8, 4.5), rng.uniform(-60, 60), rng.uniform(0.005, 0.03)
                p = r * unit_vectors(az, 0.0)
                delay_s = (np.linalg.norm(p - g.emitter_m) + np.linalg.norm(g.positions_m - p, axis=1)) / c
                total += amp * np.exp(-2j * np.pi * f[None, :] * delay_s[:, None])
            x = sfft.irfft(total * sfft.rfft(call.samples, n_fft), n_fft, axis=1)[:, :n_samples]
            x = x + np.random.default_rng(k).normal(0.0, 0.005, x.shape)
            self.detector.analyse(Recording(x.astype(np.float32), PCM_FS_HZ, g, call, self.temperature_c,
                                            {"generator": "warm_up", "seed": k}))

    def run(self, source, *, warm_up: bool = True, **kw) -> StreamStats:
        """Run on ``source`` (see :func:`echomark.stream.runner.run_stream` for the options)."""
        if warm_up:
            self.warm_up(kw.get("frame_words", DEFAULT_WORDS))
        stats = run_stream(source, self.handle, on_frame=self.on_frame, **kw)
        summary = {"type": "summary", **stats.to_dict(), "health": self.health.to_dict()}
        if self.mcap is not None:
            summary["mcap"] = {"path": str(self.mcap.path), "messages": dict(self.mcap.counts),
                               "ms_per_frame": {k: round(v / max(stats.processed, 1) * 1e3, 3)
                                                for k, v in self.mcap.seconds.items()}}
        self.summary = summary
        self._emit(summary)
        return stats


def stream(source, *, detector=None, frame_words: int = DEFAULT_WORDS, json_out=None, mcap_path=None,
           raw: bool = False, image_every: int = 0, image_encoding: str = "float32", **kw) -> dict:
    """Detect landmarks on a live source until it ends; returns the run's summary (a dict).

    A convenience over :class:`LiveDetector` for scripts: ``stream("tcp://127.0.0.1:5555",
    mcap_path="out.mcap")``. JSON lines go to ``json_out`` (default: standard output at the
    call). The MCAP log is closed however the run ends.
    """
    from ..detect import Detector
    from ..ros2 import McapLog

    detector = detector or Detector()
    log = McapLog(mcap_path, raw=raw, image_every=image_every, image_encoding=image_encoding) if mcap_path else None
    try:
        live = LiveDetector(detector, json_out=sys.stdout if json_out is None else json_out, mcap=log)
        live.run(source, frame_words=frame_words, **kw)
    finally:
        if log is not None:
            log.close()
    return live.summary
