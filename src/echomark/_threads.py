"""The detector's thread settings: how long numba's OpenMP threads spin between parallel regions.

numba's parallel stages run on GNU OpenMP, whose idle threads spin for 300,000 iterations after
each parallel region by default. Between the front end's stages that is useful; during the CNN
step it takes a core away from ONNX Runtime. 20,000 spins bridges the gaps inside a measurement
and no more (``benchmarks/detect.py``; the timings are in the README's Speed section).

libgomp reads ``GOMP_SPINCOUNT`` once, when it loads (numba loads it with its first parallel
kernel, torch at import), and any of echomark's stages may be the first. So importing echomark
sets it (see ``echomark/__init__.py``), and :class:`echomark.Detector` and the command line set
it again in case the variable was removed in between. A value the user has set always wins.
"""

from __future__ import annotations

import os

#: OpenMP spin iterations the detector asks for (see the module docstring)
GOMP_SPINCOUNT = "20000"


def tune_openmp_spin() -> bool:
    """Ask for :data:`GOMP_SPINCOUNT` unless the user set a value; True if this call set it.

    It takes effect only if libgomp has not loaded yet in this process (no parallel numba stage
    and no torch import before it).
    """
    if "GOMP_SPINCOUNT" in os.environ:
        return False
    os.environ["GOMP_SPINCOUNT"] = GOMP_SPINCOUNT
    return True
