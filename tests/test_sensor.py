import numpy as np
import pytest

from echomark.errors import InputError
from echomark.sensor import ArrayGeometry, Call, ertis_v3d1, fm_sweep, speed_of_sound
from echomark.sensor.call import load_call


def test_v3d1_layout_is_centred_planar_and_has_the_documented_size():
    g = ertis_v3d1()
    assert g.n_channels == 32 and g.enabled.all()
    assert np.allclose(g.positions_m[:, 0], 0)  # planar, facing +x
    assert np.allclose(g.positions_m.mean(axis=0), 0, atol=1e-12)
    assert 0.060 < g.aperture_m < 0.075
    d = np.linalg.norm(g.positions_m[:, None] - g.positions_m[None], axis=-1)
    d[np.diag_indices(32)] = np.inf
    assert 6.0e-3 < d.min() < 7.5e-3
    # channel 0: board (71.3199, 16.5156) mm -> y = col0 - mean(col0), z = col1 - mean(col1)
    raw = np.loadtxt(__import__("echomark.sensor.geometry", fromlist=["x"]).resources.files("echomark.sensor.data")
                     .joinpath("ertis_v3d1_microphones.csv"), delimiter=",", comments="#", skiprows=4)
    assert np.allclose(g.positions_m[0, 1:] * 1e3, raw[0, 1:] - raw[:, 1:].mean(axis=0))


def test_custom_layout_csv_schemas_and_disabled_channels(tmp_path):
    p = tmp_path / "tri.csv"
    p.write_text("# a test array\nchannel,x_mm,y_mm,z_mm,enabled\n0,0,10,0,1\n1,0,-10,0,0\n2,0,0,10,1\n")
    g = ArrayGeometry.from_csv(p)
    assert g.n_channels == 3
    assert g.enabled.tolist() == [True, False, True]
    assert np.allclose(g.positions_m[2], [0, 0, 0.01])
    g2 = g.with_disabled([2])
    assert g2.enabled_channels.tolist() == [0]
    q = tmp_path / "out.csv"
    g.to_csv(q)
    assert np.allclose(ArrayGeometry.from_csv(q).positions_m, g.positions_m)


@pytest.mark.parametrize("text, needle", [
    ("channel,a,b\n0,1,2\n", "not understood"),
    ("channel,x_mm\n0,1\n2,3\n", "0..M-1"),
    ("channel,y_mm\n0,abc\n", "column 'y_mm' is 'abc', not a number"),
    ("# only a comment\n", "no data rows"),
])
def test_bad_layout_csv_gives_clear_errors(tmp_path, text, needle):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(InputError, match=needle) as exc:
        ArrayGeometry.from_csv(p)
    assert "bad.csv" in str(exc.value)


def _inst_freq(x, fs):
    from scipy.signal import hilbert

    ph = np.unwrap(np.angle(hilbert(x)))
    return np.diff(ph) * fs / (2 * np.pi)


def test_default_call_is_a_hyperbolic_down_sweep_with_linear_period():
    fs = 450e3
    c = Call.default(fs)
    assert c.samples.size == 1125 and (c.f_low_hz, c.f_high_hz) == (25e3, 80e3)
    s = fm_sweep(f_start_hz=80e3, f_end_hz=25e3, duration_s=2.5e-3, fs_hz=fs, taper_fraction=0.0)
    f = _inst_freq(s, fs)[100:-100]
    t = (np.arange(f.size) + 100.5) / fs
    # the period 1/f is linear in time from 1/80k to 1/25k
    expected_period = 1 / 80e3 + (1 / 25e3 - 1 / 80e3) * t / 2.5e-3
    assert np.max(np.abs(1 / f - expected_period) / expected_period) < 0.01
    assert f[0] > f[-1]  # down-sweep


def test_linear_up_sweep_and_taper():
    fs = 450e3
    s = fm_sweep(f_start_hz=25e3, f_end_hz=80e3, duration_s=2e-3, fs_hz=fs, shape="linear", taper_fraction=0.1)
    f = _inst_freq(fm_sweep(f_start_hz=25e3, f_end_hz=80e3, duration_s=2e-3, fs_hz=fs, shape="linear",
                            taper_fraction=0), fs)[50:-50]
    t = (np.arange(f.size) + 50.5) / fs
    expected = 25e3 + 55e3 * t / 2e-3
    assert np.max(np.abs(f - expected) / expected) < 0.02  # a hyperbolic law would be 28 % off mid-sweep
    n_taper = 90  # 10 % of 900 samples
    assert abs(s[0]) < 0.01 and abs(s[-1]) < 0.01
    assert np.max(np.abs(s[n_taper:-n_taper])) > 0.99


def test_call_errors_and_measured_call(tmp_path):
    with pytest.raises(InputError, match="Nyquist"):
        fm_sweep(f_start_hz=300e3, f_end_hz=25e3, duration_s=1e-3, fs_hz=450e3)
    with pytest.raises(InputError, match="shape"):
        fm_sweep(f_start_hz=80e3, f_end_hz=25e3, duration_s=1e-3, fs_hz=450e3, shape="cubic")
    s = fm_sweep(f_start_hz=70e3, f_end_hz=30e3, duration_s=2e-3, fs_hz=450e3)
    np.savez(tmp_path / "call.npz", call=s, fs_hz=450e3)
    c = load_call(tmp_path / "call.npz")
    assert 25e3 < c.f_low_hz < 33e3 and 67e3 < c.f_high_hz < 75e3
    np.save(tmp_path / "call.npy", s)
    with pytest.raises(InputError, match="fs_hz"):
        load_call(tmp_path / "call.npy")


def test_speed_of_sound():
    assert speed_of_sound(0.0) == pytest.approx(331.3)
    assert speed_of_sound(20.0) == pytest.approx(343.2, abs=0.1)
    with pytest.raises(InputError):
        speed_of_sound(-300)
