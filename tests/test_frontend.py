"""The front end against point reflectors made from the call delayed exactly per microphone."""

import numpy as np
import pytest
from scipy import fft as sfft
from scipy.signal import hilbert

from echomark import FrontEnd
from echomark.dsp.beamform import DelayAndSum
from echomark.dsp.envelope import analytic_envelope, fold_band, lowpass_decimate
from echomark.dsp.grids import angles_of, fan_2d, hemisphere_3d
from echomark.errors import InputError
from echomark.sensor import ertis_v3d1
from echomark.simulate import PointReflector, point_reflector_recording


def _match(echoes, truth, tol_r, tol_deg):
    """For each true reflector, the nearest echo; asserts it lies within the tolerances."""
    found = []
    for t in truth:
        u = t.position_m / t.range_m
        best = min(echoes, key=lambda e: abs(e.range_m - t.range_m)
                   + 0.05 * np.rad2deg(np.arccos(np.clip(u @ _unit(e), -1, 1))))
        ang = np.rad2deg(np.arccos(np.clip(u @ _unit(best), -1, 1)))
        assert abs(best.range_m - t.range_m) <= tol_r, (t, best)
        assert ang <= tol_deg, (t, best, ang)
        found.append(best)
    return found


def _unit(e):
    from echomark.dsp.grids import unit_vectors

    return unit_vectors(e.azimuth_deg, e.elevation_deg)


def test_das_kernel_matches_the_exact_steered_sum():
    g = ertis_v3d1()
    d = fan_2d(7)
    rng = np.random.default_rng(0)
    das = DelayAndSum(g, d, fs_hz=450e3, n_fft=4000, band_hz=(20e3, 85e3), speed_of_sound_m_s=343.0)
    x = (rng.standard_normal((das.n_bins, 32)) + 1j * rng.standard_normal((das.n_bins, 32))).astype(np.complex64)
    ref = np.einsum("km,dkm->dk", x.astype(np.complex128),
                    np.exp(-2j * np.pi * das.freqs_hz[None, :, None] * das.advance_s[:, None, :])) / 32
    got = das.beamform(x)
    assert np.max(np.abs(got - ref)) / np.max(np.abs(ref)) < 1e-4
    assert np.allclose(das.steer(x, d.azimuth_deg[2]), got[2], rtol=0, atol=1e-4 * np.abs(ref).max())
    # the fan is symmetric: +/-az share one pass (three pairs and broadside alone); an asymmetric
    # fan goes direction by direction, and both agree with the exact sum
    assert sorted(zip(das._pos.tolist(), das._neg.tolist())) == [(0, 6), (1, 5), (2, 4), (3, -1)]
    lop = fan_2d(5, azimuth_min_deg=-90, azimuth_max_deg=30)
    das2 = DelayAndSum(g, lop, fs_hz=450e3, n_fft=4000, band_hz=(20e3, 85e3), speed_of_sound_m_s=343.0)
    assert (das2._neg >= 0).sum() == 1  # only -30 and +30 mirror each other
    ref2 = np.einsum("km,dkm->dk", x.astype(np.complex128),
                     np.exp(-2j * np.pi * das2.freqs_hz[None, :, None] * das2.advance_s[:, None, :])) / 32
    assert np.max(np.abs(das2.beamform(x) - ref2)) / np.max(np.abs(ref2)) < 1e-4


def test_analytic_envelope_at_reduced_rate_equals_hilbert_magnitude():
    rng = np.random.default_rng(1)
    n, q, fs = 4000, 5, 450e3
    spec = np.zeros(n // 2 + 1, complex)
    k0, k1 = int(20e3 / fs * n), int(85e3 / fs * n)
    spec[k0:k1] = rng.standard_normal(k1 - k0) + 1j * rng.standard_normal(k1 - k0)
    x = sfft.irfft(spec, n)
    env = analytic_envelope(fold_band(spec[None, k0:k1].astype(np.complex64), k0, n // q), q)[0]
    ref = np.abs(hilbert(x))[::q]
    assert np.max(np.abs(env - ref)) < 1e-5 * ref.max()


def test_envelope_lowpass_is_zero_phase_and_minus_3_db_at_cutoff():
    fs, n = 90e3, 9000
    t = np.arange(n) / fs
    pulse = np.exp(-0.5 * ((t - 0.05) / 20e-6) ** 2)  # a narrow bump at 50 ms
    y = lowpass_decimate(pulse[None], fs, cutoff_hz=1e3, out_fs_hz=fs / 2)[0]
    t2 = np.arange(y.size) * 2 / fs
    assert abs(np.sum(t2 * y) / np.sum(y) - 0.05) < 1e-7  # centroid unchanged: no delay
    tone = np.cos(2 * np.pi * 1e3 * t)
    yt = lowpass_decimate(tone[None], fs, cutoff_hz=1e3, out_fs_hz=fs / 2)[0]
    assert 20 * np.log10(np.abs(yt[1000:-1000]).max()) == pytest.approx(-3.01, abs=0.05)


def test_range_is_true_after_every_filter(fe2d):
    rec = point_reflector_recording([PointReflector(2.000, 0.0)])
    echoes = fe2d.process(rec).echoes
    assert abs(echoes[0].range_m - 2.000) <= 0.005
    assert abs(echoes[0].azimuth_deg) <= 0.5


@pytest.mark.parametrize("seed", [0, 1])
def test_2d_point_reflectors_at_0_db_snr_per_channel(fe2d, call_rms, seed):
    rng = np.random.default_rng(100 + seed)
    truth = [PointReflector(r, a) for r, a in zip(rng.uniform(0.8, 4.5, 4), [-60.0, -20.0, 15.0, 55.0])]
    # 0 dB per channel: white noise power equals the echo's mean power over the call
    rec = point_reflector_recording(truth, noise_rms=call_rms, seed=seed)
    res = fe2d.process(rec)
    assert len(res.echoes) == len(truth)  # nothing spurious in 0.5-5 m
    _match(res.echoes, truth, tol_r=0.01, tol_deg=1.0)
    assert min(e.snr_db for e in res.echoes) > 20


def test_3d_point_reflectors_at_0_db_snr_per_channel(fe3d, call_rms):
    truth = [PointReflector(1.3, -25.0, 15.0), PointReflector(2.2, 30.0, -10.0), PointReflector(3.4, 5.0, 30.0)]
    rec = point_reflector_recording(truth, noise_rms=call_rms, seed=7)
    res = fe3d.process(rec)
    _match(res.echoes, truth, tol_r=0.01, tol_deg=2.0)


def test_two_equal_reflectors_15_deg_apart_are_resolved(fe2d):
    truth = [PointReflector(2.5, -7.5), PointReflector(2.5, 7.5)]
    res = fe2d.process(point_reflector_recording(truth, noise_rms=0.05, seed=3))
    near = [e for e in res.echoes if abs(e.range_m - 2.5) < 0.05]
    assert len(near) == 2
    assert sorted(round(e.azimuth_deg) for e in near) == pytest.approx([-7.5, 7.5], abs=1.5)


def test_noise_only_gives_no_echoes(fe2d):
    rng = np.random.default_rng(5)
    res = fe2d.process(0.01 * rng.standard_normal((32, 16384)).astype(np.float32))
    assert res.echoes == []


def test_steered_signal_is_the_aligned_matched_filter_output(fe2d, call):
    rec = point_reflector_recording([PointReflector(1.5, 20.0, 0.0, 1.0)])
    res = fe2d.process(rec)
    y = res.steer(20.0)
    k = int(np.argmax(np.abs(hilbert(y))))
    assert abs(k / 450e3 * res.speed_of_sound_m_s / 2 - 1.5) < 0.001
    assert np.abs(hilbert(y)).max() == pytest.approx(1.0, rel=0.05)  # unit echo -> unit peak
    w = res.echo_window(res.echoes[0])
    assert w.shape == (fe2d.cochleogram_config.window_samples,)
    c = res.cochleogram(res.echoes[0])
    assert c.shape == (40, 106) and c.dtype == np.float32 and c.max() == 1.0 and c.min() >= 0.0


def test_excluding_a_dead_channel(call_rms):
    rec = point_reflector_recording([PointReflector(2.0, -10.0, 0.0, 0.2)], noise_rms=0.02 * call_rms, seed=2)
    x = rec.signals.copy()
    x[6] = 0.0
    fe = FrontEnd(exclude_bad_channels=True)
    res = fe.process(x)
    assert res.health.dead == (6,) and res.excluded_channels == (6,)
    assert abs(res.echoes[0].range_m - 2.0) < 0.01 and abs(res.echoes[0].azimuth_deg + 10) < 1


def test_grids():
    d = hemisphere_3d(1000)
    assert len(d) == 1000 and np.all(d.unit[:, 0] > 0)
    # equal area: the fraction of directions within 60 deg of boresight is the cap's area fraction, 1/2
    assert np.mean(d.unit[:, 0] >= 0.5) == pytest.approx(0.5, abs=0.002)
    az, el = angles_of(d.unit)
    assert np.allclose(az, d.azimuth_deg) and np.allclose(el, d.elevation_deg)
    with pytest.raises(InputError):
        FrontEnd(grid="4d:10")


def test_recording_too_short_for_the_range_window():
    with pytest.raises(InputError, match="range_min_m"):
        FrontEnd(range_min_m=4.0, range_max_m=5.0).process(np.zeros((32, 2000), np.float32))


@pytest.mark.parametrize("q", [5, 6, 4])
def test_fused_envelope_equals_the_fft_reference_path(q):
    from echomark.dsp.envelope import envelope_at

    rng = np.random.default_rng(4)
    n, fs = 15360, 450e3
    k0, k1 = int(20e3 / fs * n), int(85e3 / fs * n)
    band = (rng.standard_normal((3, k1 - k0)) + 1j * rng.standard_normal((3, k1 - k0))).astype(np.complex64)
    ref = lowpass_decimate(analytic_envelope(fold_band(band, k0, n // q), q), fs / q, cutoff_hz=1e3, out_fs_hz=45e3)
    got = envelope_at(fold_band(band, k0, n // q), q, fs_hz=fs, out_fs_hz=45e3, cutoff_hz=1e3, first=131, count=1180)
    assert np.max(np.abs(got - ref[:, 131:1311])) < 1e-4 * ref.max()


def test_side_lobes_are_rejected_but_a_weak_echo_beside_a_strong_one_is_kept(fe2d):
    strong, weak = PointReflector(2.5, -20.0), PointReflector(2.52, 20.0, 0.0, 10 ** (-15 / 20))
    res = fe2d.process(point_reflector_recording([strong, weak], noise_rms=0.02, seed=3))
    assert len(res.echoes) == 2
    _match(res.echoes, [strong, weak], tol_r=0.01, tol_deg=3.0)
    # the cruder level rule loses the weak one
    level = FrontEnd(sidelobe_rule="level").process(point_reflector_recording([strong, weak], noise_rms=0.02, seed=3))
    assert len(level.echoes) == 1


@pytest.mark.parametrize("az, el", [(-70.0, 0.0), (40.0, 25.0), (0.0, -45.0), (75.0, -10.0)])
def test_one_reflector_gives_one_echo_in_3d(fe3d, az, el):
    res = fe3d.process(point_reflector_recording([PointReflector(2.0, az, el, 0.2)], noise_rms=0.01, seed=9))
    assert len(res.echoes) == 1
    _match(res.echoes, [PointReflector(2.0, az, el)], tol_r=0.01, tol_deg=2.0)


@pytest.mark.parametrize("temperature_c", [20.0, -10.0, 40.0])
def test_tabulated_point_spread_matches_the_direct_computation(temperature_c):
    from echomark.dsp.sidelobes import REFERENCE_SPEED_M_S
    from echomark.sensor.call import speed_of_sound

    fe = FrontEnd()
    s, level = fe.point_spread_model.sine_table
    assert s[0] == pytest.approx(-2.4) and s[-1] == pytest.approx(2.4) and level.max() == pytest.approx(1.0, abs=1e-6)
    c = speed_of_sound(temperature_c)
    u = fe.directions.unit
    rng = np.random.default_rng(0)
    i, j = rng.integers(0, len(u), 300), rng.integers(0, len(u), 300)
    direct = np.array([fe.point_spread(u[a], u[b : b + 1], speed_of_sound_m_s=c)[0] for a, b in zip(i, j)])
    # one table for every air: the abscissa is the sine difference scaled by c_ref / c
    table = np.interp((u[j, 1] - u[i, 1]) * REFERENCE_SPEED_M_S / c, s, level)
    assert np.max(np.abs(table - direct) / direct) < 1e-3
    # the table applies only where the point spread depends on the sine difference alone
    tilted = FrontEnd(geometry=_tilted_layout())
    assert not tilted.point_spread_model.planar


def _tilted_layout():
    from echomark.sensor import ArrayGeometry, ertis_v3d1

    g = ertis_v3d1()
    pos = g.positions_m.copy()
    pos[:, 0] = 0.01 * pos[:, 1]  # a board tilted about z: microphones off the y-z plane
    return ArrayGeometry(pos, g.enabled, g.emitter_m)


def test_side_lobe_test_gives_the_same_echoes_with_the_table_and_without(fe2d):
    from echomark.simulate.scene import random_scene, render

    direct = FrontEnd(psf_table=False)  # every pair's point spread computed directly
    for seed in (500, 503):
        rec = render(random_scene(seed))
        a, b = fe2d.process(rec).echoes, direct.process(rec).echoes
        assert len(a) > 5 and a == b


def test_a_new_air_temperature_needs_no_new_front_end_and_moves_every_range(monkeypatch):
    fe = FrontEnd()
    cold, hot = (point_reflector_recording([PointReflector(2.0, 10.0, 0.0, 1.0)], temperature_c=t, seed=3)
                 for t in (0.0, 35.0))
    a = fe.process(cold)
    # the hot air's side-lobe test reads the table the cold one built: no point spread computed again
    psf = fe.point_spread_model

    class Table(tuple):  # the built table, counting its reads
        reads = 0

        def __iter__(self):
            Table.reads += 1
            return super().__iter__()

    table, computed, compute = Table(psf.sine_table), [], psf.of_advances
    monkeypatch.setitem(psf.__dict__, "sine_table", table)
    monkeypatch.setattr(psf, "of_advances", lambda *args, **kw: computed.append(1) or compute(*args, **kw))
    b = fe.process(hot)
    assert fe.point_spread_model is psf and psf.sine_table is table
    assert Table.reads > 0 and not computed, (Table.reads, len(computed))
    assert a.speed_of_sound_m_s == pytest.approx(331.3, abs=0.01)
    assert b.speed_of_sound_m_s == pytest.approx(351.89, abs=0.01)  # 331.3 sqrt(1 + 35 / 273.15)
    for res in (a, b):  # each recording's ranges in its own air
        assert abs(res.echoes[0].range_m - 2.0) < 0.005 and abs(res.echoes[0].azimuth_deg - 10.0) < 0.5
    # a fixed temperature overrides the recording's: the hot air's echo read at 0 degC is 6 % short
    wrong = FrontEnd(temperature_c=0.0).process(hot)
    assert wrong.echoes[0].range_m == pytest.approx(2.0 * 331.3 / b.speed_of_sound_m_s, abs=0.005)


def test_envelope_instants_outside_the_record_wrap_around_it():
    from echomark.dsp.envelope import envelope_at

    rng = np.random.default_rng(5)
    n, fs, q = 3000, 450e3, 6
    k0, k1 = int(20e3 / fs * n), int(85e3 / fs * n)
    band = (rng.standard_normal((2, k1 - k0)) + 1j * rng.standard_normal((2, k1 - k0))).astype(np.complex64)
    ref = lowpass_decimate(analytic_envelope(fold_band(band, k0, n // q), q), fs / q, cutoff_hz=1e3, out_fs_hz=45e3)
    for first, count in ((0, 300), (250, 50), (600, 300), (-300, 300)):  # the last two: past either end
        got = envelope_at(fold_band(band, k0, n // q), q, fs_hz=fs, out_fs_hz=45e3, cutoff_hz=1e3, first=first,
                          count=count)
        want = ref[:, (first + np.arange(count)) % ref.shape[1]]
        assert np.max(np.abs(got - want)) < 1e-4 * ref.max(), (first, count)


def test_front_end_is_configured_by_validated_config_objects():
    from echomark.dsp.peaks import PeakConfig, SmoothingConfig
    from echomark.dsp.sidelobes import SidelobeConfig
    from echomark.errors import InputError

    fe = FrontEnd(threshold_db=15.0, sidelobe_rule="level", median_bins=3)  # flat names set config fields
    assert fe.peaks == PeakConfig(threshold_db=15.0) and fe.sidelobes == SidelobeConfig(rule="level")
    assert fe.smoothing == SmoothingConfig(median_bins=3)
    assert FrontEnd(peaks=PeakConfig(max_echoes=5)).peaks.max_echoes == 5
    for bad, needle in ((dict(threshold_db=float("nan")), "threshold_db"), (dict(median_bins=4), "odd"),
                        (dict(sidelobe_rule="magic"), "psf"), (dict(max_echoes=0), "max_echoes"),
                        (dict(colour=3), "unknown front-end option"), (dict(range_max_m=float("inf")), "range_max_m"),
                        (dict(envelope_cutoff_hz=-1.0), "cutoff_hz")):
        with pytest.raises(InputError, match=needle):
            FrontEnd(**bad)
    # the threshold does what it says: a 15 dB rule keeps fewer candidates than the 12 dB default
    rec = point_reflector_recording([PointReflector(1.5, 0.0, 0.0, 0.01), PointReflector(2.5, 30.0, 0.0, 0.001)],
                                    noise_rms=0.01, seed=4)
    weak = [e for e in FrontEnd().process(rec).echoes if e.snr_db < 15.0]
    assert all(e.snr_db >= 15.0 for e in FrontEnd(threshold_db=15.0).process(rec).echoes)
    assert len(FrontEnd(threshold_db=15.0).process(rec).echoes) == len(FrontEnd().process(rec).echoes) - len(weak)


# -- 3D sector grids and direction refinement (issue 12) ------------------------------------------

def test_sector_grid_spacing_and_extent():
    from echomark.dsp.grids import parse_grid, separation_deg

    d = parse_grid("sector:70:40:2.5")
    assert d.kind == "3d" and d.azimuth_deg.min() == -70 and d.azimuth_deg.max() == 70
    assert d.elevation_deg.min() == -40 and d.elevation_deg.max() == 40
    # every point of the sector lies within half a diagonal step of a grid direction
    rng = np.random.default_rng(0)
    az, el = rng.uniform(-70, 70, 400), rng.uniform(-40, 40, 400)
    worst = max(min(separation_deg(a, e, x, y) for x, y in zip(d.azimuth_deg, d.elevation_deg)
                    if abs(y - e) < 3 and abs(x - a) < 6) for a, e in zip(az[:60], el[:60]))
    assert worst <= 2.5 / np.sqrt(2) + 0.05
    with pytest.raises(InputError, match="sector"):
        parse_grid("sector:95:40:2.5")
    with pytest.raises(InputError, match="not understood"):
        parse_grid("sector:70:40")


@pytest.mark.parametrize("grid", ["2d:181", "sector:70:40:5"])
def test_refined_directions_of_isolated_echoes(grid):
    """Point echoes anywhere in view: the refined directions are within 0.3 deg rms of the truth
    (the issue's target) on the 1-deg fan and on a 5-deg sector grid alike."""
    from echomark.dsp.grids import separation_deg
    from echomark.dsp.refine import RefineConfig
    from echomark.simulate.points import PointReflector, point_reflector_recording

    fe = FrontEnd(grid=grid, refine=RefineConfig())
    rng = np.random.default_rng(1)
    errors = []
    for i in range(12):
        az, el, r = rng.uniform(-60, 60), (rng.uniform(-30, 30) if grid.startswith("sector") else 0.0), rng.uniform(1, 4)
        e = fe.process(point_reflector_recording([PointReflector(r, az, el)], noise_rms=1e-3, seed=i)).echoes[0]
        assert abs(e.range_m - r) < 0.01
        errors.append(separation_deg(e.azimuth_deg, e.elevation_deg, az, el))
    assert np.sqrt(np.mean(np.square(errors))) < 0.3 and max(errors) < 0.6


def test_refinement_separates_two_echoes_at_one_range():
    """Two equal point echoes 15 deg apart at one range near the axis: the energyscape's centroids
    are pulled ~0.6 deg toward each other; refined, each is within 0.35 deg."""
    from echomark.dsp.refine import RefineConfig
    from echomark.simulate.points import PointReflector, point_reflector_recording

    rec = point_reflector_recording([PointReflector(2.0, 0.0), PointReflector(2.0, 15.0)], noise_rms=1e-3, seed=1)
    for fe, tol in ((FrontEnd(), 1.0), (FrontEnd(refine=RefineConfig()), 0.35)):
        az = sorted(e.azimuth_deg for e in fe.process(rec).echoes[:2])
        assert abs(az[0] - 0.0) < tol and abs(az[1] - 15.0) < tol


@pytest.mark.parametrize("grid", ["2d:181", "sector:70:40:5"])
def test_clean_finds_an_echo_hidden_by_a_stronger_one_at_its_range(grid):
    """A point echo 15 dB below another, 8 deg from it and 3 cm behind, is no peak of the
    energyscape (it sits on the strong one's main lobe); once the strong one's point spread is
    subtracted it is, at its place. A lone echo gains nothing from CLEAN."""
    from echomark.dsp.clean import CleanConfig
    from echomark.dsp.refine import RefineConfig

    strong, weak = PointReflector(2.0, 0.0, 0.0, 1.0), PointReflector(2.03, 8.0, 0.0, 10 ** (-15 / 20))
    rec = point_reflector_recording([strong, weak], noise_rms=0.01, seed=4)
    plain = FrontEnd(grid=grid, refine=RefineConfig()).process(rec)
    cleaned = FrontEnd(grid=grid, refine=RefineConfig(), clean=CleanConfig()).process(rec)
    assert len(plain.echoes) == 1 and len(cleaned.echoes) == 2
    _match(cleaned.echoes, [strong, weak], tol_r=0.02, tol_deg=3.0)  # the refinement leans 2.6 deg toward the strong one in 2D
    assert cleaned.echoes[0] == plain.echoes[0]  # the strong echo is untouched, and first
    lone = point_reflector_recording([PointReflector(2.0, 20.0, 0.0, 0.5)], noise_rms=0.01, seed=4)
    assert len(FrontEnd(grid=grid, refine=RefineConfig(), clean=CleanConfig()).process(lone).echoes) == 1


def test_clean_config_is_validated():
    from echomark.dsp.clean import CleanConfig

    for bad in (dict(n_echoes=0), dict(n_echoes=2.5), dict(window_m=-1.0), dict(margin_db=float("nan")),
                dict(extra_threshold_db=True)):
        with pytest.raises(InputError, match="CleanConfig"):
            CleanConfig(**bad)
    with pytest.raises(InputError, match="clean must be a CleanConfig"):
        FrontEnd(clean=True)


# -- echoes fitted together, and how much of an echo one direction explains --------------------------
@pytest.mark.parametrize("grid", ["2d:181", "sector:70:40:5"])
def test_plane_wave_fraction_of_a_lone_echo_and_of_two_in_one_window(grid):
    """One point echo is one plane wave across the array: the refinement's fit explains > 95 % of
    its energy. Two equal echoes at one range 15 deg apart share the window: one direction
    explains about half. Without refinement nothing is measured (None)."""
    from echomark.dsp.refine import RefineConfig

    fe = FrontEnd(grid=grid, refine=RefineConfig())
    el = 10.0 if grid.startswith("sector") else 0.0
    lone = fe.process(point_reflector_recording([PointReflector(2.0, 25.0, el)], noise_rms=1e-3, seed=0)).echoes
    assert lone[0].plane_wave_fraction > 0.95
    pair = point_reflector_recording([PointReflector(2.0, 0.0, el), PointReflector(2.0, 15.0, el)], noise_rms=1e-3, seed=0)
    two = fe.process(pair).echoes[:2]
    assert all(0.3 < e.plane_wave_fraction < 0.75 for e in two), [e.plane_wave_fraction for e in two]
    assert FrontEnd(grid=grid).process(pair).echoes[0].plane_wave_fraction is None
    assert lone[0].to_dict()["plane_wave_fraction"] == pytest.approx(lone[0].plane_wave_fraction)


def test_joint_fit_resolves_equal_echoes_far_off_the_axis():
    """Two equal echoes at one range 15 deg apart, 35-60 deg off the axis, where the beam is
    10-17 deg wide: refined one at a time (CLEAN proposing both) each leans up to 4 deg toward
    the other, and the merged lobe between them is the strongest candidate. Fitted together
    (``RefineConfig(joint=JointConfig())``) both are within 0.5 deg and the merged lobe is gone."""
    from echomark.dsp.clean import CleanConfig
    from echomark.dsp.grids import separation_deg
    from echomark.dsp.refine import JointConfig, RefineConfig

    alone = FrontEnd(refine=RefineConfig(), clean=CleanConfig())
    joint = FrontEnd(refine=RefineConfig(joint=JointConfig()), clean=CleanConfig())
    worst_alone = []
    for k, (a, b, r) in enumerate([(38.0, 53.0, 1.0), (-57.0, -42.0, 1.4), (43.0, 58.0, 1.1)]):
        rec = point_reflector_recording([PointReflector(r, a), PointReflector(r, b)], noise_rms=1e-3, seed=k)
        for fe, errs in ((alone, worst_alone), (joint, None)):
            es = fe.process(rec).echoes
            e = [min(separation_deg(x.azimuth_deg, x.elevation_deg, t, 0.0) for x in es) for t in (a, b)]
            if errs is None:
                assert max(e) < 0.5, (a, b, e)
                mid = (a + b) / 2
                assert not any(abs(x.range_m - r) < 0.05 and abs(x.azimuth_deg - mid) < 3 for x in es)
            else:
                errs.append(max(e))
    assert max(worst_alone) > 1.5  # the case is a real one: alone, the fit is biased


@pytest.mark.parametrize("grid", ["2d:181", "sector:70:40:5"])
def test_joint_fit_keeps_a_weak_echo_beside_a_strong_one_and_unbiases_it(grid):
    """CLEAN's case (15 dB weaker, 8 deg away, 3 cm behind): refined alone the weak echo leans
    2-3 deg toward the strong one; fitted together it is within 0.3 deg, the strong one within
    0.1 deg, and neither is taken for a merged lobe."""
    from echomark.dsp.clean import CleanConfig
    from echomark.dsp.refine import JointConfig, RefineConfig

    strong, weak = PointReflector(2.0, 0.0, 0.0, 1.0), PointReflector(2.03, 8.0, 0.0, 10 ** (-15 / 20))
    rec = point_reflector_recording([strong, weak], noise_rms=0.01, seed=4)
    es = FrontEnd(grid=grid, refine=RefineConfig(joint=JointConfig()), clean=CleanConfig()).process(rec).echoes
    assert len(es) == 2
    s, w = _match(es, [strong, weak], tol_r=0.02, tol_deg=0.3)
    assert abs(s.azimuth_deg) < 0.1 and abs(w.azimuth_deg - 8.0) < 0.3
    alone = FrontEnd(grid=grid, refine=RefineConfig(), clean=CleanConfig()).process(rec).echoes
    assert abs(max(e.azimuth_deg for e in alone) - 8.0) > 1.5


def test_joint_config_is_validated():
    from echomark.dsp.refine import JointConfig, RefineConfig

    for bad in (dict(group_deg=0.0), dict(phantom_ratio=2.0), dict(sweeps=0), dict(sweeps=2.5), dict(group_deg=True)):
        with pytest.raises(InputError, match="JointConfig"):
            JointConfig(**bad)
    with pytest.raises(InputError, match="joint must be a JointConfig"):
        RefineConfig(joint=True)


@pytest.mark.parametrize("level_db, apart_deg, behind_m", [(25.0, 10.0, 0.01), (30.0, 12.0, 0.0)])
def test_separate_finds_an_echo_hidden_at_the_strong_one_s_range(level_db, apart_deg, behind_m):
    """A point echo 25-30 dB below another, 10-12 deg from it and at its range (0-1 cm behind),
    is no peak of the energyscape, nor of CLEAN's residual; once the strong echo is subtracted
    from the channels it is, at its place (within 0.3 deg and 5 mm), flagged ``separated``, and
    nothing else appears (no mirrored lobe, no leftover of the strong one)."""
    from echomark.dsp.clean import CleanConfig
    from echomark.dsp.refine import RefineConfig
    from echomark.dsp.separate import SeparateConfig

    strong = PointReflector(2.0, 0.0, 0.0, 1.0)
    weak = PointReflector(2.0 + behind_m, apart_deg, 0.0, 10 ** (-level_db / 20))
    rec = point_reflector_recording([strong, weak], noise_rms=0.01, seed=4)
    grid = "sector:70:40:5"
    plain = FrontEnd(grid=grid, refine=RefineConfig()).process(rec)
    cleaned = FrontEnd(grid=grid, refine=RefineConfig(), clean=CleanConfig()).process(rec)
    separated = FrontEnd(grid=grid, refine=RefineConfig(), separate=SeparateConfig()).process(rec)
    assert len(plain.echoes) == 1 and len(cleaned.echoes) == 1
    assert len(separated.echoes) == 2 and separated.echoes[0] == plain.echoes[0]
    hidden = separated.echoes[1]
    assert hidden.separated and not separated.echoes[0].separated
    assert abs(hidden.range_m - weak.range_m) < 0.005
    assert abs(hidden.azimuth_deg - apart_deg) < 0.3 and abs(hidden.elevation_deg) < 0.3
    # its cochleogram window comes from the residual, where the strong echo is gone
    near_strong = dict(range_m=[2.0], azimuth_deg=[0.0], elevation_deg=[0.0])
    before = np.sum(separated.echo_windows(**near_strong) ** 2)
    from dataclasses import replace

    after = np.sum(separated.echo_windows([replace(hidden, azimuth_deg=0.0, range_m=2.0)]) ** 2)
    assert 10 * np.log10(before / after) > 30
    lone = point_reflector_recording([strong], noise_rms=0.01, seed=4)
    assert len(FrontEnd(grid=grid, refine=RefineConfig(), separate=SeparateConfig()).process(lone).echoes) == 1


def test_separate_learns_the_array_s_mismatch_and_removes_every_echo_to_the_noise():
    """Six point echoes from all over the view on an array whose microphones differ by up to
    +/-2 dB in gain and 0.5 us in lag: the calibration recovers each microphone's gain within
    0.1 dB and lag within 0.05 us (relative to the array's mean), and each echo is removed by
    more than 40 dB; without the calibration (an ideal array assumed) by less than 25 dB."""
    from echomark.dsp.separate import subtract_echoes
    from echomark.dsp.grids import unit_vectors

    pos = ertis_v3d1().positions_m
    fs, c, n = 450e3, 343.0, 16384
    f = np.fft.rfftfreq(n, 1 / fs)
    shape = np.zeros(f.size)
    inside = (f > 25e3) & (f < 80e3)
    shape[inside] = np.hanning(inside.sum() + 2)[1:-1]
    rng = np.random.default_rng(3)
    gain_db, lag_s = rng.uniform(-2, 2, len(pos)), rng.uniform(-0.5e-6, 0.5e-6, len(pos))
    ranges = np.array([1.0, 1.6, 2.2, 2.9, 3.5, 4.2])
    units = unit_vectors(rng.uniform(-60, 60, 6), rng.uniform(-30, 30, 6))
    spec = np.zeros((len(pos), f.size), complex)
    for k, (r, u) in enumerate(zip(ranges, units)):
        lead = (r - np.linalg.norm(r * u - pos, axis=1)) / c - lag_s
        spec += 10 ** (-k / 10) * shape * np.exp(-2j * np.pi * f * (2 * r / c - lead[:, None]))
    x = np.fft.irfft(spec * 10 ** (gain_db[:, None] / 20), n)
    kw = dict(fs_hz=fs, speed_of_sound_m_s=c, band_hz=(25e3, 80e3), ranges_m=ranges, units=units)
    _, removed, (lag_cal, gain_cal) = subtract_echoes(x, pos, **kw)
    assert removed.min() > 40
    relative = gain_db - np.mean(gain_db)
    assert np.max(np.abs(20 * np.log10(gain_cal / np.exp(np.mean(np.log(gain_cal)))) - relative)) < 0.1
    lag_error = -lag_s - lag_cal  # a lag that makes a microphone late is a negative lead
    assert np.max(np.abs(lag_error - np.mean(lag_error))) < 0.05e-6
    _, ideal, _ = subtract_echoes(x, pos, calibration=(np.zeros(len(pos)), np.ones(len(pos))), **kw)
    assert ideal.max() < 25


def test_separate_config_is_validated():
    from echomark.dsp.refine import JointConfig, RefineConfig
    from echomark.dsp.separate import SeparateConfig

    for bad in (dict(n_echoes=0), dict(half_window_s=-1.0), dict(passes=2.5), dict(depth_db=float("nan")),
                dict(iterations=True)):
        with pytest.raises(InputError, match="SeparateConfig"):
            SeparateConfig(**bad)
    with pytest.raises(InputError, match="separate must be a SeparateConfig"):
        FrontEnd(separate=True)
    with pytest.raises(InputError, match="joint and separate"):
        FrontEnd(refine=RefineConfig(joint=JointConfig()), separate=SeparateConfig())
    with pytest.raises(InputError, match="no residual"):
        FrontEnd().process(point_reflector_recording([PointReflector(2.0, 0.0)])).steer(0.0, residual=True)


def test_separate_with_a_dead_microphone_left_out():
    """A dead channel left out of beamforming (``exclude_bad_channels``) is silent in the
    channels the subtraction fits: no division by its zero gain, and the hidden echo is found."""
    from echomark.dsp.refine import RefineConfig
    from echomark.dsp.separate import SeparateConfig
    from echomark.sensor import Recording

    strong, weak = PointReflector(2.0, 0.0, 0.0, 0.2), PointReflector(2.01, 10.0, 0.0, 0.2 * 10 ** (-25 / 20))
    rec = point_reflector_recording([strong, weak], noise_rms=0.002, seed=4)  # below full scale: no channel clips
    signals = rec.signals.copy()
    signals[5] = 0.0
    dead = Recording(signals, rec.fs_hz, rec.geometry, rec.call, rec.temperature_c)
    res = FrontEnd(grid="sector:70:40:5", refine=RefineConfig(), exclude_bad_channels=True,
                   separate=SeparateConfig()).process(dead)
    assert res.excluded_channels == (5,)
    assert [e.separated for e in res.echoes] == [False, True]
    assert abs(res.echoes[1].azimuth_deg - 10.0) < 0.5
    assert np.all(np.isfinite(res.cochleograms(res.echoes)))


def test_separate_on_recordings_with_nothing_to_separate_or_much_wrong():
    """Noise alone, a clipped strong echo, all but three channels dead (left out): the separated
    front end runs, reports finite echoes and cochleograms, and separates nothing out of noise."""
    from echomark.dsp.refine import RefineConfig
    from echomark.dsp.separate import SeparateConfig
    from echomark.sensor import Recording

    rng = np.random.default_rng(0)
    kw = dict(grid="sector:70:40:5", refine=RefineConfig(), separate=SeparateConfig())
    noise = Recording((rng.standard_normal((32, 16384)) * 1e-3).astype(np.float32), 450e3)
    assert not any(e.separated for e in FrontEnd(**kw).process(noise).echoes)
    loud = point_reflector_recording([PointReflector(1.5, 20.0, 10.0, 50.0)], noise_rms=1e-3, seed=1)
    clipped = Recording(np.clip(loud.signals, -1, 1), loud.fs_hz, loud.geometry, loud.call, loud.temperature_c)
    few = loud.signals.copy() * 0.01
    few[3:] = 0.0
    few = Recording(few, loud.fs_hz, loud.geometry, loud.call, loud.temperature_c)
    for rec, fe in ((clipped, FrontEnd(**kw)), (few, FrontEnd(exclude_bad_channels=True, **kw))):
        res = fe.process(rec)
        assert res.echoes and all(np.isfinite([e.range_m, e.azimuth_deg, e.elevation_deg, e.snr_db]).all()
                                  for e in res.echoes)
        assert np.all(np.isfinite(res.cochleograms(res.echoes)))
