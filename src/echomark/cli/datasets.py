"""Datasets of labelled cochleograms: ``dataset build`` and ``dataset merge``."""

from __future__ import annotations

import sys

from ._common import _Help, _Parser, _check_scheduler, _number, _output, _scheduler


def cmd_dataset_build(args) -> int:
    from ..dataset import DatasetConfig, build_dataset, load_dataset

    cfg = DatasetConfig.from_file(args.config)
    _output(args, args.out, resumable=True)
    _check_scheduler(args)
    out = build_dataset(cfg, args.out, workers=args.workers, progress=not args.quiet, scheduler=args.scheduler)
    d = load_dataset(out)
    counts = " ".join(f"{n}={int((d['label'] == i).sum())}" for i, n in enumerate(d["class_names"]))
    print(f"wrote {out}: {_rows_summary(d)} from {cfg.n_scenes} scenes; {counts}; splits train/val/test = "
          f"{_split_sizes(d)}")
    return 0


def _rows_summary(d: dict) -> str:
    from ..schema import EMPTY

    n_lm = int((d["label"] != EMPTY).sum())
    return f"{len(d['label'])} cochleograms ({n_lm} landmark, {len(d['label']) - n_lm} empty)"


def _split_sizes(d: dict) -> list:
    return [int((d["split"] == k).sum()) for k in range(3)]


def cmd_dataset_merge(args) -> int:
    from ..dataset import load_dataset, merge_datasets

    _output(args, args.out)
    out = merge_datasets(args.sources, args.out)
    d = load_dataset(out)
    parts = ", ".join(f"{s['file']} {s['rows']}" for s in d["config"]["sources"])
    print(f"wrote {out}: {_rows_summary(d)} from {parts}; splits train/val/test = {_split_sizes(d)}")
    import h5py

    from ..dataset.merge import OPTIONAL_ROW_KEYS

    for key in OPTIONAL_ROW_KEYS:  # a column some sources have is left out of the merge: say so
        having = []
        for path in args.sources:
            with h5py.File(path, "r") as f:
                if key in f:
                    having.append(str(path))
        if having and key not in d:
            print(f"echomark: note: {key} left out: only {', '.join(having)} of the sources have it "
                  f"(a model trained with --context plane-wave needs it in every one)", file=sys.stderr)
    return 0


def add_parsers(command, sub) -> None:
    """Add this module's commands: ``command(name, help, func)`` makes a subparser (``sub``
    for a group of its own)."""
    ds = sub.add_parser("dataset", help="datasets of labelled cochleograms", formatter_class=_Help)
    dsub = ds.add_subparsers(dest="dataset_command", required=True, metavar="SUBCOMMAND", parser_class=_Parser)
    b = dsub.add_parser("build", help="simulate scenes, run the front end, label and store every echo's cochleogram",
                        formatter_class=_Help)
    b.add_argument("--config", required=True,
                   help="a preset (paper: the paper's composition; small: CI-sized; ood: the out-of-distribution "
                        "test set; robot: landmarks as a robot meets them, 3D; paper3d: the paper's set-up through the robot front "
                        "end) or a JSON file with the same keys (see echomark/dataset/presets)")
    b.add_argument("--out", required=True, help="output .h5 (an interrupted build resumes)")
    b.add_argument("--workers", type=_number(1, 256, whole=True), default=1, help="local worker processes")
    b.add_argument("--scheduler", type=_scheduler, help="Dask scheduler address, or local:K for a local cluster of K "
                                                        "workers (one task per chunk; the workers must see the output)")
    b.add_argument("--allow-remote-scheduler", action="store_true",
                   help="use a --scheduler on another machine (Dask runs pickled code: only one you control)")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=cmd_dataset_build)
    mg = dsub.add_parser("merge", help="one dataset from several built with the same front end (rows keep their "
                                       "split; scene numbers offset; the sources recorded)", formatter_class=_Help)
    mg.add_argument("--out", required=True, help="the merged .h5 (must not exist)")
    mg.add_argument("sources", nargs="+", help="two or more datasets from `echomark dataset build` (or merges)")
    mg.set_defaults(func=cmd_dataset_merge)
