"""The front end's recipe (FrontEndSpec): one definition read by datasets, models, merge, ensemble and the detector."""

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from echomark.detect import Detector
from echomark.dsp.refine import RefineConfig
from echomark.errors import InputError
from echomark.frontend import CORE_KEYS, FrontEndSpec
from echomark.sensor import Recording
from echomark.sensor.geometry import ertis_v3d1


def _settings(fe) -> dict:
    """What makes two front ends process alike."""
    return dict(grid=(fe.directions.kind, len(fe.directions), float(fe.directions.unit.sum())),
                stages=[repr(getattr(fe, k)) for k in ("equaliser", "refine", "clean", "separate")],
                window=(fe.range_min_m, fe.range_max_m), peaks=fe.peaks, sidelobes=fe.sidelobes, band=fe.band_hz)


def test_the_recipe_round_trips_and_builds_the_front_end_it_names():
    spec = FrontEndSpec(grid="3d:200", refine=True, joint=True, clean=True, range_max_m=4.0)
    d = spec.to_dict()
    assert json.loads(json.dumps(d)) == d and FrontEndSpec.from_dict(d) == spec
    assert set(FrontEndSpec().to_dict()) == set(CORE_KEYS)  # the keys every dataset config has carried
    fe = spec.build()
    assert len(fe.directions) == 200 and fe.refine == RefineConfig(joint=fe.refine.joint) and fe.refine.joint is not None
    assert fe.clean is not None and fe.separate is None and fe.equaliser is None and fe.range_max_m == 4.0
    assert FrontEndSpec(joint=True).refine  # a joint fit is a refinement
    assert spec.differences(FrontEndSpec(grid="3d:200")) == {"refine": (True, False), "joint": (True, False),
                                                             "clean": (True, False), "range_max_m": (4.0, 5.0)}


def test_absent_and_none_switches_read_as_off_and_other_keys_are_ignored():
    old = {"grid": "2d:181", "equaliser": None, "refine": None, "n_scenes": 40, "scene": {}}
    assert FrontEndSpec.from_dict(old) == FrontEndSpec() == FrontEndSpec.from_dict({})


@pytest.mark.parametrize("bad, key", [({"grid": 181}, "grid"), ({"grid": "4d:10"}, "grid"),
                                      ({"clean": "yes"}, "clean"), ({"refine": 1}, "refine"),
                                      ({"range_min_m": 6.0}, "range_min_m"), ({"joint": True, "separate": True}, "joint")])
def test_a_bad_recipe_fails_once_naming_its_key(bad, key):
    with pytest.raises(InputError, match=key):
        FrontEndSpec.from_dict(bad)
    with pytest.raises(InputError, match=f"the model's front_end.{key}"):
        FrontEndSpec.from_dict(bad, prefix="the model's front_end.", source="config.json")


#: what the shipped bundles' detectors built before the recipe existed (recorded with that code)
BUNDLE_FRONT_ENDS = {
    "paper": dict(kind="2d", n=181, stages=(False, False, False, False)),
    "robot": dict(kind="3d", n=459, stages=(True, True, True, False)),  # data: equaliser, refine; deploy: clean
}


@pytest.mark.parametrize("bundle", ["paper", "robot"])
def test_the_shipped_bundles_build_the_front_ends_they_built_before(bundle):
    rec = Recording(np.zeros((32, 16384)), 450e3, ertis_v3d1())
    fe = Detector(bundle).front_end_for(rec)
    want = BUNDLE_FRONT_ENDS[bundle]
    assert (fe.directions.kind, len(fe.directions)) == (want["kind"], want["n"])
    assert tuple(getattr(fe, k) is not None for k in ("equaliser", "refine", "clean", "separate")) == want["stages"]
    assert fe.refine is None or fe.refine.joint is None
    assert (fe.range_min_m, fe.range_max_m) == (0.5, 5.0)
    # the same front end as the recipe in its config, built directly
    from echomark.inference import bundled_model_dir

    cfg = json.loads((bundled_model_dir(bundle) / "classify" / "config.json").read_text())
    spec = FrontEndSpec.from_dict({**FrontEndSpec.from_dict(cfg["data_config"]).to_dict(),
                                   **{k: v for k, v in (cfg.get("front_end") or {}).items() if v is not None}})
    assert _settings(spec.build()) == _settings(fe)
    if bundle == "robot":
        assert Detector().front_end_for(rec).directions.kind == "3d"  # the default bundle


def _old_dataset(tmp_path: Path, name: str, seed: int, *, drop=("clean", "separate")) -> Path:
    """A tiny dataset written as older builds wrote it: its config without the switches added since."""
    from echomark.dataset.build import DatasetConfig, build_dataset

    cfg = DatasetConfig(n_scenes=3, seed=seed, empty_fraction=0.3, empty_per_scene=2, chunk=3,
                        scene={"classes_mm": [10, 15], "n_legs": [0, 2], "n_boxes": [0, 1], "n_points": [2, 4]})
    out = build_dataset(cfg, tmp_path / f"{name}.h5", progress=False)
    with h5py.File(out, "r+") as f:
        made = json.loads(f.attrs["config"])
        f.attrs["config"] = json.dumps({k: v for k, v in made.items() if k not in drop})
    return out


def test_an_old_format_dataset_loads_is_rebuilt_in_place_and_merges(tmp_path):
    from echomark.dataset import load_dataset
    from echomark.dataset.build import DatasetConfig, build_dataset
    from echomark.dataset.merge import merge_datasets

    a = _old_dataset(tmp_path, "a", 7)
    b = _old_dataset(tmp_path, "b", 8, drop=("clean", "separate", "drop_floor_ghosts", "equaliser"))
    assert len(load_dataset(a)["label"]) == len(h5py.File(a)["label"]) > 0
    # the same config asked again is the file it made (a switch it does not name was off)
    cfg = DatasetConfig(**{k: v for k, v in json.loads(h5py.File(a)["/"].attrs["config"]).items()
                           if k in DatasetConfig.__dataclass_fields__})
    assert build_dataset(cfg, a, progress=False) == a
    with pytest.raises(InputError, match="refine"):
        build_dataset(DatasetConfig(**{**cfg.__dict__, "refine": True}), a, progress=False)
    merged = merge_datasets([a, b], tmp_path / "ab.h5")
    with h5py.File(merged) as f:
        made = json.loads(f.attrs["config"])
        assert FrontEndSpec.from_dict(made) == FrontEndSpec() and made["drop_floor_ghosts"] is False
        assert len(f["label"]) == len(h5py.File(a)["label"]) + len(h5py.File(b)["label"])
    c = tmp_path / "c.h5"
    shutil.copy(b, c)
    with h5py.File(c, "r+") as f:
        f.attrs["config"] = json.dumps({**json.loads(f.attrs["config"]), "grid": "3d:100"})
    with pytest.raises(InputError, match="grid='3d:100' vs '2d:181'"):
        merge_datasets([a, c], tmp_path / "ac.h5")


def test_the_cli_options_and_the_detector_read_one_recipe():
    import argparse

    from echomark.cli._common import _front_end_options

    args = argparse.Namespace(range_window_m=(0.5, 5.0), exclude_bad_channels=False, grid="3d:300", refine=False,
                              joint=True, separate=None)
    kw = _front_end_options(args)
    assert kw["grid"] == "3d:300" and kw["refine"].joint is not None and "separate" not in kw
    args.separate, args.joint = True, True
    with pytest.raises(InputError, match="joint"):
        _front_end_options(args)
