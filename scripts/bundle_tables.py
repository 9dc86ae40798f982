"""Copy every backscatter table the default scenes use into the package (``simulate/data/tables``).

The ten dish tables take 0.5-15 minutes each to compute; shipping them makes a fresh install's
first simulated scene (``echomark demo``) take seconds. Run after changing the PO code or
``TABLE_VERSION`` (the keys change, stale files are removed):

    python scripts/bundle_tables.py
"""

import shutil

from echomark.simulate.landmarks import PAPER_RADII_MM, Dish
from echomark.simulate.scene import random_scene, render
from echomark.simulate.tables import bundled_dir, dish_table, loaded_table_files

for r in PAPER_RADII_MM:
    dish_table(Dish.paper(r))
for seed in range(60):  # the mounts and clutter of the default scenes (cylinders of a few radii)
    render(random_scene(seed, empty=seed % 4 == 0))
files = loaded_table_files()
out = bundled_dir()
out.mkdir(parents=True, exist_ok=True)
for stale in out.glob("*.npz"):
    if stale.name not in files:
        stale.unlink()
total = 0
for name, path in sorted(files.items()):
    if path.parent != out:
        shutil.copy2(path, out / name)
    total += (out / name).stat().st_size
print(f"{len(files)} tables, {total / 1e6:.1f} MB in {out}")
