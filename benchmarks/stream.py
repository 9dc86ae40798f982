"""The live sensor end to end: sensor-sim -> echomark stream -> MCAP, in real time.

    python benchmarks/stream.py [--frames 1000] [--rate-hz 27.5] [--pool 8] [--out benchmarks/results/stream.json]

The simulated sensor runs as its own process (``echomark sensor-sim``, as a real sensor is its
own device) and sends pre-rendered default scenes as serial frames over TCP at the sensor's
rate. This process reads them (``LiveDetector``: a reading thread, a two-frame queue that drops
the oldest frame when processing falls behind), detects, and writes an MCAP log of
``vision_msgs/Detection3DArray`` + ``sensor_msgs/PointCloud2`` every frame. It reports, per
variant: frames received / processed / dropped / missing, the arrival-to-result latency (median,
p90, p99), the serialisation time per frame and whether every message reads back with
``rosbags`` and ``mcap``.

Variants:

* ``2D``: the paper models on the 2D fan, detections and echoes logged; the goal is >= 1,000
  frames at 27.5 Hz with 0 dropped and a median latency <= 20 ms;
* ``2D + image + raw``: also the energyscape every 10th frame (float32) and every raw frame;
* ``3D robot @ R Hz``: the robot models on their 3D sector, at decreasing rates, to find the
  rate it sustains without drops.

Baselines in the same run: the same work offline on the same pooled measurements (PDM decode +
``Detector.analyse`` in a loop, no stream, no simulator), back to back and paced at the sensor's
rate (sleeping between frames, as a live run does: the cores idle and cool between frames, which
on the development VM costs 30-50 %). The latency's ratio to the paced baseline is the cost of
streaming itself (the reading thread and the simulator share the two cores with the detector).
"""

from __future__ import annotations

import argparse
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _results import write_results

from echomark import Detector, __version__
from echomark.ros2 import McapLog
from echomark.sensor.pdm import PCM_FS_HZ, decode_pdm
from echomark.sensor.recording import Recording
from echomark.stream import FramePool, LiveDetector, render_pool


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def offline_ms(det: Detector, pool: FramePool, repeats: int, *, rate_hz: float = 0.0) -> float:
    """The same work without the stream: decode each pooled frame and detect, in a loop, back to
    back (``rate_hz=0``) or one frame per sensor period, sleeping in between as a live run does."""
    LiveDetector(det).warm_up()
    times, next_t = [], time.perf_counter()
    for _ in range(repeats):
        for words in pool.words:
            while rate_hz and time.perf_counter() < next_t:
                time.sleep(0.0005)
            next_t = time.perf_counter() + (1.0 / rate_hz if rate_hz else 0.0)
            t0 = time.perf_counter()
            det.analyse(Recording(decode_pdm(words), PCM_FS_HZ))
            times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def read_back(path: Path) -> dict:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    n_rosbags = 0
    with AnyReader([path]) as reader:
        for conn, _, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)
            n_rosbags += 1
    with open(path, "rb") as fh:
        n_mcap = sum(1 for _ in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    return dict(rosbags=n_rosbags, mcap=n_mcap)


def run_variant(name, det, pool_file, *, frames, rate_hz, workdir, raw=False, image_every=0):
    port = free_port()
    made = FramePool.load(pool_file).config  # sensor-sim serves a pool file only for the options it was made with
    sim = subprocess.Popen([sys.executable, "-m", "echomark", "sensor-sim", "--port", str(port), "--rate-hz",
                            str(rate_hz), "--frames", str(frames), "--pool-file", str(pool_file), "--quiet",
                            "--seed", str(made["seed"]), "--pool", str(made["n_frames"]), "--scene", made["scene"]],
                           stderr=subprocess.PIPE, text=True)
    try:
        log_path = workdir / f"{name.replace(' ', '_').replace('@', 'at').replace('+', 'and')}.mcap"
        with McapLog(log_path, raw=raw, image_every=image_every) as log:
            live = LiveDetector(det, mcap=log)
            # the simulator needs a moment to start listening: --reconnect retries until it does
            live.run(f"tcp://127.0.0.1:{port}", reconnect=True, reconnect_limit=40, max_frames=frames)
        s = live.summary
        sim.wait(timeout=30)
        if s["received"] == 0:
            raise RuntimeError(f"the simulated sensor sent nothing: {sim.stderr.read().strip()[-500:]}")
    finally:
        if sim.poll() is None:
            sim.kill()
    counts = read_back(log_path)
    written = sum(s["mcap"]["messages"].values())
    row = dict(frames=s["received"], processed=s["processed"], dropped=s["dropped"], failed=s["failed"],
               missing=s["missing"], rate_hz=rate_hz, latency_ms=s["latency"], serialise_ms=s["mcap"]["ms_per_frame"],
               messages_written=written, read_back=counts, all_read_back=counts["rosbags"] == written == counts["mcap"],
               mcap_mb=round(log_path.stat().st_size / 1e6, 2), reconnects=s["reconnects"])
    lat = row["latency_ms"]
    print(f"{name:26s} {row['frames']:6d} {row['processed']:9d} {row['dropped']:7d} {row['missing']:7d} "
          f"{lat['median_ms']:8.1f} {lat['p90_ms']:7.1f} {lat['p99_ms']:7.1f} "
          f"{row['serialise_ms']['detections']:8.3f} {row['serialise_ms']['energyscape']:7.3f} "
          f"{row['serialise_ms']['raw']:6.2f}  {'yes' if row['all_read_back'] else 'NO'}", flush=True)
    log_path.unlink()
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=1000, help="frames of the 2D run")
    ap.add_argument("--frames-3d", type=int, default=200, help="frames of each 3D run")
    ap.add_argument("--rate-hz", type=float, default=27.5)
    ap.add_argument("--rates-3d", default="27.5,20,15", help="rates tried for the 3D robot detector")
    ap.add_argument("--pool", type=int, default=8, help="scenes pre-rendered and replayed")
    ap.add_argument("--repeats", type=int, default=5, help="passes over the pool for the offline baseline")
    ap.add_argument("--no-3d", action="store_true")
    ap.add_argument("--out", default="benchmarks/results/stream.json")
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        pool_file = workdir / "pool.npz"
        t0 = time.perf_counter()
        pool = render_pool(args.pool, seed=2026)
        pool.save(pool_file)
        print(f"rendered a pool of {args.pool} scenes in {time.perf_counter() - t0:.1f} s")
        variants = [("2D", dict(model="paper"), dict(frames=args.frames, rate_hz=args.rate_hz)),
                    ("2D + image + raw", dict(model="paper"),
                     dict(frames=max(args.frames // 4, 2), rate_hz=args.rate_hz, raw=True, image_every=10))]
        if not args.no_3d:
            for r in [float(x) for x in args.rates_3d.split(",")]:
                variants.append((f"3D robot @ {r:g} Hz", dict(model="robot"), dict(frames=args.frames_3d, rate_hz=r)))
        detectors, baseline, paced = {}, {}, {}
        print(f"\n{'variant':26s} {'frames':>6s} {'processed':>9s} {'dropped':>7s} {'missing':>7s} {'lat p50':>8s} "
              f"{'p90':>7s} {'p99':>7s} {'ser. ms':>8s} {'image':>7s} {'raw':>6s}  read back")
        rows = {}
        for name, dkw, vkw in variants:
            key = dkw["model"]
            if key not in detectors:
                detectors[key] = Detector(dkw["model"])
                baseline[key] = offline_ms(detectors[key], pool, args.repeats)
            paced_key = (key, vkw["rate_hz"])
            if paced_key not in paced:
                paced[paced_key] = offline_ms(detectors[key], pool, args.repeats, rate_hz=vkw["rate_hz"])
            rows[name] = run_variant(name, detectors[key], pool_file, workdir=workdir, **vkw)
            rows[name]["offline_detect_ms"] = baseline[key]
            rows[name]["offline_paced_detect_ms"] = paced[paced_key]
            rows[name]["latency_ratio_to_offline"] = round(rows[name]["latency_ms"]["median_ms"] / baseline[key], 2)
            rows[name]["latency_ratio_to_paced"] = round(rows[name]["latency_ms"]["median_ms"] / paced[paced_key], 2)
    print("\noffline baselines (decode + Detector.analyse on the pooled frames, same run): back to back "
          + ", ".join(f"{k} {v:.1f} ms" for k, v in baseline.items()) + "; paced at the sensor's rate "
          + ", ".join(f"{k} @ {r:g} Hz {v:.1f} ms" for (k, r), v in paced.items()))
    for name, row in rows.items():
        print(f"{name:26s} latency / back-to-back {row['latency_ratio_to_offline']:.2f}, / paced "
              f"{row['latency_ratio_to_paced']:.2f}")
    sustained = [r for n, r in rows.items() if n.startswith("3D") and r["dropped"] == 0]
    results = dict(version=__version__, machine=platform.machine(), cpus=os.cpu_count(), python=platform.python_version(),
                   pool=args.pool, variants=rows, offline_detect_ms=baseline,
                   offline_paced_detect_ms={f"{k} @ {r:g} Hz": v for (k, r), v in paced.items()},
                   three_d_sustained_hz=max((r["rate_hz"] for r in sustained), default=None))
    write_results(args.out, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
