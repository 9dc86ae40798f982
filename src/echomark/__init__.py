"""echomark: find and recognise acoustic landmarks with an in-air 3D sonar, on the CPU."""

__version__ = "0.1.0"

from .detect import Detector, Landmark  # noqa: E402
from .frontend import FrontEnd, FrontEndResult  # noqa: E402
from .sensor import ArrayGeometry, Call, Recording, ertis_v3d1, load_recording  # noqa: E402

__all__ = ["ArrayGeometry", "Call", "Detector", "FrontEnd", "Landmark", "FrontEndResult", "Recording", "__version__", "ertis_v3d1",
           "load_recording"]
