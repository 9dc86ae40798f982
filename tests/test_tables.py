"""Backscatter tables: computed once, stored under the cache key, read back; the bundled ones are found."""

import numpy as np

from echomark.simulate import tables
from echomark.simulate.landmarks import PAPER_RADII_MM, Dish


def test_a_table_is_computed_once_then_read_from_the_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("ECHOMARK_CACHE", str(tmp_path))
    freqs = np.array([30e3, 50e3, 70e3])
    angles = np.array([0.0, 45.0, 90.0])
    t1 = tables.cylinder_table(0.011, 0.05, freqs_hz=freqs, angles_deg=angles)
    files = list((tmp_path / "tables").glob("cylinder-*.npz"))
    assert len(files) == 1 and t1.f.shape == (3, 3)
    # broadside (90 deg) echo of a cylinder segment is far stronger than end-on at 45 deg
    assert np.all(np.abs(t1.f[:, 2]) > 3 * np.abs(t1.f[:, 1]))
    tables._LOADED.clear()
    t2 = tables.cylinder_table(0.011, 0.05, freqs_hz=freqs, angles_deg=angles)
    assert np.array_equal(t1.f, t2.f) and tables.loaded_table_files()[files[0].name] == files[0]
    # another input, another key
    tables.cylinder_table(0.011, 0.06, freqs_hz=freqs, angles_deg=angles)
    assert len(list((tmp_path / "tables").glob("cylinder-*.npz"))) == 2


def test_every_paper_dish_table_is_bundled(tmp_path, monkeypatch):
    monkeypatch.setenv("ECHOMARK_CACHE", str(tmp_path))  # an empty cache: only the bundle can answer
    tables._LOADED.clear()
    for r in PAPER_RADII_MM:
        t = tables.dish_table(Dish.paper(r))
        assert t.ranges_m is not None and t.f.shape[-1] == len(tables.DISH_RANGES_M) + 1
    src = tables.loaded_table_files()
    assert sum(p.parent == tables.bundled_dir() for p in src.values()) >= len(PAPER_RADII_MM)
    assert not list(tmp_path.rglob("*.npz"))  # nothing was computed
