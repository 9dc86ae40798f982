"""The live sensor: ``stream``, ``sensor-sim`` (a simulated one) and ``mcap-repair`` (a killed log made whole)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..errors import EchomarkError, InputError
from ..schema import AIR_TEMPERATURE_C, DEFAULT_TEMPERATURE_C
from ._common import (
    _add_detector_rule_options, _detector, _front_end_options, _geometry, _grid, _number, _on_main_thread,
    _output, _parse_range_window,
)


def cmd_stream(args) -> int:
    import signal

    from ..ros2 import McapLog
    from ..stream.live import LiveDetector
    from ..stream.sources import SourceError, open_source

    if not args.mcap:  # they shape the MCAP log: without one they would be ignored silently
        for flag, given in (("--raw", args.raw), ("--image-every", args.image_every)):
            if given:
                raise InputError("applies to the MCAP log only", f"add --mcap FILE.mcap, or drop {flag}", flag)
    if args.reconnect_limit is not None and not args.reconnect:
        raise InputError("limits --reconnect, which is not given", "add --reconnect, or drop --reconnect-limit",
                         "--reconnect-limit")
    source = open_source(args.source, baud=args.baud)  # a bad SOURCE is refused before any work
    if args.reconnect and not source.reconnectable:
        raise InputError("a file or standard input cannot be reopened", "drop --reconnect", "--reconnect")
    frame_bytes = 4 * args.frame_words + 12  # header, index, words, footer
    if args.stall_bytes and args.stall_bytes < frame_bytes:
        raise InputError(f"{args.stall_bytes} bytes is less than one frame ({frame_bytes} bytes at --frame-words "
                         f"{args.frame_words}): every connection would stall", f"give at least {2 * frame_bytes}, "
                         "or leave it unset (4 frames' worth)", "--stall-bytes")
    for option in ("mcap", "view_save"):  # before the detector loads: nothing replaced, never the source
        if getattr(args, option):
            _output(args, getattr(args, option))
    det = _detector(args, _front_end_options(args))
    log = view = None
    if args.view or args.view_save:
        from ..stream.view import RerunView

        view = RerunView(spawn=args.view, save_path=args.view_save, image_every=args.view_image_every,
                         warn_out=sys.stderr)
    if args.mcap:
        import os

        final = Path(args.mcap)
        # replacing a log (--force): the new one is written beside it and takes its name when closed, so a
        # source that gives nothing, or a kill, leaves the old log as it was
        target = final.with_name(f".{final.stem}.{os.getpid()}.partial{final.suffix}") if final.exists() else final
        log = McapLog(target, raw=args.raw, image_every=args.image_every, image_encoding=args.image_encoding,
                      flush_every_s=args.flush_every_s)
    import threading

    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    stopping = threading.Event()

    def terminate(signum, frame):  # Ctrl-C, or a service manager's stop: end the run, closing the log
        # the flag too: the run checks it at every frame, should a library have caught the exception
        stopping.set()
        raise KeyboardInterrupt

    if _on_main_thread():
        for sig in previous:
            signal.signal(sig, terminate)
    try:
        live = LiveDetector(det, json_out=sys.stdout if args.json else None, mcap=log,
                            temperature_c=DEFAULT_TEMPERATURE_C if args.temperature_c is None else args.temperature_c,
                            geometry=_geometry(args), text_out=sys.stderr if not args.json else None,
                            on_result=view, warn_out=sys.stderr, source_name=args.source)
        if not args.json:
            print(f"echomark: reading {args.source} (Ctrl-C to stop)", file=sys.stderr)
        stats = live.run(source, frame_words=args.frame_words, drop=args.drop, queue_frames=args.queue_frames,
                         reconnect=args.reconnect, max_frames=args.frames, stop=stopping,
                         stall_timeout_s=args.stall_timeout_s, stall_bytes=args.stall_bytes,
                         reconnect_limit=args.reconnect_limit)
    finally:
        if log is not None:
            log.close()
            if not any(log.counts.values()):  # nothing came to log (a bad source): leave no empty file behind
                log.path.unlink(missing_ok=True)
                log = None
            elif log.path != final:
                os.replace(log.path, final)
        if view is not None:
            view.close()
        if _on_main_thread():
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    s = live.summary
    lat = s["latency"]
    print(f"echomark: {s['received']} frames received, {s['processed']} processed, {s['dropped']} dropped (processing "
          f"behind), {s['failed']} failed, {s['missing']} missing (index gaps), {s['framing']['skipped_bytes']} bytes "
          f"skipped, {s['reconnects']} reconnections; "
          + (f"latency median {lat['median_ms']} ms, p99 {lat['p99_ms']} ms; " if lat["count"] else "")
          + f"ended: {s['ended_because']}" + (f"; wrote {args.mcap}" if log is not None else
                                            "; nothing to log, no log written" if args.mcap else ""), file=sys.stderr)
    print(f"echomark: {100 * s['dropped_fraction']:.1f} % dropped, {s['stalls']} stall(s), "
          f"{s['failed_attempts']} failed connection attempt(s); channel health: {s['health']['latest']} "
          f"({s['health']['frames_with_bad_channels']} frame(s) with bad channels, {s['health']['blank_frames']} "
          f"blank)" + (f"; {s['behind_hint']}" if s["behind_hint"] else ""), file=sys.stderr)
    err = stats.error
    if err is not None and s["ended_because"] != "interrupted":  # a watchdog, or the source failed: say why
        if isinstance(err, EchomarkError):
            line = str(err) if getattr(err, "source", None) else f"{args.source}: {err}"
        else:
            reason, fix = ((err.problem, err.fix) if isinstance(err, SourceError)
                           else (f"{type(err).__name__}: {err}", _SOURCE_FIX.get(source.kind, "check the source")))
            if args.reconnect:  # it kept trying, and gave up
                fix = fix.replace("? --reconnect keeps trying", "?")
            line = f"{args.source}: {reason} ({fix})"
        print(f"echomark: error: {line}", file=sys.stderr)
        return 2
    if stats.received == 0 and s["ended_because"] != "interrupted":  # nothing came: say why, not "0 frames"
        reason = (f"no sensor frame in it ({s['framing']['skipped_bytes']} bytes skipped: no header with a footer "
                  f"--frame-words {args.frame_words} words after it)")
        fix = ("a frame is the header 0x51534E12, an index, the PDM words and the footer 0x2F418672: check that "
               "--frame-words is the sensor's setting; a bare .bin measurement is read by `echomark detect`")
        print(f"echomark: error: {args.source}: {reason} ({fix})", file=sys.stderr)
        return 2
    return 130 if s["ended_because"] == "interrupted" else 0


#: what to check when a stream source gave no frame at all, by its kind
_SOURCE_FIX = {
    "tcp": "is the sensor, its bridge or `echomark sensor-sim` listening there? --reconnect keeps trying",
    "serial": "check the device path (e.g. /dev/ttyACM0), that it is plugged in and that you may open it "
              "(the dialout group)",
    "file": "check the path and its permissions",
}


def cmd_mcap_repair(args) -> int:
    from ..ros2 import repair_mcap

    _output(args, args.out)
    r = repair_mcap(args.log, args.out, overwrite=args.force)
    if args.json:
        print(json.dumps(r))
    else:
        for topic, n in sorted(r["messages"].items()):
            print(f"{topic}: {n} message(s)")
        state = "the log was closed by its writer" if r["complete"] else r["problem"]
        skipped = f"{r['bytes_skipped']:,} skipped where damaged, " if r.get("bytes_skipped") else ""
        print(f"recovered {r['messages_total']} message(s) from {r['bytes_read']:,} of {r['size']:,} bytes "
              f"({skipped}{r['bytes_lost']:,} lost at the end; {state}); wrote {r['out']}")
    return 0


def cmd_sensor_sim(args) -> int:
    from ..stream.sensor_sim import FaultPlan, FramePool, SensorSimulator, render_pool

    import socket

    socket.create_server((args.host, args.port)).close()  # a busy port or a bad host: said before rendering
    if args.pool_file and Path(args.pool_file).exists():
        pool = FramePool.load(args.pool_file)
        asked = (dict(seed=args.seed, path=args.path, rate_hz=float(args.rate_hz)) if args.path else
                 dict(seed=args.seed, scene=args.scene, n_frames=args.pool))
        if args.path and "pool" in pool.config:
            asked["pool"] = args.pool
        wrong = pool.mismatch(asked)
        if wrong:
            raise InputError(f"the pool in it was made with {wrong}, which the options do not ask for",
                             "give the options it was made with, another --pool-file, or delete it to render anew",
                             str(args.pool_file))
    else:
        if args.pool_file:
            _output(args, args.pool_file)
        if args.path:
            from ..stream.sensor_sim import render_path_pool

            pool = render_path_pool(args.pool, path=args.path, seed=args.seed, rate_hz=args.rate_hz,
                                    progress=not args.quiet)
        else:
            pool = render_pool(args.pool, seed=args.seed, scene=args.scene, progress=not args.quiet)
        if args.pool_file:
            pool.save(args.pool_file)
    faults = FaultPlan(drop_bytes_every=args.drop_bytes_every, flip_every=args.flip_every, cut_every=args.cut_every,
                       hangup_every=args.hangup_every, seed=args.seed)
    sim = SensorSimulator(pool, host=args.host, port=args.port, rate_hz=args.rate_hz, frames=args.frames,
                          faults=faults)
    kind = f"poses along the {pool.config['path']}" if pool.config.get("path") else f"{pool.config.get('scene')} scenes"
    print(f"echomark: sensor simulator on {sim.address} ({len(pool)} pooled {kind}, "
          f"{args.rate_hz:g} Hz)", file=sys.stderr, flush=True)
    try:
        stats = sim.serve()
    except KeyboardInterrupt:
        sim.stop()
        stats = sim.stats
    print(f"echomark: sent {stats.frames_sent} frames to {stats.connections} connection(s) "
          f"({json.dumps(stats.to_dict())})", file=sys.stderr)
    return 0


def add_parsers(command, sub) -> None:
    """Add this module's commands: ``command(name, help, func)`` makes a subparser (``sub``
    for a group of its own)."""
    st = command("stream", "detect landmarks on a live sensor (TCP, serial, a file or stdin) in real time; JSON lines "
                           "and an MCAP log of ROS 2 messages", cmd_stream)
    st.add_argument("--source", required=True,
                    help="tcp://HOST:PORT, serial:DEVICE (or a device path), a file of frames, or - for stdin")
    st.add_argument("--json", action="store_true",
                    help="one JSON line per frame received (processed, dropped or failed) and a summary")
    st.add_argument("--mcap", help="write an MCAP log (vision_msgs/Detection3DArray, sensor_msgs/PointCloud2, ...)")
    st.add_argument("--raw", action="store_true", help="log the raw frames too (echomark_msgs/PdmFrame), for replay")
    st.add_argument("--image-every", type=_number(0, 10**6, whole=True), default=0,
                    help="log the energyscape (marine_acoustic_msgs/ProjectedSonarImage) every N frames; 0: never")
    st.add_argument("--flush-every-s", type=_number(0.0, 3600.0), default=1.0,
                    help="the MCAP log reaches the disk at least this often: what a kill can lose (docs/logs.md); "
                         "0: every message")
    st.add_argument("--image-encoding", choices=["float32", "uint8"], default="float32",
                    help="the energyscape's pixels: the envelope as is, or dB above the noise floor")
    st.add_argument("--view", action="store_true", help="a live view in the rerun viewer (the [view] extra)")
    st.add_argument("--view-save", metavar="FILE.rrd", help="write the live view to a rerun file instead (or too)")
    st.add_argument("--view-image-every", type=_number(0, 10**6, whole=True), default=1,
                    help="the view's energyscape every N frames; 0: never")
    st.add_argument("--frame-words", type=_number(32768, 32768 * 64, whole=True), default=163840,
                    help="PDM words per frame, as the sensor is set (a multiple of 32768)")
    st.add_argument("--frames", type=_number(1, 10**9, whole=True), help="stop after this many frames")
    st.add_argument("--reconnect", action="store_true",
                    help="when a TCP or serial source closes or stalls, reconnect with back-off (the gap is counted)")
    st.add_argument("--reconnect-limit", type=_number(1, 10**9, whole=True), metavar="N",
                    help="with --reconnect: end (exit 2) after N failed connection attempts in a row (unset: never)")
    st.add_argument("--stall-timeout-s", type=_number(0.0, 86400.0), default=10.0,
                    help="no frame for this long: the source has stalled (a warning, then --reconnect or exit 2); "
                         "0: never")
    st.add_argument("--stall-bytes", type=_number(0, 2**50, whole=True), metavar="N",
                    help="this many bytes without a frame: the source sends no frames (as a stall; unset: 4 frames' "
                         "worth; 0: never)")
    st.add_argument("--drop", choices=["oldest", "none"],
                    help="when processing falls behind: drop the oldest frame (unset: so for live sources), or "
                         "wait (unset: so for files)")
    st.add_argument("--queue-frames", type=_number(1, 64, whole=True), default=2, help="frames waiting at most")
    st.add_argument("--baud", type=_number(1, 10**9, whole=True), default=12_000_000, help="serial baud rate")
    st.add_argument("--model", help="a run folder, a bundle, or a bundled name (paper, robot)")
    st.add_argument("--min-confidence", type=_number(0.0, 1.0), default=0.5,
                    help="below it a detection is marked low confidence")
    _add_detector_rule_options(st)
    st.add_argument("--layout", default=None, help="microphone layout: ertis-v3d1 (the default when unset) or a CSV")
    st.add_argument("--temperature-c", type=_number(*AIR_TEMPERATURE_C), help="air temperature in degC (unset: 20)")
    st.add_argument("--grid", type=_grid, help="directions (unset: the model's training grid)")
    st.add_argument("--refine", action="store_true", help="refine every echo's direction on a 1-deg local grid")
    st.add_argument("--range-window-m", type=_parse_range_window, default=(0.5, 5.0), metavar="MIN:MAX",
                    help="ranges imaged, in metres")
    st.add_argument("--exclude-bad-channels", action="store_true", help="leave dead and clipped channels out")
    st.add_argument("--keep-ghosts", action="store_true", help="keep floor ghosts, marked")
    st.add_argument("--sensor-height-m", type=_number(0.01, 20.0), help="the array centre's height above the floor")
    st.add_argument("--sensor-pitch-deg", type=_number(-60.0, 60.0), default=0.0,
                    help="the sensor's pitch against the floor (up positive; default 0, level)")
    st.add_argument("--sensor-roll-deg", type=_number(-60.0, 60.0), default=0.0,
                    help="the sensor's roll against the floor (left side up positive; default 0)")

    mr = command("mcap-repair", "rewrite a killed or cut MCAP log (no summary) as a whole one: every complete "
                                "record, with the summary and indexes that mcap's seeking reader and rosbags need",
                 cmd_mcap_repair)
    mr.add_argument("log", help="the damaged .mcap (never written to)")
    mr.add_argument("--out", required=True, help="the repaired .mcap (a new file; it appears only when complete)")
    mr.add_argument("--json", action="store_true",
                    help="one JSON object: messages per topic, bytes read and lost, why the log ends early")

    ss = command("sensor-sim", "a simulated eRTIS on a TCP port: pre-rendered scenes sent as the sensor's serial "
                               "frames at its rate", cmd_sensor_sim)
    ss.add_argument("--port", type=_number(0, 65535, whole=True), required=True, help="TCP port (0: any free one)")
    ss.add_argument("--host", default="127.0.0.1", help="address to listen on")
    ss.add_argument("--rate-hz", type=_number(0.0, 1000.0), default=27.5, help="frames per second (0: flat out)")
    ss.add_argument("--frames", type=_number(1, 10**9, whole=True), help="stop after this many frames (unset: never)")
    ss.add_argument("--seed", type=_number(0, 2**32 - 1, whole=True), default=0, help="seed of the scenes")
    ss.add_argument("--pool", type=_number(1, 10000, whole=True), default=8, help="scenes rendered and replayed")
    ss.add_argument("--scene", choices=["paper", "robot"], default="paper", help="the kind of scene")
    ss.add_argument("--path", choices=["figure8", "loop", "corridor"],
                    help="measurements along a robot's drive (the localize demo's hall) instead of random scenes")
    ss.add_argument("--pool-file", help="an .npz of the rendered pool: read if it exists, else written")
    ss.add_argument("--quiet", action="store_true", help="no progress bar")
    for name, what in [("drop-bytes-every", "remove 16 bytes from every Nth frame"),
                       ("flip-every", "invert 16 bytes of every Nth frame"),
                       ("cut-every", "send only the first half of every Nth frame"),
                       ("hangup-every", "close the connection after every N frames")]:
        ss.add_argument(f"--{name}", type=_number(0, 10**9, whole=True), default=0, help=f"fault: {what} (0: never)")
