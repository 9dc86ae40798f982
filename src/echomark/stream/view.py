"""A live view of a stream in the rerun viewer (``echomark stream --view``; the ``view`` extra).

Per processed frame, on the timelines ``frame`` (the sensor's index) and ``time`` (arrival):

- ``energyscape``: the energyscape in dB above the noise floor (0-60 dB as 0-255; rows = range
  bins from near to far, columns = steering directions), every ``image_every`` frames;
- ``ertis/echoes``: the echo candidates as points in the sensor frame (x forward, y left, z up);
- ``ertis/landmarks``: the landmarks, labelled with class and confidence (green; grey when low
  confidence);
- ``latency_ms``, ``candidates``: scalars.

``rerun-sdk`` (about 200 MB with pyarrow) is an optional extra: ``pip install "echomark[view]"``.

A viewer that cannot be started (no display) or that goes away is not the run's failure: a
warning says so and the run goes on without it (a ``--view-save`` file is still written).
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

from ..errors import InputError
from ..ros2.messages import echo_positions, energyscape_uint8


def _rerun():
    try:
        import rerun as rr
    except ImportError:
        raise InputError("the live view needs rerun-sdk", 'pip install "echomark[view]" (or drop --view)') from None
    return rr


#: seconds the final flush may take (a viewer that went away must not hold the run's end)
FLUSH_TIMEOUT_S = 5.0


def has_display() -> bool:
    """Whether a local viewer can open a window: always on macOS and Windows, with X11 or
    Wayland elsewhere."""
    if sys.platform == "darwin" or sys.platform.startswith("win"):
        return True
    return any(os.environ.get(k) for k in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"))


class RerunView:
    """An ``on_result`` hook of :class:`~echomark.stream.live.LiveDetector` that logs to rerun.

    Parameters
    ----------
    spawn : start a local viewer (needs a display)
    save_path : also (or instead) write the recording to an ``.rrd`` file, for ``rerun FILE.rrd``
    image_every : log the energyscape every this many frames (0: never)
    warn_out : where the warnings go (default: standard error)

    ``active`` is False when there is nothing to log to (no display and no file): every call is
    then a no-op.
    """

    def __init__(self, *, spawn: bool = True, save_path=None, image_every: int = 1, warn_out=None):
        if not spawn and save_path is None:
            raise InputError("a view needs somewhere to go", "spawn a viewer (--view) or save to a file (--view-save)")
        if not isinstance(image_every, int) or image_every < 0:
            raise InputError(f"image_every must be a whole number >= 0, got {image_every!r}", "e.g. 1 or 10")
        self.warn_out = warn_out
        rr = self.rr = _rerun()
        self.recording = rr.RecordingStream("echomark")
        if spawn and not has_display():
            self._warn("no display to open the rerun viewer on (DISPLAY and WAYLAND_DISPLAY unset); going on "
                       "without it (--view-save FILE.rrd keeps the view for `rerun FILE.rrd`)")
            spawn = False
        if spawn:
            try:
                self.recording.spawn()
            except Exception as exc:  # no viewer binary, a port in use: the run matters more than the view
                self._warn(f"cannot start the rerun viewer ({type(exc).__name__}: {exc}); going on without it")
                spawn = False
        if save_path is not None:
            self.recording.save(str(save_path))
        self.active = spawn or save_path is not None
        self.image_every = image_every
        self.frames = 0
        if self.active:
            rr.log("ertis", rr.ViewCoordinates.FLU, static=True, recording=self.recording)  # x forward, y left, z up

    def _warn(self, what: str) -> None:
        print(f"echomark: warning: --view: {what}", file=self.warn_out or sys.stderr, flush=True)

    def __call__(self, arrival, res, found) -> None:
        if not self.active:
            return
        try:
            self._log(arrival, res, found)
        except Exception as exc:  # the viewer went away: say so once, keep detecting
            self._warn(f"the view failed ({type(exc).__name__}: {exc}); going on without it")
            self.active = False

    def _log(self, arrival, res, found) -> None:
        rr, rec = self.rr, self.recording
        rr.set_time("frame", sequence=int(arrival.index), recording=rec)
        rr.set_time("time", timestamp=float(arrival.stamp_s), recording=rec)
        if self.image_every and self.frames % self.image_every == 0:
            rr.log("energyscape", rr.Image(energyscape_uint8(res)), recording=rec)
        if res.echoes:
            rr.log("ertis/echoes", rr.Points3D(echo_positions(res.echoes), radii=0.015, colors=[160, 160, 160]),
                   recording=rec)
        else:
            rr.log("ertis/echoes", rr.Clear(recursive=False), recording=rec)
        if found:
            rr.log("ertis/landmarks", rr.Points3D(
                np.array([lm.position_m for lm in found]), radii=0.05,
                colors=[[150, 150, 150] if lm.low_confidence else [40, 200, 60] for lm in found],
                labels=[f"{lm.class_name} {100 * lm.confidence:.0f}%" for lm in found]), recording=rec)
        else:
            rr.log("ertis/landmarks", rr.Clear(recursive=False), recording=rec)
        rr.log("latency_ms", rr.Scalars((time.monotonic() - arrival.arrived_s) * 1e3), recording=rec)
        rr.log("candidates", rr.Scalars(float(len(res.echoes))), recording=rec)
        self.frames += 1

    def close(self) -> None:
        try:
            self.recording.flush(timeout_sec=FLUSH_TIMEOUT_S)
            self.recording.disconnect()
        except Exception as exc:  # a viewer that went away: the run's results are not lost with it
            self._warn(f"could not hand the last of the view to the viewer ({type(exc).__name__}: {exc})")
