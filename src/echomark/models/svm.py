"""The prior-work baseline: an SVM on spectral features of the echo (scikit-learn), same splits.

Features per cochleogram: the band spectrum (mean over frames, 40 values), the band-wise peak
(40) and the energy-weighted time centroid and spread per band (2 x 40): what a spectral method
sees, without the image. RBF SVM with balanced class weights, standardised features. It is trained
and scored in one go (``echomark baseline``); nothing is saved, so nothing is ever unpickled.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..schema import EMPTY


def spectral_features(cochleograms: np.ndarray) -> np.ndarray:
    c = np.asarray(cochleograms, dtype=np.float64)
    t = np.arange(c.shape[2])
    w = c / np.maximum(c.sum(axis=2, keepdims=True), 1e-12)
    centroid = (w * t).sum(axis=2)
    spread = np.sqrt((w * (t - centroid[..., None]) ** 2).sum(axis=2))
    return np.concatenate([c.mean(axis=2), c.max(axis=2), centroid / c.shape[2], spread / c.shape[2]], axis=1)


def svm_baseline(data_path, out_dir=None, *, test_data=(), C: float = 10.0, max_train: int | None = 30000,
                 seed: int = 0) -> dict:
    """Train on the train split, report accuracy on the test split (and empty accuracy), and on the
    test split of every dataset in ``test_data`` (e.g. the out-of-distribution set).

    ``max_train``: an RBF SVM costs O(n^2) in memory and time; above this many training rows a
    seeded, class-stratified subsample is used (recorded in the report as ``n_train``).
    """
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    from ..dataset import load_dataset

    tr = load_dataset(data_path, split=0)
    if len(tr["label"]) == 0:
        raise InputError("the dataset's train split is empty", "build a larger dataset (more scenes)", str(data_path))
    x, y = spectral_features(tr["cochleograms"]), tr["label"]
    if max_train is not None and len(y) > max_train:
        rng = np.random.default_rng(seed)
        keep = np.concatenate([rng.permutation(np.flatnonzero(y == c))[: int(round(max_train * np.mean(y == c)))]
                               for c in np.unique(y)])
        x, y = x[keep], y[keep]
    clf = make_pipeline(StandardScaler(), SVC(C=C, kernel="rbf", class_weight="balanced", random_state=seed))
    clf.fit(x, y)

    def score(path):
        te = load_dataset(path, split=2)
        if len(te["label"]) == 0:
            raise InputError("the dataset's test split is empty", "build a larger dataset (more scenes)", str(path))
        p, yt = clf.predict(spectral_features(te["cochleograms"])), te["label"]
        rec = [float(np.mean(p[yt == c] == c)) for c in np.unique(yt)]
        return dict(data=str(path), n_test=int(len(yt)), accuracy=float(np.mean(p == yt)),
                    empty_accuracy=float(np.mean(p[yt == EMPTY] == EMPTY)) if (yt == EMPTY).any() else None,
                    dish_accuracy=float(np.mean(p[yt != EMPTY] == yt[yt != EMPTY])) if (yt != EMPTY).any() else None,
                    balanced_accuracy=float(np.mean(rec)))

    rep = dict(model="SVM (RBF, balanced) on spectral features", n_train=int(len(y)), **score(data_path),
               other_tests=[score(p) for p in test_data])
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "baseline.json").write_text(json.dumps(rep, indent=1))
    return rep
