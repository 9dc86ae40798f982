"""Figures: the energyscape with echo candidates, and cochleograms (matplotlib, no screen needed)."""

from __future__ import annotations

import warnings

import numpy as np

from ._runs import atomic_path


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _blank_reason(result) -> str | None:
    """Why an energyscape has nothing to show (all zeros, or every channel dead), else None."""
    peak = float(np.max(result.smoothed)) if result.smoothed.size else 0.0
    if result.health.all_zero:
        return "the recording is all zeros"
    if np.all(result.health.rms == 0):
        return "every channel is constant (no signal)"
    if not (np.isfinite(peak) and peak > 0):
        return "the energyscape is all zeros"
    return result.no_echoes_because


def plot_energyscape(result, out, *, dynamic_range_db: float = 40.0) -> None:
    """Energyscape in dB re its maximum: range vs azimuth (2D grid) or azimuth vs elevation (3D).

    A recording with nothing to image (all zeros, or every channel dead) gives a blank image at
    the bottom of the scale, titled with the reason, and a warning: dividing by its maximum would
    fill the image with NaN.
    """
    plt = _plt()
    img = result.smoothed
    blank = _blank_reason(result)
    if blank:
        warnings.warn(f"{blank}: the energyscape image is blank", stacklevel=2)
        db = np.full(img.shape, -float(dynamic_range_db))
    else:
        db = 20 * np.log10(np.maximum(img / img.max(), 10 ** (-dynamic_range_db / 20)))
    d = result.directions
    fig, ax = plt.subplots(figsize=(7, 5), dpi=110)
    if d.kind == "2d":
        m = ax.pcolormesh(d.azimuth_deg, result.range_m, db.T, shading="nearest", cmap="magma",
                          vmin=-dynamic_range_db, vmax=0)
        ax.set_xlabel("azimuth (deg, + = left)")
        ax.set_ylabel("range (m)")
        for k, e in enumerate(result.echoes):
            ax.plot(e.azimuth_deg, e.range_m, "c+", ms=10, mew=1.5)
            ax.annotate(str(k), (e.azimuth_deg, e.range_m), color="c", xytext=(4, 4), textcoords="offset points")
    else:
        m = ax.scatter(d.azimuth_deg, d.elevation_deg, c=db.max(axis=1), cmap="magma", s=12,
                       vmin=-dynamic_range_db, vmax=0)
        ax.set_xlabel("azimuth (deg)")
        ax.set_ylabel("elevation (deg)")
        for k, e in enumerate(result.echoes):
            ax.plot(e.azimuth_deg, e.elevation_deg, "c+", ms=10, mew=1.5)
            ax.annotate(f"{k}: {e.range_m:.2f} m", (e.azimuth_deg, e.elevation_deg), color="c", xytext=(4, 4),
                        textcoords="offset points", fontsize=8)
    fig.colorbar(m, ax=ax, label="dB re max")
    ax.set_title(f"energyscape: no signal ({blank})" if blank else f"energyscape, {len(result.echoes)} echo candidates")
    fig.tight_layout()
    with atomic_path(out) as tmp:
        fig.savefig(tmp)
    plt.close(fig)


def plot_cochleogram(coch, out, *, title: str = "", centre_frequencies_hz=None, frame_s: float = 20e-6) -> None:
    """A cochleogram image: band (centre frequency) vs time frame."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=110)
    n_bands, n_frames = coch.shape
    extent = [0, n_frames * frame_s * 1e3, 0, n_bands]
    m = ax.imshow(coch, origin="lower", aspect="auto", extent=extent, cmap="viridis", vmin=0, vmax=1)
    if centre_frequencies_hz is not None:
        ticks = np.arange(0, n_bands, 8)
        ax.set_yticks(ticks + 0.5)
        ax.set_yticklabels([f"{centre_frequencies_hz[t] / 1e3:.0f}" for t in ticks])
        ax.set_ylabel("centre frequency (kHz)")
    ax.set_xlabel("time in window (ms)")
    ax.set_title(f"cochleogram {title}")
    fig.colorbar(m, ax=ax, label="normalised level")
    fig.tight_layout()
    with atomic_path(out) as tmp:
        fig.savefig(tmp)
    plt.close(fig)


def plot_detections(result, landmarks, out, *, truth: dict | list | None = None, cochleogram=None,
                    dynamic_range_db: float = 40.0, title: str = "", unsigned_orientation: bool = False) -> None:
    """Energyscape (2D grid: range vs azimuth; 3D: each direction's strongest echo) with the echo
    candidates, the detected landmarks and, if given, the true landmark (a dict) or landmarks (a
    list of dicts); beside it the cochleogram of the first detection."""
    plt = _plt()
    img = result.smoothed
    peak = float(img.max()) if img.size else 0.0
    db = (20 * np.log10(np.maximum(img / peak, 10 ** (-dynamic_range_db / 20))) if peak > 0
          else np.full(img.shape, -dynamic_range_db))  # a silent recording: a blank image, no warning
    d = result.directions
    fig, axes = plt.subplots(1, 2 if cochleogram is not None else 1, figsize=(12 if cochleogram is not None else 7, 5),
                             dpi=110, squeeze=False)
    ax = axes[0, 0]
    if d.kind == "2d":
        m = ax.pcolormesh(d.azimuth_deg, result.range_m, db.T, shading="nearest", cmap="magma",
                          vmin=-dynamic_range_db, vmax=0)
        ax.set_xlabel("azimuth (deg, + = left)")
        ax.set_ylabel("range (m)")
        pos = lambda o: (o["azimuth_deg"], o["range_m"])  # noqa: E731
    else:
        m = ax.scatter(d.azimuth_deg, d.elevation_deg, c=db.max(axis=1), cmap="magma", s=12,
                       vmin=-dynamic_range_db, vmax=0)
        ax.set_xlabel("azimuth (deg)")
        ax.set_ylabel("elevation (deg)")
        pos = lambda o: (o["azimuth_deg"], o["elevation_deg"])  # noqa: E731
    for e in result.echoes:
        ax.plot(*pos(e.to_dict()), "c+", ms=7, mew=1)
    for k, lm in enumerate(landmarks):
        x, y = pos(lm.to_dict())
        colour = "yellow" if lm.low_confidence else "lime"
        ax.plot(x, y, "o", mfc="none", mec=colour, ms=14, mew=2)
        orient = "" if lm.orientation_deg is None else (f", |turn| {lm.orientation_deg:.0f} deg" if unsigned_orientation
                                                        else f", {lm.orientation_deg:+.0f} deg")
        # the 2D fan stacks the labels (detections there share an azimuth); in 3D they sit apart
        ax.annotate(f"{lm.class_name} {100 * lm.confidence:.0f}%{orient}", (x, y), color=colour,
                    xytext=(10, 10 + 14 * k) if d.kind == "2d" else (9, 5), textcoords="offset points", fontsize=9)
    truths = [t for t in (list(truth) if isinstance(truth, (list, tuple)) else [truth] if truth else [])
              if t.get("class_index", -1) >= 0]
    has_truth = bool(truths)
    for t in truths:  # a white cross edged in black: seen on light and dark pixels alike
        ax.plot(*pos(t), "kx", ms=11, mew=4)
        ax.plot(*pos(t), "wx", ms=10, mew=2)
    # the legend explains every mark, whether or not this figure has one of each kind
    from matplotlib.lines import Line2D

    keys = [Line2D([], [], ls="none", marker="+", color="c", ms=7, mew=1, label=f"echo candidates ({len(result.echoes)})"),
            Line2D([], [], ls="none", marker="o", mfc="none", mec="lime", ms=10, mew=2, label="landmark"),
            Line2D([], [], ls="none", marker="o", mfc="none", mec="yellow", ms=10, mew=2, label="low confidence")]
    if has_truth:
        keys.append(Line2D([], [], ls="none", marker="x", color="w", mec="k", ms=9, mew=2,
                           label="truth " + " ".join(t.get("class_name", "") for t in truths)))
    if d.kind == "2d":
        ax.legend(handles=keys, loc="upper right", fontsize=8, facecolor="0.85")
    else:  # below the axes: a 3D view has marks everywhere
        ax.legend(handles=keys, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, fontsize=8, facecolor="0.85")
    fig.colorbar(m, ax=ax, label="dB re max")
    ax.set_title(title or f"energyscape: {len(result.echoes)} candidates, {len(landmarks)} landmarks")
    if cochleogram is not None:
        ax2 = axes[0, 1]
        fc = result.frontend.gammatone_bank.centre_frequencies_hz
        n_bands, n_frames = cochleogram.shape
        frame_s = result.frontend.cochleogram_config.hop_samples / result.frontend.fs_hz
        im = ax2.imshow(cochleogram, origin="lower", aspect="auto", cmap="viridis", vmin=0, vmax=1,
                        extent=[0, n_frames * frame_s * 1e3, 0, n_bands])
        ticks = np.arange(0, n_bands, 8)
        ax2.set_yticks(ticks + 0.5)
        ax2.set_yticklabels([f"{fc[t] / 1e3:.0f}" for t in ticks])
        ax2.set_ylabel("centre frequency (kHz)")
        ax2.set_xlabel("time in window (ms)")
        ax2.set_title("cochleogram of the first detection" if landmarks else "cochleogram of the strongest echo")
        fig.colorbar(im, ax=ax2, label="normalised level")
    fig.tight_layout()
    with atomic_path(out) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
