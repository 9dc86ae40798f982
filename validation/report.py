"""The simulator's physics against independent solutions; writes docs/validation.md and a JSON.

    python validation/report.py            # a few minutes on two cores

1. rigid sphere: PO vs the exact modal series, ka 1-50;
2. flat disk: PO vs the analytic PO result (on and off axis);
3. concave caps R = 10, 20 mm: iterated PO (1 and 3 orders) vs the bempp-cl BEM reference in
   validation/bem_reference.json (made by validation/bem_caps.py);
4. the precomputed tables (monostatic near-field backscatter over range, interpolated, with exact
   per-microphone paths) vs the direct computation with every element-to-microphone distance, at
   1.2 m and 2.5 m (between the table's ranges).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.special import j1

from echomark.sensor.call import speed_of_sound
from echomark.sensor.geometry import ertis_v3d1
from echomark.simulate import Dish, Scatterer, backscatter_far_field, bistatic_near_field, disk, sphere
from echomark.simulate.sphere import rigid_sphere_backscatter
from echomark.simulate.tables import dish_table

C = speed_of_sound(20.0)
ROOT = Path(__file__).resolve().parents[1]


def db(x):
    return 20 * np.log10(np.abs(x))


def sphere_rows():
    a = 0.05
    ka = np.array([1, 2, 3, 5, 7, 10, 15, 20, 30, 40, 50.0])
    scat = Scatterer.from_surface(sphere(a, n_theta=300, n_phi=600))
    po = backscatter_far_field(scat, ka * C / (2 * np.pi * a), [1.0, 0, 0], orders=1)
    ex = rigid_sphere_backscatter(ka, a)
    return [dict(ka=float(k), po_db=float(p), exact_db=float(e), error_db=float(p - e))
            for k, p, e in zip(ka, db(po / a), db(ex / a))]


def disk_rows():
    a, f = 0.03, 50e3
    k = 2 * np.pi * f / C
    scat = Scatterer.from_surface(disk(a, n_rings=100, n_phi=400))
    rows = []
    for ang in (0, 5, 10, 20, 30):
        th = np.deg2rad(ang)
        got = backscatter_far_field(scat, [f], [np.cos(th), np.sin(th), 0.0], orders=1)[0]
        x = 2 * k * a * np.sin(th)
        ana = k * a**2 / 2 * np.cos(th) * (1.0 if x == 0 else abs(2 * j1(x) / x))
        rows.append(dict(angle_deg=ang, po_db=float(db(got)), analytic_db=float(db(ana)), error_db=float(db(got) - db(ana))))
    return rows


def bem_rows():
    """BEM references from every validation/bem_reference*.json, merged per radius and angle."""
    merged = {}
    for path in sorted((ROOT / "validation").glob("bem_reference*.json")):
        ref = json.loads(path.read_text())
        for r, cap in ref["caps"].items():
            for j, ang in enumerate(ref["incidence_deg"]):
                m = merged.setdefault((float(r), float(ang)), dict(freqs=[], ts=[], meshes=set(), elements=set()))
                m["freqs"] += ref["freqs_hz"]
                m["ts"] += [row[j] for row in cap["ts_db"]]
                m["meshes"].add(f"{cap['mesh']} ({cap['n_triangles']} triangles)")
                m["elements"].add(round(ref["element_m"] * 1e3, 2))
    rows = []
    for (r, ang), m in sorted(merged.items()):
        order = np.argsort(m["freqs"])
        freqs, bem = np.array(m["freqs"])[order], np.array(m["ts"])[order]
        scat = Dish.paper(r, backplate=None).scatterer(element_m=1.0e-3)
        th = np.deg2rad(ang)
        u = [np.cos(th), np.sin(th), 0.0]
        for orders in (1, 3):
            po = db(backscatter_far_field(scat, freqs, u, orders=orders))
            err = po - bem
            rows.append(dict(radius_mm=r, incidence_deg=ang, orders=orders, bem_element_mm=sorted(m["elements"]),
                             bem_meshes=sorted(m["meshes"]), rms_error_db=float(np.sqrt(np.mean(err**2))),
                             mean_error_db=float(np.mean(err)),
                             per_freq=[dict(freq_hz=float(f), bem_db=float(b), po_db=float(p))
                                       for f, b, p in zip(freqs, bem, po)]))
    return rows or None


def table_rows():
    g = ertis_v3d1()
    rows = []
    freqs = np.array([30e3, 45e3, 60e3, 75e3])
    for radius in (20, 30):
        dish = Dish.paper(radius)
        scat = dish.scatterer()
        table = dish_table(dish)
        for rng in (1.2, 2.5):
            for gamma in (0.0, 30.0):
                # the array at distance rng on the x axis facing the dish; the dish turned by gamma
                R = np.array([[np.cos(np.deg2rad(gamma)), np.sin(np.deg2rad(gamma)), 0],
                              [-np.sin(np.deg2rad(gamma)), np.cos(np.deg2rad(gamma)), 0], [0, 0, 1.0]])
                flip = np.array([[-1.0, 0, 0], [0, -1, 0], [0, 0, 1]])  # the sensor looks back along -x
                mics = (np.array([rng, 0, 0]) + g.positions_m @ flip.T) @ R.T
                emitter = np.array([rng, 0, 0]) @ R.T
                direct = bistatic_near_field(scat, freqs, emitter, mics, orders=3)
                d_e = np.linalg.norm(emitter)
                d_m = np.linalg.norm(mics, axis=1)
                from echomark.simulate.propagation import absorption_db_per_m

                a = absorption_db_per_m(freqs)[:, None] / 8.686
                k = 2 * np.pi * freqs[:, None] / C
                f_tab = np.stack([table([f], gamma, range_m=rng)[0] for f in freqs])[:, None]
                synth = f_tab * np.exp(-(1j * k + a) * (d_e + d_m[None, :])) / (d_e * d_m[None, :])
                err = db(synth) - db(direct)
                ph = np.angle(synth / direct)
                rows.append(dict(radius_mm=radius, range_m=rng, orientation_deg=gamma,
                                 rms_level_error_db=float(np.sqrt(np.mean(err**2))),
                                 rms_phase_error_deg=float(np.rad2deg(np.sqrt(np.mean(ph**2))))))
    return rows


def main():
    res = dict(sphere=sphere_rows(), disk=disk_rows(), bem=bem_rows(), tables=table_rows())
    (ROOT / "validation" / "validation_results.json").write_text(json.dumps(res, indent=1))
    lines = ["# Simulator validation", "",
             "Made by `python validation/report.py` (the BEM reference by `validation/bem_caps.py`, bempp-cl).",
             "Target strength in dB re 1 m, far-field backscatter; PO = echomark's physical optics.", "",
             "## Rigid sphere: PO vs the exact modal series (TS re a, i.e. 20 log10 |f| / a)", "",
             "| ka | PO | exact | error |", "|---|---|---|---|"]
    lines += [f"| {r['ka']:g} | {r['po_db']:.2f} | {r['exact_db']:.2f} | {r['error_db']:+.2f} |" for r in res["sphere"]]
    hi = [r["error_db"] for r in res["sphere"] if 10 <= r["ka"] <= 50]
    lines += ["", f"RMS error for ka 10-50: {np.sqrt(np.mean(np.square(hi))):.2f} dB (target 1 dB).", "",
              "## Flat disk (a = 30 mm, 50 kHz): PO vs the analytic PO result", "",
              "| angle (deg) | PO | analytic | error |", "|---|---|---|---|"]
    lines += [f"| {r['angle_deg']} | {r['po_db']:.2f} | {r['analytic_db']:.2f} | {r['error_db']:+.3f} |" for r in res["disk"]]
    if res["bem"]:
        lines += ["", "## Concave caps vs full-wave BEM (bempp-cl), 20-50 kHz", "",
                  "| R (mm) | incidence (deg) | PO orders | RMS error (dB) | mean error (dB) |", "|---|---|---|---|---|"]
        lines += [f"| {r['radius_mm']:g} | {r['incidence_deg']:g} | {r['orders']} | {r['rms_error_db']:.2f} | "
                  f"{r['mean_error_db']:+.2f} |" for r in res["bem"]]
        lines += ["", "Per frequency (BEM / PO 3 orders):", ""]
        for r in res["bem"]:
            if r["orders"] == 3:
                vals = ", ".join(f"{p['freq_hz'] / 1e3:g} kHz {p['bem_db']:.1f}/{p['po_db']:.1f}" for p in r["per_freq"])
                lines.append(f"- R {r['radius_mm']:g} mm, {r['incidence_deg']:g} deg: {vals}")
    lines += ["", "## Tables (near field over range + exact paths) vs direct near-field PO, per microphone", "",
              "| R (mm) | range (m) | orientation (deg) | RMS level error (dB) | RMS phase error (deg) |",
              "|---|---|---|---|---|"]
    lines += [f"| {r['radius_mm']} | {r['range_m']} | {r['orientation_deg']:g} | {r['rms_level_error_db']:.2f} | "
              f"{r['rms_phase_error_deg']:.1f} |" for r in res["tables"]]
    (ROOT / "docs").mkdir(exist_ok=True)
    (ROOT / "docs" / "validation.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
