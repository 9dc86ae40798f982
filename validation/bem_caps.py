"""Full-wave reference for the dish caps: rigid-body BEM (bempp-cl), Burton-Miller formulation.

    python -m venv .venv-bem && .venv-bem/bin/pip install bempp-cl trimesh -e .
    .venv-bem/bin/python validation/bem_caps.py --out validation/bem_reference.json [--radii 10,20]

bempp-cl is a validation extra, never a runtime dependency. For each cap (the paper's geometry,
no backplate: interior, tapered rim and outer shell of ``Dish.paper(R, backplate=None)``, the
exact mesh written beside the results as STL) and frequency, the total surface field u of a unit
plane wave solves

    (1/2 I - K + eta W) u = u_inc + eta du_inc/dn,   eta = i / k     (sound-hard, no spurious modes)

and the far-field backscatter amplitude is f = D_ff u (bempp's far-field double layer), so
TS = 20 log10 |f| in dB re 1 m, comparable to ``echomark ts --no-backplate``. ``--check-sphere``
first reproduces the rigid sphere's modal series, to validate the set-up.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def solve_backscatter(vertices, faces, freqs_hz, directions, c=343.2):
    import bempp_cl.api as bempp
    from bempp_cl.api.operators.boundary import helmholtz, sparse
    from bempp_cl.api.operators.far_field import helmholtz as helmholtz_ff

    grid = bempp.Grid(np.asarray(vertices, dtype=np.float64).T, np.asarray(faces, dtype=np.uint32).T)
    space = bempp.function_space(grid, "P", 1)
    out = np.empty((len(freqs_hz), len(directions)), np.complex128)
    for i, f in enumerate(freqs_hz):
        k = 2 * np.pi * f / c
        eta = 1j / k
        ident = sparse.identity(space, space, space)
        dlp = helmholtz.double_layer(space, space, space, k)
        hyp = helmholtz.hypersingular(space, space, space, k)
        lhs = (0.5 * ident - dlp + eta * hyp).weak_form()
        A = np.asarray(lhs.to_dense()) if hasattr(lhs, "to_dense") else np.asarray(lhs.A)
        for j, d in enumerate(directions):
            prop = -np.asarray(d, dtype=np.float64)  # the wave travels toward -d, from the sensor
            prop = prop / np.linalg.norm(prop)

            g = bempp.GridFunction(space, fun=_rhs(bempp, k, prop, eta), dual_space=space)
            u = np.linalg.solve(A, g.projections(space))
            sol = bempp.GridFunction(space, coefficients=u)
            pts = np.asarray(d, dtype=np.float64).reshape(3, 1) / np.linalg.norm(d)
            ff = helmholtz_ff.double_layer(space, pts, k)
            out[i, j] = (ff * sol)[0, 0]
        print(f"  {f / 1e3:.1f} kHz done", flush=True)
    return out


def _rhs(bempp, k, prop, eta):
    @bempp.complex_callable(jit=False)
    def rhs_fun(x, n, domain_index, result):
        ph = np.exp(1j * k * (prop[0] * x[0] + prop[1] * x[1] + prop[2] * x[2]))
        dn = 1j * k * (prop[0] * n[0] + prop[1] * n[1] + prop[2] * n[2]) * ph
        result[0] = ph + eta * dn

    return rhs_fun


def closed_cap_mesh(radius_mm: float, element_m: float):
    import trimesh

    from echomark.simulate.landmarks import Dish

    dish = Dish.paper(radius_mm, backplate=None)
    s = dish.surface(element_m=element_m)
    mesh = trimesh.Trimesh(s.vertices, s.faces, process=True)
    mesh.merge_vertices()
    mesh.remove_unreferenced_vertices()
    if not mesh.is_watertight:
        raise RuntimeError("cap mesh is not watertight")
    if mesh.volume < 0:
        mesh.invert()
    return dish, mesh


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--radii", default="10,20")
    ap.add_argument("--freq-khz", default="20,25,30,35,40,45,50")
    ap.add_argument("--incidence-deg", default="0,30")
    ap.add_argument("--element-mm", type=float, default=0.0, help="default lambda/8 at the top frequency")
    ap.add_argument("--check-sphere", action="store_true")
    ap.add_argument("--out", default="validation/bem_reference.json")
    args = ap.parse_args(argv)
    freqs = np.array([float(v) for v in args.freq_khz.split(",")]) * 1e3
    angles = [float(v) for v in args.incidence_deg.split(",")]
    dirs = [(np.cos(np.deg2rad(a)), np.sin(np.deg2rad(a)), 0.0) for a in angles]
    element = args.element_mm * 1e-3 or 343.2 / freqs.max() / 8
    if args.check_sphere:
        import trimesh

        from echomark.simulate.sphere import rigid_sphere_backscatter

        a = 0.01
        sph = trimesh.creation.icosphere(subdivisions=4, radius=a)
        ka = np.array([2.0, 5.0])
        f_bem = solve_backscatter(sph.vertices, sph.faces, ka * 343.2 / (2 * np.pi * a), [(1.0, 0, 0)])[:, 0]
        exact = rigid_sphere_backscatter(ka, a)
        print("sphere check, TS dB (BEM, exact):", list(zip(20 * np.log10(np.abs(f_bem)), 20 * np.log10(np.abs(exact)))))
    results = dict(method="bempp-cl Burton-Miller, P1, dense LU", element_m=element, freqs_hz=freqs.tolist(),
                   incidence_deg=angles, caps={})
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for r in (float(v) for v in args.radii.split(",")):
        dish, mesh = closed_cap_mesh(r, element)
        stl = out.with_name(f"bem_cap_R{r:g}mm.stl")
        mesh.export(str(stl))
        print(f"R = {r} mm: {len(mesh.faces)} triangles, {len(mesh.vertices)} vertices", flush=True)
        t = time.time()
        f = solve_backscatter(mesh.vertices, mesh.faces, freqs, dirs)
        results["caps"][f"{r:g}"] = dict(dish=dish.to_dict(), mesh=stl.name, n_triangles=int(len(mesh.faces)),
                                         seconds=time.time() - t, ts_db=(20 * np.log10(np.abs(f))).tolist(),
                                         f_re=f.real.tolist(), f_im=f.imag.tolist())
        out.write_text(json.dumps(results, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
