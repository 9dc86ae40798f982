"""Running a trained model: one exported run folder (``model.onnx`` + ``config.json``) on
cochleograms, with ONNX Runtime only (torch is for training).

:class:`OnnxModel` is what the detector, ``echomark evaluate`` and ``echomark calibrate`` all use:
it loads and validates the run's config (task, class names, sample rate, decision rule,
temperature, orientation scale), runs the network in batches, and turns logits into the
detector's class probabilities::

    p = softmax((logits + logit_offsets) / temperature)

``logit_offsets`` is the prior correction that undoes class-weighted training and
``temperature`` calibrates the confidence; both are fitted on the validation split
(:mod:`echomark.models.calibrate`). A run without them gets zeros and 1.

>>> from echomark.inference import OnnxModel, bundled_model_dir
>>> clf = OnnxModel(bundled_model_dir() / "classify")
>>> clf.task, clf.class_names[-1], clf.fs_hz
('classify', 'empty', 450000.0)
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from .errors import InputError
from .features.context import CONTEXT_SETS, context_of_rows
from .schema import CLASS_NAMES, COCHLEOGRAM_SHAPE, ORIENTATION_SCALE_DEG, TASKS, check_class_names

#: ONNX Runtime intra-op threads per session
ONNX_THREADS = 1
#: below this many cochleograms per part, splitting a batch across threads costs more than it saves
MIN_SPLIT = 4
_POOL = (None, 0)  # (executor, its number of threads)
_POOL_LOCK = threading.Lock()


#: where the shipped bundles live: beside the run-time code, not in ``models/`` (the torch training code)
BUNDLE_DIR = Path(__file__).parent / "bundles"
#: the model bundles shipped in the package, by name: ``paper`` (trained on the ``paper`` dataset)
#: and ``robot`` (the ``robot`` dataset: landmarks anywhere in view, 3D, equalised)
BUNDLES = {"paper": "paper", "robot": "robot"}
#: the bundle a plain ``Detector()`` loads: the robot models (landmarks anywhere in view, 3D);
#: they meet the paper's test-split figures too (README)
DEFAULT_BUNDLE = "robot"


def bundled_model_dir(name: str = DEFAULT_BUNDLE) -> Path:
    """A model bundle shipped in the package (``classify/`` + ``orient/``), by name (:data:`BUNDLES`)."""
    if name not in BUNDLES:
        raise InputError(f"no bundled models named {name!r}", f"use one of {', '.join(BUNDLES)}, or a folder")
    return BUNDLE_DIR / BUNDLES[name]


def _pool(workers: int):
    """The threads that run the extra batches (shared by every model, grown on demand)."""
    global _POOL
    with _POOL_LOCK:
        pool, size = _POOL
        if pool is None or size < workers:
            from concurrent.futures import ThreadPoolExecutor

            # the old pool is dropped, not shut down: a thread may still be about to submit to it
            # (its idle threads exit once it is garbage-collected)
            pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="echomark-cnn")
            _POOL = (pool, workers)
        return pool


def softmax(z: np.ndarray) -> np.ndarray:
    """Row-wise softmax of (N, K) logits, in float64."""
    z = np.asarray(z, dtype=np.float64)
    z = z - z.max(axis=1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=1, keepdims=True)


def logit_offsets(config: dict, n_classes: int) -> np.ndarray:
    """The offsets a run's config asks for (zeros when it has none), validated (ValueError)."""
    raw = config.get("logit_offsets")
    try:
        off = np.zeros(n_classes) if raw is None else np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        off = np.array([np.nan])
    if off.shape != (n_classes,) or not np.all(np.isfinite(off)):
        raise InputError(f"logit_offsets in config.json must be {n_classes} finite numbers, got {raw!r}",
                         "rerun `echomark calibrate` to refit them")
    return off


def _read_config(run: Path) -> dict:
    from ._json import read_json

    cfg_path = run / "config.json"
    if not cfg_path.is_file():
        raise InputError("cannot read config.json (the folder has none)", "give a folder written by `echomark train`",
                         str(cfg_path))
    cfg = read_json(cfg_path, fix="restore the file written by `echomark train`")
    if not isinstance(cfg, dict):
        raise InputError(f"config.json holds a {type(cfg).__name__}, not an object",
                         "restore the file written by `echomark train`", str(cfg_path))
    return cfg


def _n_logits(session) -> int | None:
    """The number of class outputs (the last dimension of ``logits``) a session declares, if fixed."""
    for o in session.get_outputs():
        if o.name == "logits" and o.shape and isinstance(o.shape[-1], int):
            return int(o.shape[-1])
    return None


class OnnxModel:
    """One exported run: its ONNX Runtime session and validated config.

    Parameters
    ----------
    run_dir : path
        A folder written by ``echomark train`` (``model.onnx`` and ``config.json``).
    threads : int, default 1
        ONNX Runtime intra-op threads.
    parallel : int, default 1
        Split a batch into up to this many parts run at once on a shared thread pool (ONNX
        Runtime releases the GIL); at least :data:`MIN_SPLIT` cochleograms per part.

    Attributes
    ----------
    task : "classify", "orient" or "multitask"
    config : dict
    class_names : tuple of str (classifiers)
    offsets : (n_classes,) float64 logit offsets (classifiers), else None
    temperature : float
    orientation_scale_deg : float
    orientation_target : "signed" or "unsigned" (models with an orientation output), else None
    fs_hz : float
        The sample rate of the cochleograms the model was trained on.
    context : tuple of str, or None
        The context features the model takes beside each cochleogram
        (one of :data:`echomark.features.context.CONTEXT_SETS`), None for a cochleogram-only model.
    """

    def __init__(self, run_dir, *, threads: int = ONNX_THREADS, parallel: int = 1):
        import onnxruntime as ort

        run = Path(run_dir)
        onnx_path, cfg_path = run / "model.onnx", run / "config.json"
        if not run.is_dir() or not onnx_path.is_file() or not cfg_path.is_file():
            raise InputError("a model folder needs model.onnx and config.json",
                             "give a folder written by `echomark train`, or a bundle with classify/ and orient/",
                             str(run))
        self.path = run
        self.config = cfg = _read_config(run)
        src = str(cfg_path)
        self.task = cfg.get("task")
        if self.task not in TASKS:
            raise InputError(f"unknown task {self.task!r} in config.json", f"task must be one of {', '.join(TASKS)}",
                             src)
        self.class_names = None
        self.offsets = None
        if self.task != "orient":
            self.class_names = check_class_names(cfg.get("class_names", list(CLASS_NAMES)), source=src)
        t = cfg.get("temperature", 1.0)
        # a temperature far below fitting's 0.5 bound makes every confidence 1, far above it 1/K
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not 0.05 <= t <= 100:
            raise InputError(f"temperature {t!r} in config.json is not a number within 0.05..100",
                             "rerun `echomark calibrate`, or set it to 1.0 (uncalibrated confidence)", src)
        self.temperature = float(t)
        scale = cfg.get("orientation_scale_deg", ORIENTATION_SCALE_DEG)
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not 0 < scale <= 180:
            raise InputError(f"orientation_scale_deg {scale!r} in config.json is not within (0, 180]",
                             "restore the value written by `echomark train` (60)", src)
        self.orientation_scale_deg = float(scale)
        self.orientation_target = None
        if self.task != "classify":
            self.orientation_target = cfg.get("orientation_target", "signed")
            if self.orientation_target not in ("signed", "unsigned"):
                raise InputError(f"orientation_target {self.orientation_target!r} in config.json is unknown",
                                 "use 'signed' or 'unsigned'", src)
        fs = cfg.get("fs_hz", 450e3)
        if isinstance(fs, bool) or not isinstance(fs, (int, float)) or not 1e3 <= fs <= 1e8:
            raise InputError(f"fs_hz {fs!r} in config.json is not a sample rate in Hz",
                             "restore the value written by `echomark train` (450000)", src)
        self.fs_hz = float(fs)
        ctx = cfg.get("context")
        if ctx is not None and (not isinstance(ctx, list) or tuple(ctx) not in CONTEXT_SETS.values()):
            raise InputError(f"context {ctx!r} in config.json is not one of this version's sets of context features",
                             f"use a model trained with one of {[list(v) for v in CONTEXT_SETS.values()]}, or retrain "
                             "it with this version", src)
        self.context = None if ctx is None else tuple(ctx)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
        # no busy-waiting between runs: the numba stages of the next measurement need the cores
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self.session = ort.InferenceSession(str(onnx_path), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types for a bad file
            raise InputError(f"model.onnx cannot be loaded ({str(exc).splitlines()[0][:200]})",
                             "re-export it with `echomark train` (it resumes and exports)", str(onnx_path)) from None
        self.outputs = [o.name for o in self.session.get_outputs()]
        inputs = [i.name for i in self.session.get_inputs()]
        if inputs != (["cochleogram", "context"] if self.context else ["cochleogram"]):
            raise InputError(f"model.onnx takes inputs {inputs}, its config.json says context = {ctx!r}",
                             "the config.json and model.onnx are from different runs", str(run))
        expected = {"classify": {"logits"}, "orient": {"orientation"}, "multitask": {"logits", "orientation"}}[self.task]
        if set(self.outputs) != expected:
            raise InputError(f"model.onnx has outputs {self.outputs}, a {self.task} model has {sorted(expected)}",
                             "the config.json and model.onnx are from different runs", str(run))
        if self.task != "orient":
            # the config's class list must match the network it describes: a mismatch is the
            # config's fault (edited, or copied from another run), whatever dataset it meets later
            n_out = _n_logits(self.session)
            if n_out is not None and n_out != len(self.class_names):
                raise InputError(f"config.json names {len(self.class_names)} classes but model.onnx has {n_out} "
                                 "class outputs", "restore the class_names written by `echomark train` with this "
                                 "model.onnx (or retrain)", src)
            try:
                self.offsets = logit_offsets(cfg, len(self.class_names))
            except ValueError as exc:
                raise InputError(str(exc), "retrain, or rerun `echomark calibrate`", src) from None
        self.parallel = max(1, int(parallel))

    def _feeds(self, cochleograms, context) -> dict:
        x = np.ascontiguousarray(cochleograms, dtype=np.float32)
        if x.ndim != 3 or x.shape[1:] != COCHLEOGRAM_SHAPE:
            raise InputError(f"cochleograms must have shape (N, {COCHLEOGRAM_SHAPE[0]}, {COCHLEOGRAM_SHAPE[1]}), got {x.shape}",
                             "make them with FrontEndResult.cochleograms")
        if self.context is None:
            if context is not None:
                raise InputError("this model takes cochleograms alone, no context",
                                 "leave context out (or use a model trained with --context)", str(self.path))
            return {"cochleogram": x}
        if context is None:
            raise InputError("this model takes each echo's context (direction, range, SNR) too",
                             "pass context=echomark.features.context_of_echoes(echoes, model.context)", str(self.path))
        c = np.ascontiguousarray(context, dtype=np.float32)
        if c.shape != (len(x), len(self.context)):
            raise InputError(f"context must have shape ({len(x)}, {len(self.context)}), got {c.shape}",
                             "one row of echomark.features.echo_context per cochleogram", str(self.path))
        return {"cochleogram": x, "context": c}

    def run(self, cochleograms: np.ndarray, context: np.ndarray | None = None) -> dict:
        """The raw outputs (``logits`` (N, K), ``orientation`` (N,) in units of the scale) of one
        batch; ``context`` (N, len(:attr:`context`)) for a context model."""
        feeds = self._feeds(cochleograms, context)
        n = len(feeds["cochleogram"])
        parts = min(self.parallel, n // MIN_SPLIT)
        if parts < 2:
            return dict(zip(self.outputs, self.session.run(None, feeds)))
        cuts = np.array_split(np.arange(n), parts)
        chunks = [{k: v[c[0]:c[-1] + 1] for k, v in feeds.items()} for c in cuts]
        pool = _pool(parts - 1)
        futures = [pool.submit(self.session.run, None, c) for c in chunks[1:]]
        results = [self.session.run(None, chunks[0])] + [f.result() for f in futures]
        return {name: np.concatenate([r[k] for r in results]) for k, name in enumerate(self.outputs)}

    __call__ = run

    def predict(self, cochleograms: np.ndarray, *, context: np.ndarray | None = None, batch: int = 512) -> dict:
        """Outputs of any number of cochleograms, in batches: ``logits`` (N, K) and/or
        ``orientation_deg`` (N,) (the regression times the orientation scale)."""
        x = np.ascontiguousarray(cochleograms, dtype=np.float32)
        outs: dict[str, list] = {n: [] for n in self.outputs}
        for b in range(0, max(len(x), 1), batch):
            for n, v in self.run(x[b:b + batch], None if context is None else context[b:b + batch]).items():
                outs[n].append(v)
        res = {n: np.concatenate(v) for n, v in outs.items()}
        if "orientation" in res:
            res["orientation_deg"] = res.pop("orientation").astype(np.float64) * self.orientation_scale_deg
        return res

    def predict_rows(self, data: dict, *, batch: int = 512) -> dict:
        """:meth:`predict` over a dataset's rows (:func:`echomark.dataset.load_dataset`): their
        cochleograms, and for a context model their context from the rows' range, direction and SNR."""
        return self.predict(data["cochleograms"], context=None if self.context is None else context_of_rows(data, self.context),
                            batch=batch)

    def probabilities(self, logits: np.ndarray, *, calibrated: bool = True) -> np.ndarray:
        """Class probabilities under the run's decision rule (offsets), temperature-scaled unless
        ``calibrated=False``."""
        if self.offsets is None:
            raise InputError(f"a {self.task} model has no class probabilities", "use a classify or multitask run",
                             str(self.path))
        z = np.asarray(logits, dtype=np.float64) + self.offsets
        return softmax(z / (self.temperature if calibrated else 1.0))
