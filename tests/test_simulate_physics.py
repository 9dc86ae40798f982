"""The physical-optics engine against textbook solutions, and the landmark geometry."""

import numpy as np
import pytest
from scipy.special import j1

from echomark.errors import InputError
from echomark.sensor.call import speed_of_sound
from echomark.simulate import (Dish, Scatterer, absorption_db_per_m, backscatter_far_field, bistatic_near_field, disk,
                               rigid_sphere_backscatter, sphere)
from echomark.simulate.surfaces import Surface

C = speed_of_sound(20.0)


def test_iso_9613_1_table_values():
    # ISO 9613-1 Table 1 (20 degC, 50 % RH, 101.325 kPa), dB/km
    f = np.array([125.0, 500.0, 1000.0, 8000.0])
    table = np.array([0.44, 2.73, 4.66, 105.0])
    got = absorption_db_per_m(f) * 1e3
    assert np.allclose(got, table, rtol=0.01, atol=0.006)
    # ultrasound rises steeply: the 25-80 kHz call loses 1.5-5 dB over a 3 m round trip
    assert 0.6 < absorption_db_per_m(25e3) < 0.9 and 2.2 < absorption_db_per_m(80e3) < 3.0
    with pytest.raises(InputError):
        absorption_db_per_m(1e3, humidity_pct=120)


def test_modal_series_tends_to_geometric_limit():
    assert abs(rigid_sphere_backscatter(400.0, 0.1)[0]) == pytest.approx(0.05, rel=0.01)
    # Rayleigh regime: |f| = (7/3)... k^2 a^3 / ... -> grows as (ka)^2 below ka = 1
    lo = np.abs(rigid_sphere_backscatter(np.array([0.05, 0.1]), 1.0))
    assert lo[1] / lo[0] == pytest.approx(4.0, rel=0.02)


def test_po_sphere_within_1_db_rms_of_the_exact_series_for_ka_10_to_50():
    a = 0.05
    ka = np.linspace(10, 50, 9)
    scat = Scatterer.from_surface(sphere(a, n_theta=300, n_phi=600))
    po = backscatter_far_field(scat, ka * C / (2 * np.pi * a), [1.0, 0, 0], orders=1)
    err = 20 * np.log10(np.abs(po)) - 20 * np.log10(np.abs(rigid_sphere_backscatter(ka, a)))
    assert np.sqrt(np.mean(err**2)) < 1.0
    assert np.all(np.abs(err) < 2.0)


@pytest.mark.parametrize("angle_deg", [0.0, 5.0, 10.0, 20.0])
def test_po_disk_within_0_1_db_of_the_analytic_po_result(angle_deg):
    a, f = 0.03, 50e3
    k = 2 * np.pi * f / C
    scat = Scatterer.from_surface(disk(a, n_rings=100, n_phi=400))
    th = np.deg2rad(angle_deg)
    got = backscatter_far_field(scat, [f], [np.cos(th), np.sin(th), 0.0], orders=1)[0]
    x = 2 * k * a * np.sin(th)
    analytic = k * a**2 / 2 * np.cos(th) * (1.0 if x == 0 else abs(2 * j1(x) / x))
    assert 20 * np.log10(abs(got)) == pytest.approx(20 * np.log10(analytic), abs=0.1)


def test_disk_near_field_matches_the_closed_form_image_plus_edge_term():
    # point source and receiver together on the axis of a rigid disk (radius b) at height d: PO
    # integrates in closed form to exp(-2jkd)/(2d) - d exp(-2jkR)/(2 R^2), R = sqrt(d^2 + b^2):
    # the image source of an infinite plane plus the edge's contribution
    d, b, f = 0.5, 0.4, 40e3
    k = 2 * np.pi * f / C
    scat = Scatterer.from_surface(disk(b, n_rings=800, n_phi=720))  # rings of 0.5 mm: < 0.5 rad of phase each
    p = bistatic_near_field(scat, [f], [d, 0, 0], [[d, 0, 0]], orders=1, absorption=False)[0, 0]
    R = np.hypot(d, b)
    ref = np.exp(-2j * k * d) / (2 * d) - d * np.exp(-2j * k * R) / (2 * R**2)
    assert abs(p - ref) < 0.005 * abs(ref)


def test_echo_level_follows_spreading_plus_absorption():
    scat = Scatterer.from_surface(disk(0.01, n_rings=20, n_phi=80))
    f = 40e3
    r = np.array([1.0, 2.0, 4.0])
    p = [abs(bistatic_near_field(scat, [f], [ri, 0, 0], [[ri, 0, 0]], orders=1)[0, 0]) for ri in r]
    alpha = absorption_db_per_m(f)
    for i in (1, 2):
        expected = -40 * np.log10(r[i] / r[0]) - alpha * 2 * (r[i] - r[0])
        assert 20 * np.log10(p[i] / p[0]) == pytest.approx(expected, abs=0.1)


def test_reciprocity_for_the_dish():
    # swapping emitter and microphone (2 cm apart, as on the sensor) changes the echo by < 0.2 dB;
    # Kirchhoff PO is reciprocal only to first order in the bistatic angle
    scat = Dish.paper(15, backplate=None).scatterer()
    a, b = np.array([1.2, 0.35, 0.0]), np.array([1.2, 0.37, 0.0])
    f = [35e3, 60e3]
    ab = bistatic_near_field(scat, f, a, [b], orders=3)[:, 0]
    ba = bistatic_near_field(scat, f, b, [a], orders=3)[:, 0]
    assert np.allclose(20 * np.log10(np.abs(ab)), 20 * np.log10(np.abs(ba)), atol=0.2)
    assert np.allclose(np.angle(ab / ba), 0, atol=0.05)


def test_dish_geometry_reading_of_the_cut_factor():
    d = Dish.paper(30)
    assert d.depth_m == pytest.approx(0.66 * 0.030)
    assert np.rad2deg(d.opening_half_angle_rad) == pytest.approx(70.12, abs=0.01)
    assert d.opening_radius_m / d.radius_m == pytest.approx(0.9404, abs=1e-4)
    s = d.surface(element_m=1.5e-3)
    inner = s.select(s.part == 0)
    # the interior is the cap's area 2 pi R h; its normals point at the sphere centre
    assert inner.areas.sum() == pytest.approx(2 * np.pi * d.radius_m * d.depth_m, rel=0.01)
    to_centre = np.array([d.sphere_centre_x_m, 0, 0]) - inner.centroids
    assert np.all(np.einsum("ij,ij->i", inner.normals, to_centre) > 0)


@pytest.mark.parametrize("kwargs, needle", [
    (dict(radius_m=0.02, cut=0.0), "cut factor"),
    (dict(radius_m=0.02, cut=1.2), "cut factor"),
    (dict(radius_m=-0.01), "positive"),
    (dict(radius_m=0.02, shell_thickness_m=-1e-3), "negative"),
    (dict(radius_m=0.02, backplate="hexagon"), "backplate"),
])
def test_impossible_dishes_are_refused(kwargs, needle):
    with pytest.raises(InputError, match=needle):
        Dish(**kwargs)


def test_stl_export_round_trip(tmp_path):
    s = Dish.paper(10).surface(element_m=1.5e-3)
    s.export(tmp_path / "dish.stl")
    back = Surface.load(tmp_path / "dish.stl")
    assert back.areas.sum() == pytest.approx(s.areas.sum(), rel=1e-5)
    (tmp_path / "bad.stl").write_text("solid nonsense\nthis is not a mesh\n")
    with pytest.raises(InputError, match="bad.stl"):
        Surface.load(tmp_path / "bad.stl")


def test_multiple_reflections_make_the_dish_a_retro_reflector():
    # single-order PO misses most of a deep dish's echo (the internal reflections), and at 30 deg
    # it misses even more: the retro-reflection is what carries the echo off axis
    scat = Dish.paper(20, backplate=None).scatterer()
    f = np.linspace(30e3, 80e3, 6)
    one = 20 * np.log10(np.abs(backscatter_far_field(scat, f, [1.0, 0, 0], orders=1)))
    three = 20 * np.log10(np.abs(backscatter_far_field(scat, f, [1.0, 0, 0], orders=3)))
    assert np.median(three - one) > 8.0
    th = np.deg2rad(30)
    u = [np.cos(th), np.sin(th), 0]
    one30 = 20 * np.log10(np.abs(backscatter_far_field(scat, f, u, orders=1)))
    three30 = 20 * np.log10(np.abs(backscatter_far_field(scat, f, u, orders=3)))
    assert np.median(three30 - one30) > 8.0


def test_dense_and_body_of_revolution_coupling_agree():
    # the same dish interior through the generic dense kernel and through the FFT over sectors
    from echomark.simulate.po import Cavity

    bor = Dish.paper(10, backplate=None).scatterer(element_m=1.5e-3)
    dense = Scatterer(bor.centroids, bor.normals, bor.areas, bor.part, [Cavity(bor.cavities[0].index)],
                      bor.visibility)
    f = [30e3, 60e3]
    a = backscatter_far_field(bor, f, [1.0, 0, 0], orders=3)
    b = backscatter_far_field(dense, f, [1.0, 0, 0], orders=3)
    assert np.allclose(a, b, rtol=1e-6)
    assert np.all(np.abs(a) > 1.5 * np.abs(backscatter_far_field(bor, f, [1.0, 0, 0], orders=1)))


def test_propagation_factor_is_delay_absorption_and_spreading():
    from echomark.simulate.propagation import propagation_factor

    f, d = np.array([30e3, 60e3]), 2.5
    p = propagation_factor(f, d, temperature_c=25.0, humidity_pct=40.0)
    alpha = absorption_db_per_m(f, temperature_c=25.0, humidity_pct=40.0)
    assert np.allclose(np.abs(p), 10 ** (-alpha * d / 20) / d)
    assert np.allclose(np.angle(p * np.exp(2j * np.pi * f * d / speed_of_sound(25.0))), 0, atol=1e-9)
    with pytest.raises(InputError):
        propagation_factor(f, 0.0)
