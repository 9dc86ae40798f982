import numpy as np
import pytest
from scipy import signal

from echomark.errors import InputError
from echomark.features import CochleogramConfig, GammatoneBank, cochleogram
from echomark.features.cochleogram import cochleograms


def _glasberg_moore(f_lo, f_hi, n):
    # written out independently of the package: ERB-rate 21.4 log10(1 + 0.00437 f), ends included
    e = np.linspace(21.4 * np.log10(1 + 0.00437 * f_lo), 21.4 * np.log10(1 + 0.00437 * f_hi), n)
    fc = (10 ** (e / 21.4) - 1) / 0.00437
    return fc, 1.019 * 24.7 * (1 + 0.00437 * fc)


@pytest.mark.parametrize("fs, f_lo, f_hi, n", [(450e3, 20e3, 110e3, 40), (16e3, 50.0, 8000.0, 32)])
def test_centre_frequencies_and_bandwidths_follow_the_formulas(fs, f_lo, f_hi, n):
    if f_hi >= fs / 2:
        fs = 4 * f_hi
    bank = GammatoneBank(fs, f_lo, f_hi, n)
    fc, bw = _glasberg_moore(f_lo, f_hi, n)
    assert np.max(np.abs(bank.centre_frequencies_hz / fc - 1)) < 1e-6
    assert np.max(np.abs(bank.bandwidths_hz / bw - 1)) < 1e-6
    assert bank.centre_frequencies_hz[0] == f_lo and bank.centre_frequencies_hz[-1] == f_hi


def test_gain_is_0_db_at_each_centre_frequency_and_filters_are_stable():
    bank = GammatoneBank(450e3)
    for fc, sos in zip(bank.centre_frequencies_hz, bank.sos):
        _, h = signal.sosfreqz(sos, worN=[fc], fs=450e3)
        assert 20 * np.log10(np.abs(h[0])) == pytest.approx(0.0, abs=0.1)
        poles = np.concatenate([np.roots(s[3:]) for s in sos])
        assert np.all(np.abs(poles) < 1)
    # the package's own filter loop agrees with scipy's cascade
    x = np.random.default_rng(0).standard_normal(2000)
    y = bank.filter(x)
    assert np.allclose(y[7], signal.sosfilt(bank.sos[7], x), atol=1e-9)


def test_each_filter_passes_its_band_and_rejects_far_frequencies():
    bank = GammatoneBank(450e3)
    f = np.array([20e3, 50e3, 110e3])
    for k in (0, 39):
        _, h = signal.sosfreqz(bank.sos[k], worN=f, fs=450e3)
        db = 20 * np.log10(np.abs(h))
        assert db[0 if k == 0 else 2] == pytest.approx(0, abs=0.1)
        assert db[2 if k == 0 else 0] < -40


def test_cochleogram_of_a_tone_burst_lights_its_band_and_frame():
    cfg = CochleogramConfig()
    fs = 450e3
    bank = GammatoneBank(fs)
    x = np.zeros(cfg.window_samples)
    t0 = 400
    n = np.arange(200)
    x[t0:t0 + 200] = np.sin(2 * np.pi * 50e3 * n / fs) * np.hanning(200)
    c = cochleogram(x, fs_hz=fs, config=cfg, bank=bank)
    assert c.shape == (40, 106) and c.dtype == np.float32
    band, frame = np.unravel_index(np.argmax(c), c.shape)
    assert abs(bank.centre_frequencies_hz[band] - 50e3) < 3e3
    assert abs(frame * cfg.hop_samples - (t0 + 100)) < 60
    with pytest.raises(InputError, match="963 samples"):
        cochleogram(np.zeros(100), fs_hz=fs)
    assert not cochleogram(np.zeros(cfg.window_samples), fs_hz=fs).any()


@pytest.mark.slow
def test_fused_framing_equals_filtering_then_framing():
    from echomark.features.cochleogram import _frame_weights, frame_energy

    cfg = CochleogramConfig()
    bank = GammatoneBank(450e3)
    x = np.random.default_rng(1).standard_normal((3, cfg.window_samples))
    ref = frame_energy(bank.filter_many(x), cfg)
    got = bank.half_overlap_frame_energy(x, hop=cfg.hop_samples, weights=_frame_weights(cfg.frame_samples))
    assert got.shape[-1] >= cfg.n_frames
    assert np.allclose(got[..., : cfg.n_frames], ref, rtol=1e-9, atol=1e-15)


def test_float32_filtering_gives_the_float64_cochleogram_to_1e_4():
    from echomark.features.cochleogram import _frame_weights, _taper, cochleograms, compress, frame_energy

    cfg = CochleogramConfig()
    bank = GammatoneBank(450e3)
    rng = np.random.default_rng(2)
    # an echo-like burst in noise, 40 dB down, and pure noise
    t = np.arange(cfg.window_samples) / 450e3
    burst = np.sin(2 * np.pi * 45e3 * t) * np.exp(-0.5 * ((t - 0.6e-3) / 0.1e-3) ** 2)
    x = np.stack([burst + 0.01 * rng.standard_normal(t.size), rng.standard_normal(t.size)])
    ref = compress(frame_energy(bank.filter_many(x * _taper(t.size, cfg.taper_fraction)), cfg), cfg.floor_db)
    got = cochleograms(x, fs_hz=450e3, config=cfg, bank=bank)
    assert got.dtype == np.float32 and np.max(np.abs(got - ref)) < 1e-4
    e32 = bank.half_overlap_frame_energy(x, hop=9, weights=_frame_weights(18), dtype=np.float32)
    e64 = bank.half_overlap_frame_energy(x, hop=9, weights=_frame_weights(18))
    assert np.allclose(e32, e64, rtol=1e-3, atol=1e-6 * e64.max())
    with pytest.raises(InputError, match="dtype"):
        bank.half_overlap_frame_energy(x, hop=9, weights=_frame_weights(18), dtype=np.int16)


def test_cochleograms_do_not_depend_on_the_input_level():
    cfg = CochleogramConfig()
    x = np.random.default_rng(4).standard_normal((2, cfg.window_samples))
    ref = cochleograms(x, fs_hz=450e3, config=cfg)
    for scale in (1e-20, 1e-6, 1e20):  # float32 filtering would under- or overflow without the rescaling
        got = cochleograms(x * scale, fs_hz=450e3, config=cfg)
        assert np.all(np.isfinite(got)) and np.max(np.abs(got - ref)) < 1e-5, scale
