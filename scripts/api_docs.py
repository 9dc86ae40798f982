"""Build the API reference (HTML, numpydoc docstrings) of every public module with pdoc.

    python scripts/api_docs.py [OUT_DIR]        # default docs/api (not committed)

CI builds it (tests/test_docs.py) so that a broken docstring or import fails there.
"""

from __future__ import annotations

import pkgutil
import sys
from pathlib import Path


def public_modules() -> list[str]:
    """``echomark`` and every module under it whose name has no part starting with ``_``."""
    import echomark

    names = ["echomark"]
    for info in pkgutil.walk_packages(echomark.__path__, prefix="echomark."):
        if not any(part.startswith("_") for part in info.name.split(".")):
            names.append(info.name)
    return names


def build(out_dir) -> list[str]:
    """Write the reference into ``out_dir``; returns the modules documented."""
    import warnings

    import pdoc

    modules = public_modules()
    pdoc.render.configure(docformat="numpy", footer_text="echomark API reference")
    with warnings.catch_warnings():
        # pdoc walks a package's submodules itself; naming them too (so that none is left out,
        # whatever the package's __all__) only repeats them
        warnings.filterwarnings("ignore", message="The module specification .* adds a module named")
        pdoc.pdoc(*modules, output_directory=Path(out_dir))
    return modules


if __name__ == "__main__":
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "docs/api")
    mods = build(out)
    print(f"wrote the API reference of {len(mods)} modules to {out}/index.html")
