"""echomark: find and recognise acoustic landmarks with an in-air 3D sonar, on the CPU.

The package face. Its names load on first use (PEP 562), so that ``import echomark.sensor``
does not pull in the detector, ONNX Runtime or the simulator.

Layers, each importing only from those before it (``tests/test_structure.py`` checks it):

1. base: ``errors``, ``schema`` (classes, tolerances), ``_version``, ``_timing``, ``_threads``
2. ``sensor`` (geometry, call, PDM decoding, recordings)
3. ``dsp`` and ``features`` (beamforming, envelope, peaks, side lobes; gammatone cochleograms)
4. ``frontend`` (recording -> echo candidates -> cochleograms) and ``simulate`` (scenes, physics)
5. ``inference`` (one ONNX model run)
6. ``detect`` (the detector), ``dataset`` (labelled cochleograms), ``plotting``
7. ``models`` (training, evaluation, calibration; needs torch for training)
8. ``cli`` and this package face
"""

from __future__ import annotations

from ._threads import tune_openmp_spin
from ._version import __version__, code_version

# Why at import: libgomp reads GOMP_SPINCOUNT once, when numba's first parallel kernel loads it,
# and any echomark stage can be that first one (the simulator, a FrontEnd, the detector). Set only
# by the detector's entry points, a process that simulates or runs a front end before creating its
# Detector lost the 2-3 ms this saves (benchmarks/detect.py renders its scenes first: 22.3 ms
# against 20.2 ms for the release that set it here). A value the user set always wins; see
# echomark/_threads.py.
tune_openmp_spin()

_LAZY = {
    "Detector": "detect", "Landmark": "detect",
    "FrontEnd": "frontend", "FrontEndResult": "frontend",
    "ArrayGeometry": "sensor", "Call": "sensor", "Recording": "sensor", "ertis_v3d1": "sensor",
    "load_recording": "sensor", "save_recording": "sensor",
}

__all__ = sorted([*_LAZY, "__version__", "code_version"])


def __getattr__(name: str):
    if name in _LAZY:
        from importlib import import_module

        value = getattr(import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'echomark' has no attribute {name!r}")


def __dir__():
    return __all__
