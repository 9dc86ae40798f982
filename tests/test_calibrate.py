"""Temperature scaling recovers a known temperature; the ECE of calibrated probabilities is small."""

import numpy as np
import pytest
from scipy.special import softmax

from echomark.models.calibrate import calibrated_probabilities, fit_temperature, reliability


def _draw(t_true, n=20000, k=11, seed=0):
    rng = np.random.default_rng(seed)
    z = rng.normal(0, 3, (n, k))
    p = softmax(z / t_true, axis=1)  # the labels really are drawn from softmax(z / T)
    y = (p.cumsum(axis=1) > rng.random((n, 1))).argmax(axis=1)
    return z, y


@pytest.mark.parametrize("t_true", [0.5, 1.0, 2.5])
def test_fit_temperature_recovers_the_true_temperature(t_true):
    z, y = _draw(t_true)
    assert fit_temperature(z, y) == pytest.approx(t_true, rel=0.05)


def test_calibrated_probabilities_have_small_ece_and_raw_ones_do_not():
    z, y = _draw(2.5)
    raw = reliability(calibrated_probabilities(z), y)
    cal = reliability(calibrated_probabilities(z, fit_temperature(z, y)), y)
    assert cal["ece"] < 0.02 < 0.1 < raw["ece"]  # logits 2.5x too sharp are badly over-confident
    assert sum(b["n"] for b in cal["bins"]) == len(y)
    # in every populated bin accuracy follows confidence
    for b in cal["bins"]:
        if b["n"] > 500:
            assert abs(b["accuracy"] - b["confidence"]) < 0.05


def test_fit_temperature_rejects_bad_inputs_and_stays_in_bounds():
    with pytest.raises(ValueError):
        fit_temperature(np.zeros((3, 2)), np.zeros(4, int))
    with pytest.raises(ValueError, match="NaN"):
        fit_temperature(np.full((3, 2), np.nan), np.zeros(3, int))
    z = np.array([[2.0, -2.0], [-2.0, 2.0]] * 10)  # perfectly separated: the NLL wants T -> 0
    assert fit_temperature(z, np.array([0, 1] * 10)) == pytest.approx(0.5, abs=1e-3)


def test_prior_correction_turns_the_weighted_posterior_into_the_bayes_decision():
    from echomark.models.calibrate import choose_offsets, prior_offsets

    # two 1-D Gaussian classes, 90 % "empty" (class 1) and 10 % dish (class 0), overlapping
    rng = np.random.default_rng(3)
    n = 20000
    y = (rng.random(n) < 0.9).astype(int)
    x = rng.normal(np.where(y == 1, 0.0, 1.5), 1.0)
    prior = np.array([0.1, 0.9])
    lik = np.stack([np.exp(-0.5 * (x - 1.5) ** 2), np.exp(-0.5 * x**2)], axis=1)
    post = lik * prior / (lik * prior).sum(axis=1, keepdims=True)  # the true p(y | x)
    w = 1 / prior / np.sum(1 / prior) * 2  # inverse-frequency class weights, as in training
    z = np.log(w * post)  # what weighted cross-entropy converges to (up to a per-sample constant)
    off = prior_offsets(w)
    assert np.allclose(off, -np.log(w))
    assert np.array_equal((z + off).argmax(1), post.argmax(1))  # exactly the Bayes decision
    bayes, plain = np.mean((z + off).argmax(1) == y), np.mean(z.argmax(1) == y)
    assert bayes > plain + 0.05  # the weighted argmax calls far too many dishes
    chosen, info = choose_offsets(z, y, w, "auto")
    assert info["applied"] and np.allclose(chosen, off)
    assert info["validation_accuracy_corrected"] == pytest.approx(bayes)
    assert not choose_offsets(z, y, w, "off")[1]["applied"] and not choose_offsets(z, y, w, "off")[0].any()
    # a classifier the correction would hurt keeps the plain argmax under "auto"
    z_bad = np.log(post)  # already unweighted: correcting it again over-corrects
    assert not choose_offsets(z_bad, y, w * np.array([1.0, 1e-3]), "auto")[1]["applied"]
    assert prior_offsets([2.0, 0.0]).tolist() == [-np.log(2.0), 0.0]  # an absent class is left alone
    with pytest.raises(ValueError, match="prior correction"):
        choose_offsets(z, y, w, "maybe")
