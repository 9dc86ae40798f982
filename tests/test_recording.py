import numpy as np
import pytest

from echomark.errors import InputError
from echomark.sensor import Recording, check_channels, ertis_v3d1, load_recording, save_recording
from echomark.simulate import PointReflector, point_reflector_recording


def test_h5_round_trip_keeps_signals_geometry_call_and_provenance(tmp_path):
    rec = point_reflector_recording([PointReflector(1.5, 5.0)], noise_rms=1e-3, seed=1, temperature_c=25.0)
    rec = Recording(rec.signals, rec.fs_hz, rec.geometry.with_disabled([3]), rec.call, 25.0, {"scene": 7})
    save_recording(tmp_path / "r.h5", rec)
    back = load_recording(tmp_path / "r.h5")
    assert np.array_equal(back.signals, rec.signals)
    assert back.fs_hz == rec.fs_hz and back.temperature_c == 25.0
    assert back.geometry.enabled[3] == False and np.allclose(back.geometry.positions_m, rec.geometry.positions_m)  # noqa: E712
    assert np.allclose(back.call.samples, rec.call.samples)
    assert back.provenance["scene"] == 7 and "echomark_version" in back.provenance
    assert not (tmp_path / "r.h5.partial").exists()


def test_numpy_inputs_need_a_sample_rate(tmp_path):
    x = np.random.default_rng(0).standard_normal((32, 4096)).astype(np.float32)
    np.save(tmp_path / "r.npy", x)
    with pytest.raises(InputError, match="r.npy.*--fs-hz"):
        load_recording(tmp_path / "r.npy")
    assert load_recording(tmp_path / "r.npy", fs_hz=450e3).signals.shape == (32, 4096)
    np.savez(tmp_path / "r.npz", signals=x, fs_hz=450e3)
    assert load_recording(tmp_path / "r.npz").fs_hz == 450e3


@pytest.mark.parametrize("array, needle", [
    (np.zeros((32, 10)), "truncated"),
    (np.zeros((16, 4096)), "16 channels but the layout"),
    (np.zeros(4096), "shape \\(channels, samples\\)"),
    (np.zeros((4096, 32)), "transposed"),
    (np.full((32, 4096), np.nan), "NaN"),
    (np.array([["a"] * 100] * 32), "numeric"),
])
def test_bad_arrays_give_errors_naming_the_file(tmp_path, array, needle):
    np.save(tmp_path / "bad.npy", array)
    with pytest.raises(InputError, match=needle) as exc:
        load_recording(tmp_path / "bad.npy", fs_hz=450e3)
    assert "bad.npy" in str(exc.value)


def test_object_arrays_are_refused_without_unpickling(tmp_path):
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="obj.npy"):
        load_recording(tmp_path / "obj.npy", fs_hz=450e3)


def test_unknown_missing_and_foreign_files(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_recording(tmp_path / "nope.h5")
    (tmp_path / "x.wav").write_bytes(b"RIFF")
    with pytest.raises(InputError, match="unknown recording type"):
        load_recording(tmp_path / "x.wav")
    (tmp_path / "junk.h5").write_bytes(b"not hdf5 at all")
    with pytest.raises(InputError, match="junk.h5"):
        load_recording(tmp_path / "junk.h5")


def test_dead_and_clipped_channels_are_found_and_can_be_excluded():
    rng = np.random.default_rng(2)
    x = 0.05 * rng.standard_normal((32, 8192))
    x[4] = 0.0  # dead
    x[9] *= 1e-4  # nearly dead (-80 dB)
    x[20] = np.clip(x[20] * 40, -1, 1)  # clipped
    h = check_channels(x)
    assert h.dead == (4, 9) and h.clipped == (20,)
    rec = Recording(x, 450e3)
    clean = rec.without_bad_channels()
    assert clean.geometry.enabled_channels.size == 29
    assert not clean.geometry.enabled[[4, 9, 20]].any()
    assert check_channels(0.05 * rng.standard_normal((32, 8192))).ok


def test_pdm_bin_loads_as_450_khz_pcm(tmp_path):
    from echomark.sensor.pdm_file import write_pdm_file
    from echomark.simulate.sigma_delta import pcm_to_pdm

    rec = point_reflector_recording([PointReflector(1.0, 0.0, 0.0, 0.2)], n_samples=16384)
    words = pcm_to_pdm(rec.signals)
    assert words.size == 163840
    write_pdm_file(tmp_path / "m.bin", words)
    back = load_recording(tmp_path / "m.bin")
    assert back.fs_hz == 450e3 and back.signals.shape == (32, 16384)
    err = back.signals[:, 200:-200] - rec.signals[:, 200:-200]
    assert np.sqrt(np.mean(err**2)) < 0.01 * 0.2
    assert back.geometry.name == ertis_v3d1().name


def test_a_recording_keeps_its_timestamp_through_hdf5(tmp_path):
    import pytest

    from echomark.errors import InputError
    from echomark.sensor import Recording, load_recording, save_recording

    rec = point_reflector_recording([PointReflector(1.5, 5.0)], seed=1)
    stamped = Recording(rec.signals, rec.fs_hz, rec.geometry, rec.call, timestamp_s=1765700000.25)
    save_recording(tmp_path / "t.h5", stamped)
    assert load_recording(tmp_path / "t.h5").timestamp_s == 1765700000.25
    assert load_recording(tmp_path / "t.h5", timestamp_s=5.0).timestamp_s == 5.0
    save_recording(tmp_path / "u.h5", rec)
    assert load_recording(tmp_path / "u.h5").timestamp_s is None
    with pytest.raises(InputError, match="timestamp"):
        Recording(rec.signals, rec.fs_hz, timestamp_s=float("nan"))


def test_a_channel_stuck_at_a_constant_is_dead_whatever_its_offset():
    """The RMS about the mean under a DC offset: a channel held at 0.3 is dead (RMS exactly 0),
    a live one riding on the same offset keeps its RMS to float64's (float32 sums of raw squares
    lost it: rounding noise that passed for a live channel)."""
    rng = np.random.default_rng(3)
    x = (0.3 + 1e-3 * rng.standard_normal((32, 16384))).astype(np.float32)
    x[7] = 0.3
    h = check_channels(x)
    assert h.dead == (7,) and h.rms[7] == 0.0
    live = np.delete(np.arange(32), 7)
    np.testing.assert_allclose(h.rms[live], np.std(x[live].astype(np.float64), axis=1), rtol=1e-5)
    assert check_channels(np.full((32, 16384), 0.3, np.float32)).dead == tuple(range(32))
