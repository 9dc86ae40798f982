"""echomark: find and recognise acoustic landmarks with an in-air 3D sonar, on the CPU."""

import os as _os

__version__ = "0.1.0"

# numba's parallel stages run on GNU OpenMP, whose idle threads spin for 300,000 iterations
# after each parallel region by default. Between the front end's stages that is useful; during
# the CNN step it takes a core away from ONNX Runtime. 20,000 spins bridges the gaps inside a
# measurement and no more: 2-3 ms (12-15 %) off the detector's latency on two cores (see
# benchmarks/detect.py; 2,000 and 100,000 were both slower). Training epochs take the same time
# either way (torch's own libgomp reads it too). It must be set before libgomp loads, so here; a
# value the user has set wins.
_os.environ.setdefault("GOMP_SPINCOUNT", "20000")


def code_version() -> str:
    """The package version, plus the git commit (and ``.dirty``) when run from a checkout: what
    datasets and models record as the code that made them."""
    import subprocess
    from pathlib import Path

    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                                text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return __version__
    return f"{__version__}+g{commit}" + (".dirty" if dirty else "") if commit else __version__


from .detect import Detector, Landmark  # noqa: E402
from .frontend import FrontEnd, FrontEndResult  # noqa: E402
from .sensor import ArrayGeometry, Call, Recording, ertis_v3d1, load_recording  # noqa: E402

__all__ = ["ArrayGeometry", "Call", "Detector", "FrontEnd", "FrontEndResult", "Landmark", "Recording", "__version__",
           "code_version", "ertis_v3d1", "load_recording"]
