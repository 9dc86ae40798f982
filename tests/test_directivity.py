"""The sensor's directivity model and the front end's equaliser."""

import numpy as np
import pytest

from echomark.errors import InputError
from echomark.frontend import FrontEnd
from echomark.sensor.directivity import Directivity, piston_directivity
from echomark.simulate import SensorModel
from echomark.simulate.scene import Scene, render


def test_piston_matches_its_bessel_form_and_first_null():
    from scipy.special import j1

    x = np.linspace(0.1, 20, 50)
    assert np.allclose(piston_directivity(x, 1.0), 2 * j1(x) / x, atol=2e-5)
    # the first null of 2 J1(x)/x is at x = 3.8317: a 5 mm piston at 80 kHz has it at 31.5 deg (343 m/s)
    ka = 2 * np.pi * 80e3 / 343.0 * 0.005
    theta = np.rad2deg(np.arcsin(3.8317 / ka))
    assert 31.0 < theta < 32.0
    assert abs(Directivity().two_way([80e3], [[np.cos(np.deg2rad(theta)), np.sin(np.deg2rad(theta)), 0]],
                                     speed_of_sound_m_s=343.0)[0, 0]) < 1e-3


def test_equaliser_inverts_where_the_beam_is_strong_and_is_capped_near_nulls():
    d = Directivity(max_gain_db=20)
    f = np.linspace(20e3, 85e3, 200)
    u = [[np.cos(np.deg2rad(a)), np.sin(np.deg2rad(a)), 0.0] for a in (0, 15, 30, 45, 60)]
    g, e = d.two_way(f, u, speed_of_sound_m_s=343.0), d.equaliser(f, u, speed_of_sound_m_s=343.0)
    strong = np.abs(g) > 0.5
    assert np.allclose((g * e)[strong], 1.0, atol=0.02)  # b^2 = 0.0025 against D^2 >= 0.25
    assert np.allclose(e[0], 1.0, atol=1e-6)  # on the axis nothing changes
    b = 0.05  # 20 dB is the cap: the peak of (1 + b^2) D / (D^2 + b^2) is (1 + b^2) / (2 b)
    assert 9.0 < np.abs(e).max() <= (1 + b**2) / (2 * b) + 1e-4
    # behind the baffle nothing is heard and nothing is boosted
    assert np.all(d.equaliser(f, [[-0.5, 0.8, 0.0]], speed_of_sound_m_s=343.0) == 0)


@pytest.mark.parametrize("bad", [dict(emitter_radius_m=-1e-3), dict(max_gain_db=float("nan")),
                                 dict(mic_port_radius_m=True)])
def test_bad_directivity_is_refused(bad):
    with pytest.raises(InputError, match="Directivity"):
        Directivity(**bad)
    with pytest.raises(InputError, match="equaliser must be a Directivity"):
        FrontEnd(equaliser="piston")


def _point_scene(azimuth_deg: float) -> Scene:
    """A lone flat-spectrum point scatterer 1.5 m from the sensor in a huge, dead room."""
    a = np.deg2rad(azimuth_deg)
    s_pos = np.array([5.0, 10.0, 4.0])
    p = s_pos + 1.5 * np.array([np.cos(a), np.sin(a), 0.0])
    return Scene(seed=3, room_m=(30.0, 20.0, 8.0), wall_reflection=0.0, sensor_position_m=tuple(s_pos),
                 sensor_yaw_deg=0.0, sensor_pitch_deg=0.0, temperature_c=20.0, humidity_pct=50.0,
                 source_level_db=105.0, landmark=None, mount=dict(head_m=[29.0, 19.0, 0.1], head_radius_m=0.001,
                                                                  head_length_m=0.002),
                 clutter=[dict(kind="point", position_m=p.tolist(), amplitude_m=0.01, exponent=0.0, phase=0.0)])


def test_equalised_off_axis_echo_has_the_on_axis_spectrum():
    """A point echo 25 deg off the axis, equalised, has the spectrum of the same echo on the axis
    (median 0.5 dB, at most 2 dB, over 30-70 kHz, where the matched call has its energy and the beam is within 12 dB of its peak); unequalised its top
    octave is 6-15 dB down."""
    sensor = SensorModel(gain_mismatch_db=0.0, delay_mismatch_s=0.0)
    spectra = {}
    for az in (0.0, 25.0):
        rec = render(_point_scene(az), sensor)
        for eq in (None, sensor.directivity()):
            fe = FrontEnd.for_recording(rec, equaliser=eq)
            res = fe.process(rec)
            w = res.echo_window(range_m=1.5, azimuth_deg=az)
            spectra[az, eq is not None] = np.abs(np.fft.rfft(w, 4096))
    f = np.fft.rfftfreq(4096, 1 / 450e3)
    d = sensor.directivity().two_way(f, [[np.cos(np.deg2rad(25)), np.sin(np.deg2rad(25)), 0]],
                                      speed_of_sound_m_s=343.2)[0]
    band = (f > 30e3) & (f < 70e3) & (np.abs(d) > 0.25)  # where the matched call has its energy
    db = lambda x: 20 * np.log10(x[band])  # noqa: E731
    on_axis = db(spectra[0.0, False])
    assert np.allclose(db(spectra[0.0, True]), on_axis, atol=1e-3)  # the axis: unchanged
    error = np.abs(db(spectra[25.0, True]) - on_axis)
    assert np.median(error) < 0.5 and error.max() < 2.0  # the fine ripple: noise and clutter-free residue
    assert np.median(np.abs(db(spectra[25.0, False]) - on_axis)) > 3.0
    top = band & (f > 60e3)
    assert np.median(20 * np.log10(spectra[0.0, False][top] / spectra[25.0, False][top])) > 6.0
