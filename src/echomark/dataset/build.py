"""Build a dataset: simulate scenes, run the front end, label every echo candidate, store cochleograms.

Labelling rule: a candidate is the landmark (its class) when it lies within ``label_range_m``
(default 0.10 m: the echo forms inside the bowl and on the plate, up to ~4 cm behind the rim
plane the truth refers to) and ``label_angle_deg`` (default 5 deg, the front end's accuracy plus
the main-lobe width) of the true landmark position; only the strongest such candidate takes the
label, any other is "empty" (a side lobe or the mount). Every other candidate is "empty".

Composition: all landmark candidates are kept; "empty" candidates are subsampled per scene to
``empty_per_scene`` (strongest first is not used: a random subset, seeded per scene) so that the
default config gives the paper's ratio (about 10k reflector and 47k empty cochleograms).

Splits: 64 / 16 / 20 % by scene (no scene in two splits), stratified by the scene's class.

HDF5 layout (``format = "echomark-dataset"``): ``cochleograms`` (N, 40, 106) float32, and per row
``label`` (int8, 0..9 = class index, 10 = empty), ``orientation_deg`` (NaN for empty),
``range_m``, ``azimuth_deg``, ``elevation_deg``, ``snr_db``, ``scene`` (int32), ``split``
(0 train, 1 validation, 2 test), ``temperature_c``, ``humidity_pct``, and with refined
directions ``plane_wave_fraction`` (:class:`echomark.dsp.peaks.Echo`); attributes ``config``
(JSON), ``class_names`` and ``echomark_version``. Scenes are processed in chunks written to
``OUT.parts/`` (atomic renames), so an interrupted build resumes; the final file is assembled
when all chunks exist.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import warnings
import zipfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .._version import __version__, code_version
from ..dsp.grids import same_place
from ..errors import InputError
from ..frontend import CORE_KEYS, FrontEndSpec
from ..schema import CLASS_NAMES, EMPTY, LABEL_ANGLE_DEG, LABEL_RANGE_M
from ..sensor._hdf5 import check_self_contained
from ..sensor.call import AIR_TEMPERATURE_C
from ..simulate.batch import _is_empty, scene_seed
from ..simulate.scene import SceneConfig, random_scene, render, truth_landmarks
#: bundled configs: the paper's composition, a CI-sized set, and the out-of-distribution test set
#: (larger, deader rooms, 3.0-3.6 m, off-axis bearings, hot humid air, more clutter: all outside ``paper``)
#: and ``robot``: landmarks as a robot meets them (``echomark.simulate.scene.ROBOT_SCENE``), 3D;
#: ``paper3d``: the paper's set-up through the robot front end, merged into the robot
#: models' training data (``echomark dataset merge``) so that they see dishes head-on at the sensor's height
PRESETS = ("paper", "small", "ood", "robot", "paper3d")
#: the code this process runs, asked when it was loaded (a checkout edited during a long build
#: must not be recorded as what made its chunks)
LOADED_CODE_VERSION = code_version()


def _finite(v) -> bool:
    """A real number, not NaN or infinite; False for a JSON integer too large for a float (whose
    ``math.isfinite`` raises ``OverflowError``)."""
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def _show(v) -> str:
    """``repr(v)``, cut short: a config value in an error message (a 400-digit number stays readable)."""
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


#: bounds of the numeric scene overrides, each value (or both ends of a range): ``(low, high,
#: whole)``. Counts are drawn with ``Generator.integers(low, high)``: ``high`` is exclusive and
#: must exceed ``low``. Keys not named here are checked by :class:`SceneConfig` itself.
SCENE_BOUNDS = {
    "room_x_m": (1.0, 100.0, False), "room_y_m": (1.0, 100.0, False), "room_z_m": (1.0, 30.0, False),
    "wall_reflection": (0.0, 1.0, False), "sensor_height_m": (0.0, 30.0, False), "range_m": (0.0, 50.0, False),
    "orientation_deg": (-180.0, 180.0, False), "bearing_deg": (-90.0, 90.0, False),
    "elevation_deg": (-90.0, 90.0, False), "temperature_c": (*AIR_TEMPERATURE_C, False),
    "humidity_pct": (0.0, 100.0, False), "source_level_db": (0.0, 200.0, False), "tolerance_mm": (0.0, 10.0, False),
    "n_legs": (0, 10000, True), "n_boxes": (0, 10000, True), "n_points": (0, 10000, True),
    "n_wall_points": (0, 10000, True), "classes_mm": (0.0, 1000.0, False), "n_landmarks": (1, 8, True),
    "cluster_fraction": (0.0, 1.0, False), "pole_fraction": (0.0, 1.0, False), "wall_fraction": (0.0, 1.0, False),
    "sensor_pitch_deg": (-45.0, 45.0, False), "sensor_roll_deg": (-45.0, 45.0, False),
    "tilt_deg": (-45.0, 45.0, False), "noise_excess_db": (-20.0, 60.0, False),
    "direct_path_gain": (0.0, 10.0, False), "gain_mismatch_db": (0.0, 20.0, False),
    "delay_mismatch_us": (0.0, 100.0, False), "emitter_slope_db": (-40.0, 40.0, False),
}
#: the counts drawn with ``integers(low, high)`` (high exclusive)
_DRAWN_COUNTS = ("n_legs", "n_boxes", "n_points", "n_wall_points")


def _check_scene_value(k: str, v, default) -> None:
    """A scene override within :data:`SCENE_BOUNDS` (InputError naming ``scene.k``)."""
    if k not in SCENE_BOUNDS:
        return
    lo, hi, whole = SCENE_BOUNDS[k]
    vals = list(v) if isinstance(v, (list, tuple)) else [v]
    kind = "whole numbers" if whole else "numbers"
    eg = json.dumps(list(default)) if isinstance(default, tuple) else json.dumps(default)
    for x in vals:
        if not lo <= x <= hi or (whole and not float(x).is_integer()):
            raise InputError(f"scene.{k} must hold {kind} within {lo:g}..{hi:g}, got {_show(v)}",
                             f"e.g. \"{k}\": {eg}")
    if k in _DRAWN_COUNTS and not vals[0] < vals[1]:
        raise InputError(f"scene.{k} is a range [low, high) of counts with low < high (high exclusive), got {_show(v)}",
                         f"e.g. \"{k}\": {eg} (0 to {default[1] - 1} {k[2:].replace('_', ' ')})")


def _named_scene(raw: dict) -> dict:
    """``"scene": "ROBOT_SCENE"`` (as the robot preset says, and a copy of it with another seed)
    resolved to :data:`echomark.simulate.scene.ROBOT_SCENE`: one definition of the robot's scenes,
    in the simulator."""
    if isinstance(raw, dict) and raw.get("scene") == "ROBOT_SCENE":
        from ..simulate.scene import ROBOT_SCENE

        raw = dict(raw, scene=json.loads(json.dumps(ROBOT_SCENE)))
    return raw


@dataclass(frozen=True)
class DatasetConfig:
    """What to simulate and how to label it (JSON-serialisable)."""

    n_scenes: int = 12000
    seed: int = 1
    empty_fraction: float = 0.15
    empty_per_scene: int = 3
    label_range_m: float = LABEL_RANGE_M
    label_angle_deg: float = LABEL_ANGLE_DEG
    splits: tuple = (0.64, 0.16, 0.20)
    grid: str = "2d:181"
    scene: dict = field(default_factory=dict)  # SceneConfig overrides
    chunk: int = 50
    #: divide the sensor's directivity out of every steered echo (FrontEnd ``equaliser``); a model
    #: trained on such data is run the same way by the Detector
    equaliser: bool = False
    #: leave out the candidates at a landmark's floor ghost (within ``GHOST_TOLERANCE``): they are
    #: the dish heard by way of the floor, neither "empty" nor its direct echo (the detector flags
    #: them by geometry, :func:`echomark.detect.floor_ghosts`)
    drop_floor_ghosts: bool = False
    #: refine every candidate's direction (FrontEnd ``refine=RefineConfig()``), as the detector then does
    refine: bool = False
    #: also propose the echoes hidden by stronger ones (FrontEnd ``clean=CleanConfig()``), as the detector then does
    clean: bool = False
    #: also propose the echoes heard once the strongest are subtracted from the channels (FrontEnd
    #: ``separate=SeparateConfig()``), as the detector then does
    separate: bool = False

    def __post_init__(self):
        def whole(name, lo, hi):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= hi:
                raise InputError(f"{name} must be a whole number within {lo}..{hi}, got {_show(v)}",
                                 f"set \"{name}\" in the config to e.g. {getattr(DatasetConfig, name)}")

        def number(name, lo, hi, *, open_lo=False):
            v = getattr(self, name)
            ok = _finite(v) and (lo < v if open_lo else lo <= v) and v <= hi
            if not ok:
                raise InputError(f"{name} must be a number within {lo:g}{' (exclusive)' if open_lo else ''}..{hi:g}, "
                                 f"got {_show(v)}", f"set \"{name}\" in the config to e.g. {getattr(DatasetConfig, name)}")

        whole("n_scenes", 1, 10**7)
        whole("seed", 0, 2**32 - 1)
        whole("empty_per_scene", 0, 1000)
        whole("chunk", 1, 100000)
        number("empty_fraction", 0.0, 1.0)
        number("label_range_m", 0.0, 1.0, open_lo=True)
        number("label_angle_deg", 0.0, 45.0, open_lo=True)
        sp = self.splits
        if not isinstance(sp, (tuple, list)) or len(sp) != 3 or not all(
                _finite(v) and v >= 0 for v in sp) \
                or abs(sum(sp) - 1) > 1e-9:
            raise InputError(f"splits must be three non-negative fractions summing to 1, got {_show(sp)}",
                             "e.g. \"splits\": [0.64, 0.16, 0.2] (train, validation, test)")
        object.__setattr__(self, "splits", tuple(float(v) for v in sp))
        self.front_end  # noqa: B018 (the recipe's keys checked by the recipe)
        if not isinstance(self.drop_floor_ghosts, bool):
            raise InputError(f"drop_floor_ghosts must be true or false, got {self.drop_floor_ghosts!r}",
                             "e.g. \"drop_floor_ghosts\": true")
        if not isinstance(self.scene, dict):
            raise InputError(f"scene must be an object of SceneConfig fields or \"ROBOT_SCENE\", got {self.scene!r}",
                             "e.g. \"scene\": {\"classes_mm\": [10, 15]}, or \"scene\": \"ROBOT_SCENE\" (the robot preset's)")
        self.scene_config()  # every scene override checked now, not in a worker

    @property
    def front_end(self) -> FrontEndSpec:
        """The front end this dataset is made with (and its models are run with)."""
        return FrontEndSpec(**{k: getattr(self, k) for k in CORE_KEYS})

    @classmethod
    def from_file(cls, path) -> "DatasetConfig":
        """A JSON config file, or a preset name: ``paper`` (the paper's composition), ``small`` (CI) or ``ood``."""
        if str(path) in PRESETS:
            from importlib import resources

            raw = _named_scene(json.loads(resources.files("echomark.dataset.presets").joinpath(f"{path}.json").read_text()))
            raw["splits"] = tuple(raw.get("splits", (0.64, 0.16, 0.20)))
            return cls(**raw)
        path = Path(path)
        try:
            raw = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)[:120]
            raise InputError(f"cannot read dataset config ({why})",
                             f"give a JSON object, a preset ({', '.join(PRESETS)}) or an existing file", str(path)) from None
        if not isinstance(raw, dict):
            raise InputError(f"the config is a JSON {type(raw).__name__}, not an object",
                             "write {\"n_scenes\": ..., ...} (see echomark/dataset/presets)", str(path))
        unknown = set(raw) - set(cls.__dataclass_fields__)
        if unknown:
            raise InputError(f"unknown config keys {sorted(unknown)}",
                             f"the keys are {', '.join(cls.__dataclass_fields__)}", str(path))
        try:
            return cls(**_named_scene(raw))
        except InputError as exc:
            raise InputError(exc.problem, exc.fix, str(path)) from None

    def scene_config(self) -> SceneConfig:
        """The scene overrides as a :class:`SceneConfig` (InputError naming a bad key)."""
        fields = SceneConfig.__dataclass_fields__
        unknown = sorted(set(self.scene) - set(fields))
        if unknown:
            raise InputError(f"unknown scene keys {unknown}", f"the scene keys are {', '.join(fields)}")
        kw = {}
        for k, v in self.scene.items():
            default = getattr(SceneConfig, k, None)
            if isinstance(default, bool):
                if not isinstance(v, bool):
                    raise InputError(f"scene.{k} must be true or false, got {_show(v)}", f"e.g. \"{k}\": {str(default).lower()}")
                kw[k] = v
            elif isinstance(default, tuple):
                ok = isinstance(v, (list, tuple)) and all(_finite(x) for x in v)
                if not ok or (len(default) == 2 and len(v) != 2) or not v:
                    raise InputError(f"scene.{k} must be a list of numbers like {list(default)}, got {_show(v)}",
                                     f"e.g. \"{k}\": {json.dumps(list(default))}")
                if len(default) == 2 and v[0] > v[1]:
                    raise InputError(f"scene.{k} is a range [low, high], got {_show(v)}", f"e.g. {json.dumps(list(default))}")
                _check_scene_value(k, v, default)
                kw[k] = tuple(v)
            else:
                if not _finite(v):
                    raise InputError(f"scene.{k} must be a number, got {_show(v)}", f"e.g. \"{k}\": {default}")
                _check_scene_value(k, v, default)
                kw[k] = v
        try:
            return SceneConfig(**kw)
        except (TypeError, ValueError) as exc:
            if isinstance(exc, InputError):
                raise
            raise InputError(f"the scene overrides are not valid ({exc})", "see echomark.simulate.SceneConfig") from None


def match_landmarks(echoes, truth: dict, *, range_m: float, angle_deg: float) -> np.ndarray:
    """For each echo, the index of the landmark (in :func:`truth_landmarks` order) it is, else -1:
    each landmark is the strongest candidate within the tolerance of it not already taken."""
    which = np.full(len(echoes), -1, np.int64)
    for j, t in enumerate(truth_landmarks(truth)):
        for i, e in enumerate(echoes):  # strongest first
            if which[i] < 0 and same_place(e, t, range_m=range_m, angle_deg=angle_deg):
                which[i] = j
                break
    return which


#: a candidate this close (range, angle) to where a landmark's floor image appears is its ghost
GHOST_TOLERANCE = (0.15, 8.0)


def floor_ghost_places(t: dict) -> list[dict]:
    """Where one landmark's truth (:func:`~echomark.simulate.scene.landmark_truth`) puts its echoes
    by way of the floor: one bounce from the image and from the dish itself (same range), two
    bounces from the image (older truths lack that one)."""
    if "ghost_range_m" not in t:
        return []
    image = dict(azimuth_deg=t["ghost_azimuth_deg"], elevation_deg=t["ghost_elevation_deg"])
    out = [dict(range_m=t["ghost_range_m"], **image),
           dict(range_m=t["ghost_range_m"], azimuth_deg=t["azimuth_deg"], elevation_deg=t["elevation_deg"])]
    if "image_range_m" in t:
        out.append(dict(range_m=t["image_range_m"], **image))
    return out


def at_floor_ghost(echo, truth: dict) -> bool:
    """Whether an echo lies where one of the scene's landmarks is heard by way of the floor
    (:func:`floor_ghost_places`): such an echo is the dish, at the wrong place, so it is neither a
    landmark row nor an empty one."""
    return any(same_place(echo, place, range_m=GHOST_TOLERANCE[0], angle_deg=GHOST_TOLERANCE[1])
               for t in truth_landmarks(truth) for place in floor_ghost_places(t))


def label_echoes(echoes, truth: dict, *, range_m: float, angle_deg: float) -> np.ndarray:
    """Label per echo: the class index for the one candidate that is each landmark, else EMPTY."""
    return _labels(match_landmarks(echoes, truth, range_m=range_m, angle_deg=angle_deg), truth_landmarks(truth))


def _labels(which: np.ndarray, truths: list[dict]) -> np.ndarray:
    """Per echo, its landmark's class index (``which`` from :func:`match_landmarks`), else EMPTY."""
    return np.array([truths[j]["class_index"] if j >= 0 else EMPTY for j in which], np.int8)


def scene_splits(cfg: DatasetConfig, scenes: np.ndarray, classes: np.ndarray) -> dict:
    """Split by scene, stratified by the scene's class: per class a seeded permutation of its scenes
    is cut at the split fractions. Returns {scene: 0 train | 1 validation | 2 test}."""
    uniq, first = np.unique(scenes, return_index=True)
    cls = classes[first]
    out = {}
    for c in np.unique(cls):
        members = uniq[cls == c]
        perm = np.random.default_rng([cfg.seed, int(c) + 100, 2]).permutation(members)
        n = len(perm)
        n_train = int(round(cfg.splits[0] * n))
        n_val = int(round((cfg.splits[0] + cfg.splits[1]) * n)) - n_train
        for k, s in enumerate(perm):
            out[int(s)] = 0 if k < n_train else (1 if k < n_train + n_val else 2)
    return out


def _process_chunk(cfg_dict: dict, indices: list, path: str) -> str:
    cfg = DatasetConfig(**{**cfg_dict, "splits": tuple(cfg_dict["splits"])})
    scfg = cfg.scene_config()
    # each scene in its own air, as the detector processes it
    fe = cfg.front_end.build()
    rows = dict(cochleograms=[], label=[], orientation_deg=[], range_m=[], azimuth_deg=[], elevation_deg=[],
                snr_db=[], plane_wave_fraction=[], separated=[], scene=[], temperature_c=[], humidity_pct=[],
                class_of_scene=[])
    missed, n_landmarks, n_ghosts = [], 0, 0
    for i in indices:
        s = scene_seed(cfg.seed, i)
        scene = random_scene(s, empty=_is_empty(cfg.seed, i, cfg.empty_fraction), config=scfg)
        res = fe.process(render(scene))
        echoes = res.echoes
        which = match_landmarks(echoes, scene.truth, range_m=cfg.label_range_m, angle_deg=cfg.label_angle_deg)
        truths = truth_landmarks(scene.truth)
        labels = _labels(which, truths)
        keep = list(np.flatnonzero(labels != EMPTY))
        empties = np.flatnonzero(labels == EMPTY)
        if cfg.drop_floor_ghosts:
            ghosts = [j for j in empties if at_floor_ghost(echoes[j], scene.truth)]
            n_ghosts += len(ghosts)
            empties = np.setdiff1d(empties, ghosts)
        rng = np.random.default_rng([cfg.seed, i, 3])
        keep += sorted(rng.permutation(empties)[: cfg.empty_per_scene].tolist())
        # echoes too close to the record's ends for a cochleogram window are dropped (counted)
        ok = [j for j in keep if res.can_window(echoes[j].range_m)]
        n_landmarks += len(truths)
        n_missed = len(truths) - len({int(which[j]) for j in ok if which[j] >= 0})
        missed += [i] * n_missed  # landmarks with no (windowable) candidate at them
        if not ok:
            continue
        cochs = res.cochleograms([echoes[j] for j in ok])
        for c, j in zip(cochs, ok):
            e = echoes[j]
            rows["cochleograms"].append(c)
            rows["label"].append(labels[j])
            rows["orientation_deg"].append(truths[which[j]]["orientation_deg"] if which[j] >= 0 else np.nan)
            rows["range_m"].append(e.range_m)
            rows["azimuth_deg"].append(e.azimuth_deg)
            rows["elevation_deg"].append(e.elevation_deg)
            rows["snr_db"].append(e.snr_db)
            rows["plane_wave_fraction"].append(np.nan if e.plane_wave_fraction is None else e.plane_wave_fraction)
            rows["separated"].append(e.separated)
            rows["scene"].append(i)
            rows["temperature_c"].append(scene.temperature_c)
            rows["humidity_pct"].append(scene.humidity_pct)
            rows["class_of_scene"].append(scene.truth["class_index"])
    out = Path(path)
    tmp = out.with_name(out.name + ".partial.npz")
    arrays = {k: np.asarray(v, dtype=np.float32 if k not in ("label", "scene", "class_of_scene", "separated") else np.int32)
              for k, v in rows.items()}
    if not rows["cochleograms"]:
        arrays["cochleograms"] = np.zeros((0, 40, 106), np.float32)
    arrays["missed_scenes"] = np.asarray(missed, np.int32)
    arrays["n_landmarks"] = np.asarray([n_landmarks], np.int64)
    arrays["n_ghosts_dropped"] = np.asarray([n_ghosts], np.int64)
    arrays["code_version"] = np.array(LOADED_CODE_VERSION)  # per chunk: a resumed build may mix code versions
    np.savez(tmp, **arrays)
    os.replace(tmp, out)
    return str(out)


def build_dataset(config: DatasetConfig, out, *, workers: int = 1, progress: bool = True,
                  scheduler: str | None = None) -> Path:
    """Build (or resume building) the dataset file ``out`` (HDF5).

    Chunks go to ``OUT.parts/`` (fingerprinted and locked: a resume with another config, or a
    second build into the same place, is refused), removed once ``out`` is complete. An existing
    ``out`` built with the same config is returned as it is.

    ``scheduler``: a Dask scheduler address, or ``"local:K"`` for a local cluster of K worker
    processes; each chunk is one task (its workers must see ``OUT.parts/``, e.g. a shared
    filesystem). None uses ``workers`` local processes. The dataset is the same either way: the
    same rows, labels and splits. The cochleograms match to ~1e-3, not bitwise: numba's fastmath
    kernels, compiled in one process and loaded from the cache in another, differ in the last bits.
    """
    import h5py

    from .._runs import RunGuard

    out = Path(out)
    cfg_dict = {**asdict(config), **config.front_end.to_dict()}
    if out.exists():  # built before: the same config is done, another is refused
        try:
            with h5py.File(out, "r") as f:
                made = json.loads(f.attrs["config"])
        except (OSError, KeyError, ValueError):
            raise InputError("the output exists and is not an echomark dataset", "give another --out, or delete it",
                             str(out)) from None
        wanted = json.loads(json.dumps(cfg_dict, default=list))  # as the file stores it
        rest = lambda d: {k: v for k, v in d.items() if k not in FrontEndSpec.__dataclass_fields__}  # noqa: E731
        # a labelling switch added since was off in a file that does not name it (the recipe reads its own so)
        made_rest, wanted_rest = {"drop_floor_ghosts": False, **rest(made)}, rest(wanted)
        diff = sorted(set(FrontEndSpec.from_dict(made, source=str(out)).differences(config.front_end))
                      | {k for k in set(made_rest) | set(wanted_rest) if made_rest.get(k) != wanted_rest.get(k)})
        if diff:
            raise InputError(f"the output holds a dataset built with another config (differs in {diff})",
                             "give another --out, or the same config", str(out))
        return out
    parts = out.with_name(out.name + ".parts")
    with RunGuard(parts, "dataset build", cfg_dict, label=str(out)):
        _build_parts(config, cfg_dict, out, parts, workers=workers, progress=progress, scheduler=scheduler)
    shutil.rmtree(parts, ignore_errors=True)  # the dataset is complete: its chunks are no longer needed
    return out


#: what the assembly needs from every chunk file (written by :func:`_process_chunk`; the counts
#: added since are optional)
CHUNK_KEYS = ("cochleograms", "label", "scene", "class_of_scene")


def _damaged_chunk(path: Path) -> str | None:
    """Why a chunk file cannot be used (not a zip, a member whose CRC fails, a key missing), else None.
    Reads the whole file: a chunk is a few MB, and it is read again when the dataset is assembled."""
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()  # every member's CRC
            if bad is not None:
                return f"{bad} fails its checksum"
            names = {n[:-4] for n in z.namelist() if n.endswith(".npy")}
    except (OSError, zipfile.BadZipFile, EOFError, ValueError) as exc:
        return f"{type(exc).__name__}: {str(exc)[:100]}"
    missing = [k for k in CHUNK_KEYS if k not in names]
    return f"no {', '.join(missing)}" if missing else None


def _build_parts(config: DatasetConfig, cfg_dict: dict, out: Path, parts: Path, *, workers: int, progress: bool,
                 scheduler: str | None = None):
    import h5py

    for stale in parts.glob("*.partial.npz"):
        stale.unlink()
    chunks = [list(range(a, min(a + config.chunk, config.n_scenes))) for a in range(0, config.n_scenes, config.chunk)]
    paths = [parts / f"chunk_{k:05d}.npz" for k in range(len(chunks))]
    for p in paths:  # a chunk damaged since it was written (disk, copy, hand) is rebuilt, not trusted
        why = _damaged_chunk(p) if p.exists() else None
        if why:
            warnings.warn(f"{p}: damaged chunk ({why}): rebuilding it", stacklevel=2)
            p.unlink()
    todo = [(c, p) for c, p in zip(chunks, paths) if not p.exists()]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(chunks), initial=len(chunks) - len(todo), unit="chunk", desc="dataset")
    if scheduler is not None:
        _chunks_on_dask(scheduler, cfg_dict, todo, bar)
    elif workers == 1:
        for c, p in todo:
            _process_chunk(cfg_dict, c, str(p))
            if bar:
                bar.update()
    else:
        import multiprocessing

        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            for fut in [pool.submit(_process_chunk, cfg_dict, c, str(p)) for c, p in todo]:
                fut.result()
                if bar:
                    bar.update()
    if bar:
        bar.close()
    data, versions = {}, set()
    for p in paths:
        try:
            with np.load(p, allow_pickle=False) as z:
                for k in z.files:
                    if k == "code_version":
                        versions.add(str(z[k]))
                    else:
                        data.setdefault(k, []).append(z[k])
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:  # damaged after it was checked
            raise InputError(f"chunk {p.name} cannot be read ({type(exc).__name__}: {str(exc)[:100]})",
                             "run the same build again: damaged chunks are rebuilt", str(p)) from None
    data = {k: np.concatenate(v) if len(v) else v for k, v in data.items()}
    missed = data.pop("missed_scenes", np.zeros(0, np.int32))
    n_landmarks = int(data.pop("n_landmarks", np.zeros(1, np.int64)).sum())
    n_ghosts = int(data.pop("n_ghosts_dropped", np.zeros(1, np.int64)).sum())
    assign = scene_splits(config, data["scene"], data["class_of_scene"])
    split = np.array([assign[int(s)] for s in data["scene"]], np.int8)
    tmp = out.with_name(out.name + ".partial")
    with h5py.File(tmp, "w") as f:
        write_header(f, cfg_dict, CLASS_NAMES, "; ".join(sorted(versions)) or code_version())
        # the scene of each landmark for which no echo candidate lay within the labelling tolerance
        # (a scene appears once per landmark it missed)
        f.attrs["missed_landmark_scenes"] = json.dumps([int(v) for v in missed])
        f.attrs["n_landmarks"] = n_landmarks
        f.attrs["n_floor_ghosts_dropped"] = n_ghosts
        f.attrs["n_landmark_scenes"] = int(sum(not _is_empty(config.seed, i, config.empty_fraction)
                                               for i in range(config.n_scenes)))
        f.create_dataset("cochleograms", data=data["cochleograms"].astype(np.float32), compression="gzip",
                         chunks=(min(256, max(1, len(data["label"]))), 40, 106))
        f["label"] = data["label"].astype(np.int8)
        for k in ("orientation_deg", "range_m", "azimuth_deg", "elevation_deg", "snr_db", "temperature_c",
                  "humidity_pct"):
            f[k] = data[k].astype(np.float32)
        if "plane_wave_fraction" in data and np.isfinite(data["plane_wave_fraction"]).any():
            # measured where directions are refined (the robot presets); absent otherwise
            f["plane_wave_fraction"] = data["plane_wave_fraction"].astype(np.float32)
        if config.separate and "separated" in data:  # which candidates the separation found (FrontEnd separate)
            f["separated"] = data["separated"].astype(np.int8)
        f["scene"] = data["scene"].astype(np.int32)
        f["split"] = split
    os.replace(tmp, out)


def write_header(f, config: dict, class_names, code_versions: str) -> None:
    """The attributes that make an HDF5 file an echomark dataset (format, config, classes, versions)."""
    f.attrs["format"] = "echomark-dataset"
    f.attrs["format_version"] = 1
    f.attrs["config"] = json.dumps(config)
    f.attrs["class_names"] = json.dumps(class_names)
    f.attrs["echomark_version"] = __version__
    f.attrs["code_version"] = code_versions


def _chunks_on_dask(scheduler: str, cfg_dict: dict, todo: list, bar) -> None:
    """Each chunk a Dask task; the workers write the chunk files themselves (atomic renames)."""
    from dask.distributed import as_completed

    from .._cluster import dask_client

    with dask_client(scheduler) as client:
        futures = [client.submit(_process_chunk, cfg_dict, c, str(p), pure=False) for c, p in todo]
        for fut in as_completed(futures):
            fut.result()
            if bar:
                bar.update()


def _json_attr(f, key: str, path, default=None):
    """A JSON attribute of a dataset file, or an error naming it."""
    raw = f.attrs.get(key, default)
    if raw is None:
        raise InputError(f"the dataset has no {key!r} attribute", "rebuild it with `echomark dataset build`", str(path))
    try:
        return json.loads(raw)
    except (TypeError, ValueError) as exc:
        raise InputError(f"the dataset's {key!r} attribute is not JSON ({exc})", "rebuild it with `echomark dataset build`",
                         str(path)) from None


#: what every row of a dataset has; the other per-row columns are checked for their length
REQUIRED_COLUMNS = ("cochleograms", "label", "split")


def _check_rows(f, class_names, path) -> np.ndarray:
    """The rows are whole and in range: the same count in every column, labels within the class
    list, splits 0..2, cochleograms (rows, bands, frames; :func:`_check_finite` for their values). A file damaged or written by
    something else fails here with what is wrong, not later inside training or evaluation.
    Returns the split column."""
    src = str(path)
    fix = "rebuild it with `echomark dataset build` (or `dataset merge` the sources again)"
    if not isinstance(class_names, list) or not class_names or not all(isinstance(c, str) for c in class_names):
        raise InputError(f"the dataset's class_names must be a list of names, got {class_names!r}", fix, src)
    missing = [k for k in REQUIRED_COLUMNS if k not in f or not hasattr(f[k], "shape")]
    if missing:
        raise InputError(f"the dataset has no {', '.join(missing)} column", fix, src)
    n = f["cochleograms"].shape[0]
    if n == 0:
        raise InputError("the dataset has no rows", fix, src)
    if len(f["cochleograms"].shape) != 3:
        raise InputError(f"cochleograms must be (rows, bands, frames), got shape {f['cochleograms'].shape}", fix, src)
    for k in f.keys():
        if not hasattr(f[k], "shape") or not f[k].shape or f[k].shape[0] != n:
            raise InputError(f"column {k!r} has {f[k].shape[0] if hasattr(f[k], 'shape') and f[k].shape else 'no'} rows, "
                             f"the cochleograms {n}", fix, src)
    label, split = f["label"][()], f["split"][()]
    if not np.issubdtype(label.dtype, np.integer) or label.min() < 0 or label.max() >= len(class_names):
        raise InputError(f"labels must be class indices 0..{len(class_names) - 1}, got {label.min()}..{label.max()}",
                         fix, src)
    if not np.issubdtype(split.dtype, np.integer) or not np.isin(split, (0, 1, 2)).all():
        raise InputError("split must be 0 (train), 1 (validation) or 2 (test) in every row", fix, src)
    return split


def _check_finite(cochleograms: np.ndarray, rows: np.ndarray, path) -> None:
    """No NaN or infinity in the cochleograms loaded (``rows``: their row numbers in the file)."""
    block = 4096  # in blocks: no second copy of a few GB of cochleograms
    for start in range(0, len(cochleograms), block):
        part = cochleograms[start:start + block]
        finite = np.isfinite(part).reshape(len(part), -1).all(axis=1)
        if not finite.all():
            raise InputError(f"cochleogram row {int(rows[start + np.flatnonzero(~finite)[0]])} holds NaN or infinity",
                             "rebuild it with `echomark dataset build` (or `dataset merge` the sources again)", str(path))


def load_dataset(path, *, split: int | None = None) -> dict:
    """Read a dataset (all rows, or one split: 0 train, 1 validation, 2 test) as numpy arrays."""
    import h5py

    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"not a readable dataset ({str(exc)[:120]})", "give a file written by `echomark dataset build`",
                         str(path)) from None
    with f:
        if f.attrs.get("format") != "echomark-dataset":
            raise InputError("not an echomark dataset", "build one with `echomark dataset build`", str(path))
        # before any column is read: a link or external storage would read another file
        check_self_contained(f, str(path), fix="rebuild it with `echomark dataset build` (or `dataset merge`)")
        meta = {k: _json_attr(f, k, path, default) for k, default in
                (("config", None), ("class_names", None), ("missed_landmark_scenes", "[]"))}
        splits = _check_rows(f, meta["class_names"], path)  # the split column, read once
        sel = np.arange(len(splits)) if split is None else np.flatnonzero(splits == split)
        out = {k: f[k][()][sel] for k in f.keys()}
        _check_finite(out["cochleograms"], sel, path)
        out.update(meta)
        out["n_landmark_scenes"] = int(f.attrs.get("n_landmark_scenes", -1))
        out["n_landmarks"] = int(f.attrs.get("n_landmarks", out["n_landmark_scenes"]))
        out["code_version"] = str(f.attrs.get("code_version", f.attrs.get("echomark_version", "")))
    return out
