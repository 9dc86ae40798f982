"""Confidence calibration: temperature scaling (Guo et al. 2017) and reliability figures.

A network trained with cross-entropy (and here class weights) is not calibrated: its top
probability is not the frequency with which it is right. One scalar temperature T, fitted on the
validation split by minimising the negative log-likelihood of softmax(logits / T), fixes most of
that without changing any prediction. The expected calibration error (ECE) is the bin-weighted
mean |accuracy - confidence| over equal-width confidence bins.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.special import log_softmax, softmax


T_BOUNDS = (0.5, 20.0)


def fit_temperature(logits: np.ndarray, labels: np.ndarray) -> float:
    """The temperature in [0.5, 20] minimising the NLL of ``softmax(logits / T)``.

    The lower bound keeps a validation split the network separates perfectly from driving T to
    zero (every confidence would then be exactly 1 and nothing could be flagged as uncertain).

    >>> z = np.array([[4.0, 0.0], [4.0, 0.0], [0.0, 4.0], [4.0, 0.0]]); y = np.array([0, 1, 1, 0])
    >>> round(fit_temperature(z, y), 2) > 1  # over-confident logits are softened
    True
    """
    z = np.asarray(logits, dtype=np.float64)
    y = np.asarray(labels, dtype=np.int64)
    if z.ndim != 2 or len(z) != len(y) or len(y) == 0:
        raise ValueError(f"need logits (N, K) and N labels, got {z.shape} and {y.shape}")
    if not np.all(np.isfinite(z)):
        raise ValueError("logits contain NaN or infinity: the network diverged; retrain (lower --lr)")

    def nll(log_t):
        return -np.mean(log_softmax(z / np.exp(log_t), axis=1)[np.arange(len(y)), y])

    res = minimize_scalar(nll, bounds=(np.log(T_BOUNDS[0]), np.log(T_BOUNDS[1])), method="bounded", options=dict(xatol=1e-4))
    return float(np.exp(res.x))


def reliability(probabilities: np.ndarray, labels: np.ndarray, *, n_bins: int = 10) -> dict:
    """Top-class confidence against accuracy in equal-width bins, and the ECE."""
    p = np.asarray(probabilities, dtype=np.float64)
    y = np.asarray(labels)
    conf, pred = p.max(axis=1), p.argmax(axis=1)
    correct = pred == y
    edges = np.linspace(0, 1, n_bins + 1)
    idx = np.clip(np.digitize(conf, edges[1:-1]), 0, n_bins - 1)
    bins, ece = [], 0.0
    for b in range(n_bins):
        m = idx == b
        if m.any():
            ece += m.mean() * abs(correct[m].mean() - conf[m].mean())
        bins.append(dict(lo=float(edges[b]), hi=float(edges[b + 1]), n=int(m.sum()),
                         confidence=float(conf[m].mean()) if m.any() else None,
                         accuracy=float(correct[m].mean()) if m.any() else None))
    return dict(ece=float(ece), bins=bins)


def calibrated_probabilities(logits: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    return softmax(np.asarray(logits, dtype=np.float64) / temperature, axis=1)
