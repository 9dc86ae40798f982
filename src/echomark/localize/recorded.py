"""Localisation on recorded data: timestamped measurements, a wheel-odometry log and a map.

Odometry (and an optional ground truth) is a CSV with a header and one pose per row:

=================  =======================================================================
column             meaning
=================  =======================================================================
``timestamp_s``    seconds (since 1970, as the recordings' timestamps; any clock both share)
``x_m``, ``y_m``   position in the odometry frame (truth: in the map frame), metres
``yaw_rad``        heading, radians, counter-clockwise from x
=================  =======================================================================

(``timestamp``, ``x``, ``y``, ``yaw`` are accepted too.) Odometry may run at any rate: it is
interpolated at each measurement's timestamp (linearly; the yaw unwrapped). Measurements outside
the odometry's time span are left out, counted and warned about (the summary's ``warnings``,
with a yaw that looks like degrees and a drive that never comes near a mapped dish). The
odometry is trusted only for the motion between measurements; its frame need not be the map's: ``start`` places the first measurement in
the map (default: the odometry frame is the map frame).

>>> import io
>>> traj = read_trajectory_csv(io.StringIO("timestamp,x,y,yaw\\n0,0,0,0\\n1,1,0,0\\n2,1,1,1.5708\\n"))
>>> interpolate_poses(traj, [0.5, 1.5]).round(3).tolist()
[[0.5, 0.0, 0.0], [1.0, 0.5, 0.785]]
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from ..errors import InputError
from .backend import LocalizerConfig
from .map import LandmarkMap
from .measurements import detections_from_landmarks, wrap_angle
from .metrics import ate, rpe
from .paths import Trajectory, speed_unit_warning, yaw_unit_warning
from .run import (LocalizationResult, association_warning, attitude_summary, localize_sequence, path_counts,
                  reach_warning, wrong_associations)

COLUMNS = ("timestamp_s", "x_m", "y_m", "yaw_rad")
ALIASES = {"timestamp": "timestamp_s", "time": "timestamp_s", "t": "timestamp_s", "x": "x_m", "y": "y_m",
           "yaw": "yaw_rad"}
MAX_ROWS = 10_000_000
#: the largest magnitude of each column that is a pose (seconds up to the year 5000, metres, radians)
POSE_BOUNDS = (1e11, 1e5, 1e5, 1e5)


def read_trajectory_csv(path_or_file) -> Trajectory:
    """Read a pose CSV (see the module docstring), validated: finite values, rising timestamps."""
    src = str(path_or_file) if isinstance(path_or_file, (str, Path)) else "odometry CSV"
    try:
        # utf-8-sig: a spreadsheet's byte-order mark would otherwise stick to the first column's name
        text = Path(path_or_file).read_text(encoding="utf-8-sig") if isinstance(path_or_file, (str, Path)) \
            else path_or_file.read()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read: {exc}", "give a CSV with columns timestamp_s,x_m,y_m,yaw_rad", src) from None
    text = text.removeprefix("\ufeff")  # an open file read as text keeps it
    reader = csv.reader(io.StringIO(text))
    try:
        head = [ALIASES.get(h.strip().lower(), h.strip().lower()) for h in next(reader)]
    except StopIteration:
        raise InputError("the CSV is empty", "write a header timestamp_s,x_m,y_m,yaw_rad and one pose per row",
                         src) from None
    missing = [c for c in COLUMNS if c not in head]
    if missing:
        raise InputError(f"the CSV has no column(s) {missing} (header: {head})",
                         "name the columns timestamp_s,x_m,y_m,yaw_rad", src)
    cols = [head.index(c) for c in COLUMNS]
    rows = []
    for k, row in enumerate(reader, start=2):
        if not row or all(not v.strip() for v in row):
            continue
        try:
            vals = [float(row[i]) for i in cols]
        except (ValueError, IndexError):
            raise InputError(f"line {k}: {row!r} is not four numbers", "one pose per row: timestamp_s,x_m,y_m,yaw_rad",
                             src) from None
        if not all(np.isfinite(vals)):
            raise InputError(f"line {k}: a value is not finite ({row!r})", "repair or drop that row", src)
        far = [c for c, v, hi in zip(COLUMNS, vals, POSE_BOUNDS) if abs(v) > hi]
        if far:
            raise InputError(f"line {k}: {far[0]} = {vals[COLUMNS.index(far[0])]:.6g} is beyond "
                             f"{POSE_BOUNDS[COLUMNS.index(far[0])]:g}",
                             "seconds since 1970, metres and radians (repair or drop that row)", src)
        rows.append(vals)
        if len(rows) > MAX_ROWS:
            raise InputError(f"more than {MAX_ROWS} rows", "split the log", src)
    if len(rows) < 2:
        raise InputError(f"{len(rows)} pose(s): at least two are needed", "log the odometry over the whole drive", src)
    a = np.array(rows)
    bad = np.flatnonzero(np.diff(a[:, 0]) <= 0)
    if bad.size:
        raise InputError(f"timestamps do not rise at line {bad[0] + 3} ({a[bad[0], 0]} then {a[bad[0] + 1, 0]})",
                         "sort the rows by time and drop repeated timestamps", src)
    return Trajectory(a[:, 0], a[:, 1], a[:, 2], a[:, 3], source=src)


def write_trajectory_csv(path, t_s, poses) -> Path:
    """Write poses (n, 3) at times ``t_s`` as a pose CSV."""
    path = Path(path)
    poses = np.asarray(poses, float)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        for t, (x, y, yaw) in zip(t_s, poses):
            w.writerow([f"{t:.6f}", f"{x:.6f}", f"{y:.6f}", f"{yaw:.6f}"])
    return path


def interpolate_poses(traj: Trajectory, t_s) -> np.ndarray:
    """Poses (n, 3) at times ``t_s`` (within the trajectory's span), yaw unwrapped then wrapped."""
    t_s = np.asarray(t_s, float)
    yaw = np.unwrap(traj.yaw)
    out = np.stack([np.interp(t_s, traj.t_s, traj.x), np.interp(t_s, traj.t_s, traj.y),
                    np.interp(t_s, traj.t_s, yaw)], axis=1)
    out[:, 2] = wrap_angle(out[:, 2])
    return out


def relative_increments(poses) -> np.ndarray:
    """Robot-frame motion (forward m, left m, turn rad) between consecutive poses (n, 3)."""
    p = np.asarray(poses, float)
    d = np.diff(p[:, :2], axis=0)
    c, s = np.cos(p[:-1, 2]), np.sin(p[:-1, 2])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], wrap_angle(np.diff(p[:, 2]))], axis=1)


def localize_recorded(world: LandmarkMap, recordings, odometry: Trajectory, detector, *, start=None,
                      start_sigma=(0.05, 0.05, np.deg2rad(2.0)), truth: Trajectory | None = None,
                      backend: str = "gtsam", config: LocalizerConfig = LocalizerConfig(),
                      progress: bool = True) -> LocalizationResult:
    """Detect landmarks in each recording, match it to the odometry by timestamp, and localise.

    ``recordings``: an iterable of :class:`~echomark.sensor.recording.Recording` with
    ``timestamp_s`` (in time order). ``start``: the first measurement's pose in the map
    (x, y, yaw rad; default: the odometry's pose then). ``truth`` (map frame), if given, scores the
    run (ATE, RPE, wrong associations); otherwise those are None.
    """
    import time

    times, dets, skipped, det_ms, last_t = [], [], 0, [], None
    t_lo, t_hi = float(odometry.t_s[0]), float(odometry.t_s[-1])
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(unit="meas", desc="detect")
    for rec in recordings:
        if rec.timestamp_s is None:
            raise InputError("the recording has no timestamp, so it cannot be matched to the odometry",
                             "record with echomark (HDF5 or an MCAP log keep it), or give each file's time",
                             rec.source)
        # equal times are in order: frames that arrive in one read of a stream share a timestamp,
        # and two measurements at one time are taken at one odometry pose (a zero increment)
        if last_t is not None and rec.timestamp_s < last_t:
            raise InputError(f"recordings out of time order: {rec.timestamp_s!r} s comes after {last_t!r} s "
                             f"({last_t - rec.timestamp_s:.6g} s earlier)",
                             "give the recordings in the order they were made", rec.source)
        last_t = float(rec.timestamp_s)
        if not t_lo <= rec.timestamp_s <= t_hi:
            skipped += 1
            continue
        t0 = time.perf_counter()
        found = detector.detect(rec)
        det_ms.append(1e3 * (time.perf_counter() - t0))
        times.append(float(rec.timestamp_s))
        dets.append(detections_from_landmarks([lm for lm in found if not lm.low_confidence]))
        if bar is not None:
            bar.update()
    if bar is not None:
        bar.close()
    if len(times) < 2:
        raise InputError(f"{len(times)} recording(s) fall within the odometry's time span "
                         f"({t_lo:.3f}..{t_hi:.3f} s; {skipped} outside)",
                         "check that recordings and odometry share a clock (seconds since 1970)")
    odo_poses = interpolate_poses(odometry, times)
    inc = relative_increments(odo_poses)
    start = odo_poses[0] if start is None else np.asarray(start, float)
    start_cov = np.diag(np.square(start_sigma))
    est, filtered, pairs_all, ms, loc = localize_sequence(world, start, start_cov, inc, dets, backend=backend,
                                                          config=config, progress=progress)
    # the odometry placed at the start, for the figure and for its ATE
    c, s = np.cos(start[2] - odo_poses[0, 2]), np.sin(start[2] - odo_poses[0, 2])
    rel = odo_poses[:, :2] - odo_poses[0, :2]
    odo_xy = start[:2] + rel @ np.array([[c, s], [-s, c]])
    odo = Trajectory(np.array(times), odo_xy[:, 0], odo_xy[:, 1], wrap_angle(odo_poses[:, 2] - odo_poses[0, 2] + start[2]))
    summary = dict(path="recorded", backend=backend, seed=None, measurements=len(times), outside_odometry=skipped,
                   path_m=float(odo.distance_m[-1]), landmarks=len(world), detections=int(sum(len(d) for d in dets)),
                   associations=int(sum(len(p) for p in pairs_all)), wrong_associations=None, ate_m=None,
                   ate_aligned_m=None, odometry_ate_m=None, odometry_ate_aligned_m=None, rpe_m=None,
                   truth_measurements=None,
                   ms_per_measurement=ms, detector_ms_per_measurement=float(np.median(det_ms)),
                   reacquired=int(getattr(loc, "reacquired", 0)), **path_counts(pairs_all))
    truth_at, truth_warning = None, None
    if truth is not None:
        # scored only where the truth was logged: interpolation would hold its first or last pose
        # still over the rest of the drive and score the estimate against that
        t = np.array(times)
        cov = (t >= truth.t_s[0]) & (t <= truth.t_s[-1])
        n_cov = int(cov.sum())
        span = f"truth {truth.t_s[0]:.3f}..{truth.t_s[-1]:.3f} s, measurements {t[0]:.3f}..{t[-1]:.3f} s"
        if n_cov < 2:
            raise InputError(f"the truth covers {n_cov} of {len(t)} measurements ({span}): nothing to score",
                             "log the truth over the drive, on the recordings' clock (or drop --truth)",
                             truth.source or "--truth")
        if n_cov < len(t):
            truth_warning = (f"{truth.source or 'truth'}: the truth covers {n_cov} of {len(t)} measurements ({span}): "
                             f"ATE, RPE and wrong associations are over those {n_cov} only (log the truth over the "
                             "whole drive)")
        truth_poses = interpolate_poses(truth, t[cov])
        truth_at = Trajectory(t[cov], truth_poses[:, 0], truth_poses[:, 1], truth_poses[:, 2], source=truth.source)
        e, o = est[cov], odo.xy[cov]
        summary.update(wrong_associations=wrong_associations([p for p, c in zip(pairs_all, cov) if c], truth_poses,
                                                             world),
                       ate_m=ate(e[:, :2], truth_at.xy), ate_aligned_m=ate(e[:, :2], truth_at.xy, align=True),
                       odometry_ate_m=ate(o, truth_at.xy), odometry_ate_aligned_m=ate(o, truth_at.xy, align=True),
                       rpe_m=rpe(e, truth_poses), truth_measurements=n_cov)
        if n_cov == len(t):  # the path's length from the truth where it spans the drive, else the odometry's
            summary["path_m"] = float(truth_at.distance_m[-1])
    summary.update(attitude_summary(loc))
    outside = (f"{skipped} of {skipped + len(times)} recordings fall outside the odometry's time span "
               f"({t_lo:.3f}..{t_hi:.3f} s) and were left out (log the odometry over the whole drive)") if skipped else None
    summary["warnings"] = [w for w in (outside, yaw_unit_warning(odometry), speed_unit_warning(odometry),
                                       None if truth is None else yaw_unit_warning(truth, name="truth"),
                                       None if truth is None else speed_unit_warning(truth, name="truth"), truth_warning,
                                       reach_warning(world, odo.xy), association_warning(summary)) if w]
    result = LocalizationResult(truth_at, odo, est, world, pairs_all, summary)
    result.t_s = np.array(times)
    return result
