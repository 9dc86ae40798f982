"""Many scenes to disk: deterministic per seed, parallel, resumable, with a manifest.

Scene ``i`` of a run with seed ``S`` draws from ``SeedSequence([S, i])``, so the files do not
depend on the number of workers or on where an interrupted run stopped. Every file is written
to ``NAME.partial`` and renamed when complete; a rerun skips the files that exist.

Two engines: a local process pool (``workers``), or a Dask cluster (``scheduler``: an address,
or ``"local:K"`` for a local K-worker cluster). Dask rather than Ray: it is pure Python, installs
in seconds, and reaches the batch clusters research groups have (SLURM, PBS, ... through
dask-jobqueue) as well as cloud ones. On a cluster the scenes are cut into one shard per worker;
each task writes its shard's files into ``shard_KKK/`` with the shard's own manifest, and the
driver joins the shard manifests into ``manifest.json``.
"""

from __future__ import annotations

import json
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from .._version import __version__
from ..errors import InputError
from .scene import SceneConfig, random_scene, render


def scene_seed(seed: int, index: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1, dtype=np.uint32)[0])


def _is_empty(seed: int, index: int, empty_fraction: float) -> bool:
    return bool(np.random.default_rng([int(seed), int(index), 1]).random() < empty_fraction)


def scene_path(out_dir: Path, index: int, fmt: str) -> Path:
    return out_dir / f"scene_{index:06d}.{fmt}"


def simulate_one(out_dir: str, index: int, seed: int, fmt: str, empty_fraction: float,
                 config: SceneConfig = SceneConfig()) -> dict:
    """Render and write scene ``index``; returns its manifest entry."""
    from ..sensor.pdm_file import write_pdm_file
    from .sigma_delta import clipped_pcm_to_pdm
    from ..sensor.recording import save_recording

    out = Path(out_dir)
    path = scene_path(out, index, fmt)
    s = scene_seed(seed, index)
    scene = random_scene(s, empty=_is_empty(seed, index, empty_fraction), config=config)
    entry = dict(index=index, file=path.name, seed=s, truth=scene.truth)
    if path.exists():
        return entry
    rec = render(scene)  # with the scene's own sensor
    if fmt == "h5":
        save_recording(path, rec)
    else:
        words, clipped = clipped_pcm_to_pdm(rec.signals)
        if clipped:
            rec.provenance["pdm_clipped"] = True
        side = path.with_suffix(".json")
        tmp = side.with_name(side.name + ".partial")
        tmp.write_text(json.dumps(rec.provenance))
        os.replace(tmp, side)
        write_pdm_file(path, words)
    return entry


def simulate_shard(out_dir: str, indices: list, seed: int, fmt: str, empty_fraction: float,
                   config: SceneConfig = SceneConfig()) -> dict:
    """One cluster task: the scenes ``indices`` into ``out_dir`` (a shard folder) with its manifest."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob("*.partial"):
        stale.unlink()
    entries = [simulate_one(out_dir, i, seed, fmt, empty_fraction, config) for i in indices]
    for e in entries:
        e["file"] = f"{out.name}/{e['file']}"
    shard = dict(shard=out.name, scenes=entries)
    tmp = out / "manifest.json.partial"
    tmp.write_text(json.dumps(shard, indent=1))
    os.replace(tmp, out / "manifest.json")
    return shard


def _simulate_on_dask(out: Path, n_scenes, seed, fmt, empty_fraction, config, scheduler, progress) -> dict:
    from dask.distributed import as_completed

    from .._cluster import dask_client

    with dask_client(scheduler) as client:
        n_workers = max(1, len(client.scheduler_info()["workers"]))
        shards = np.array_split(np.arange(n_scenes), n_workers)
        futures = [client.submit(simulate_shard, str(out / f"shard_{k:03d}"), [int(i) for i in idx], seed, fmt,
                                 empty_fraction, config, pure=False) for k, idx in enumerate(shards) if len(idx)]
        entries = {}
        for fut in as_completed(futures):
            for e in fut.result()["scenes"]:
                entries[e["index"]] = e
            if progress:
                print(f"simulate: shard done ({len(entries)}/{n_scenes} scenes)", flush=True)
    return entries


def simulate_dataset(out_dir, *, n_scenes: int, seed: int, workers: int = 1, fmt: str = "h5",
                     empty_fraction: float = 0.3, config: SceneConfig = SceneConfig(), progress: bool = True,
                     scheduler: str | None = None) -> dict:
    """Write ``n_scenes`` scenes to ``out_dir`` and a ``manifest.json``; resumes an interrupted run.

    ``scheduler``: a Dask scheduler address, or ``"local:K"``; None uses ``workers`` local processes.
    """
    if n_scenes < 1:
        raise InputError(f"--scenes must be at least 1, got {n_scenes}", "e.g. --scenes 20")
    if fmt not in ("h5", "bin"):
        raise InputError(f"unknown format {fmt!r}", "use h5 or bin")
    if not 0 <= empty_fraction <= 1:
        raise InputError(f"--empty-fraction must be within [0, 1], got {empty_fraction}", "e.g. --empty-fraction 0.3")
    if workers < 1:
        raise InputError(f"--workers must be at least 1, got {workers}", "e.g. --workers 2 (one per core)")
    from dataclasses import asdict

    from .._runs import RunGuard

    out = Path(out_dir)
    with RunGuard(out, "simulate", dict(seed=int(seed), format=fmt, empty_fraction=float(empty_fraction),
                                        config=asdict(config))):
        return _simulate_into(out, n_scenes, seed, workers, fmt, empty_fraction, config, progress, scheduler)


def _simulate_into(out: Path, n_scenes, seed, workers, fmt, empty_fraction, config, progress, scheduler) -> dict:
    for stale in out.glob("*.partial"):
        stale.unlink()  # leftovers of an interrupted run (this folder is locked: none of another's)
    if scheduler is not None:
        entries = _simulate_on_dask(out, n_scenes, seed, fmt, empty_fraction, config, scheduler, progress)
        return _write_manifest(out, entries, n_scenes, seed, fmt, empty_fraction, config, engine=f"dask {scheduler}")
    todo = [i for i in range(n_scenes) if not scene_path(out, i, fmt).exists()]
    entries = {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_scenes, initial=n_scenes - len(todo), unit="scene", desc="simulate")
    # the existing files' entries are cheap to rebuild (scene drawing only)
    pending = set(todo)
    for i in range(n_scenes):
        if i not in pending:
            s = scene_seed(seed, i)
            entries[i] = dict(index=i, file=scene_path(out, i, fmt).name, seed=s,
                              truth=random_scene(s, empty=_is_empty(seed, i, empty_fraction), config=config).truth)
    if workers == 1:
        for i in todo:
            entries[i] = simulate_one(str(out), i, seed, fmt, empty_fraction, config)
            if bar:
                bar.update()
    else:
        # spawn, not fork: the parent already runs numba's OpenMP threads, which do not survive a fork
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(simulate_one, str(out), i, seed, fmt, empty_fraction, config) for i in todo]
            for fut in futures:
                e = fut.result()
                entries[e["index"]] = e
                if bar:
                    bar.update()
    if bar:
        bar.close()
    return _write_manifest(out, entries, n_scenes, seed, fmt, empty_fraction, config, engine=f"local {workers}")


def _write_manifest(out: Path, entries: dict, n_scenes, seed, fmt, empty_fraction, config, *, engine) -> dict:
    from dataclasses import asdict

    manifest = dict(echomark_version=__version__, seed=seed, n_scenes=n_scenes, format=fmt, engine=engine,
                    empty_fraction=empty_fraction, config=asdict(config), scenes=[entries[i] for i in range(n_scenes)])
    tmp = out / "manifest.json.partial"
    tmp.write_text(json.dumps(manifest, indent=1, default=list))
    os.replace(tmp, out / "manifest.json")
    return manifest
