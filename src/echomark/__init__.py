"""echomark: find and recognise acoustic landmarks with an in-air 3D sonar, on the CPU.

The package face. Its names load on first use (PEP 562), so that ``import echomark.sensor``
does not pull in the detector, ONNX Runtime or the simulator.

Layers, each importing only from those before it (``tests/test_structure.py`` checks it):

1. base: ``errors``, ``schema`` (classes, tolerances, rates, the default air), ``catalogue``
   (the dishes' dimensions), ``_version``, ``_timing``, ``_threads``, ``_runs``, ``_cluster``, ``_json``
2. ``sensor`` (geometry, call, PDM decoding, recordings)
3. ``dsp`` and ``features`` (beamforming, envelope, peaks, side lobes; gammatone cochleograms)
4. ``frontend`` (recording -> echo candidates -> cochleograms) and ``simulate`` (scenes, physics)
5. ``inference`` (one ONNX model run)
6. ``detect`` (the detector), ``dataset`` (labelled cochleograms), ``plotting``
7. ``models`` (training, evaluation, calibration; needs torch for training), ``demo``,
   ``localize`` (landmark maps, back ends, relocalisation), ``ros2`` (ROS 2 messages, MCAP logs)
8. ``stream`` (the live sensor: frames off a link, detected in real time)
9. ``cli``, ``__main__`` and this package face

Packages of one layer do not import each other, except in layers 1 and 9. The run-time path
(``frontend``, ``inference``, ``detect``, ``ros2``, ``stream``, ``localize``) imports nothing of
``simulate``, ``dataset`` or ``models``; ``stream.sensor_sim`` and ``localize.rendered`` are the
simulator's tools among them.
"""

from __future__ import annotations

from ._threads import tune_openmp_spin
from ._version import __version__, code_version  # noqa: F401 (the face's names: __all__)

# At import: libgomp reads GOMP_SPINCOUNT once, when numba's first parallel kernel loads it, and
# any echomark stage (the simulator, a FrontEnd, the detector) may be first; see echomark/_threads.py.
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
