"""The facts every layer shares: the landmark classes, the orientation scale, the labelling
tolerance, the sensor's sample rates (and how rates are compared) and the default air. Defined here once; datasets, models, the detector
and the demo read them from here.

>>> from echomark.schema import CLASS_NAMES, EMPTY, radius_mm
>>> CLASS_NAMES[0], CLASS_NAMES[EMPTY], radius_mm("R35")
('R10', 'empty', 35.0)
"""

from __future__ import annotations

from .errors import InputError

#: the paper's dish landmarks: sphere radii 10..55 mm in 5 mm steps
DISH_RADII_MM: tuple[int, ...] = (10, 15, 20, 25, 30, 35, 40, 45, 50, 55)
#: class index -> name: the ten dishes ``R<radius mm>``, then "empty" (no landmark)
CLASS_NAMES: tuple[str, ...] = tuple(f"R{r}" for r in DISH_RADII_MM) + ("empty",)
N_CLASSES = len(CLASS_NAMES)
#: the index of "empty"
EMPTY = N_CLASSES - 1
#: the networks regress orientation / this (the dish is turned within +/- 60 deg)
ORIENTATION_SCALE_DEG = 60.0
#: the networks' input: one cochleogram, 40 gammatone bands x 106 frames (the paper's)
COCHLEOGRAM_SHAPE: tuple[int, int] = (40, 106)
#: the labelling rule: a candidate is the landmark when it lies within this range (the echo
#: forms inside the bowl and on the plate, up to ~4 cm behind the rim plane the truth refers
#: to) ...
LABEL_RANGE_M = 0.10
#: ... and within this angle (the front end's accuracy plus the main lobe's width) of it; the
#: same tolerance merges the detector's duplicates and scores the demo
LABEL_ANGLE_DEG = 5.0
#: the sample rates a recording (and a front end) may have, Hz (the eRTIS: PCM_FS_HZ)
FS_RANGE_HZ = (1e3, 1e8)
#: the eRTIS's microphones: 1-bit PDM at this rate ...
PDM_FS_HZ = 4.5e6
#: ... decimated to PCM at this one, the rate of its recordings, the simulator's and the models'
PCM_FS_HZ = 450e3
#: the air temperature assumed when a recording does not say (it sets the speed of sound), degC
DEFAULT_TEMPERATURE_C = 20.0
#: the air temperatures a recording may state, degC
AIR_TEMPERATURE_C = (-60.0, 80.0)
#: two sample rates are the same when they agree to this fraction
FS_RELATIVE_TOLERANCE = 1e-6
#: the tasks a model folder can hold
TASKS = ("classify", "orient", "multitask")


def radius_mm(class_name: str) -> float:
    """The sphere radius of a dish class name ``R<mm>``."""
    try:
        if not class_name.startswith("R"):
            raise ValueError
        return float(class_name[1:])
    except (AttributeError, ValueError):
        raise InputError(f"{class_name!r} is not a dish class name", "dish classes are named R<radius in mm>") from None


def check_class_names(names, *, source: str | None = None) -> tuple[str, ...]:
    """Validate a model's or dataset's class names: dishes ``R<mm>`` with distinct, increasing
    radii, then ``"empty"`` last. Returns them as a tuple."""
    names = tuple(names) if isinstance(names, (list, tuple)) else None
    if not names or names[-1] != "empty" or len(names) < 2:
        raise InputError(f"class names {names} must be dishes R<mm> followed by 'empty'",
                         "retrain, or restore the class_names written by `echomark train`", source)
    try:
        radii = [radius_mm(n) for n in names[:-1]]
    except InputError as exc:
        raise InputError(f"class names {list(names)}: {exc.problem}",
                         "retrain, or restore the class_names written by `echomark train`", source) from None
    if any(b <= a for a, b in zip(radii, radii[1:])) or radii[0] <= 0:
        raise InputError(f"class names {list(names)} are not dishes of increasing radius",
                         "retrain, or restore the class_names written by `echomark train`", source)
    return names


def same_rate(a_hz: float, b_hz: float) -> bool:
    """Whether two sample rates are the same (to :data:`FS_RELATIVE_TOLERANCE`).

    >>> same_rate(450e3, 450e3 * (1 + 1e-9)), same_rate(450e3, 448e3)
    (True, False)
    """
    return abs(float(a_hz) - float(b_hz)) <= FS_RELATIVE_TOLERANCE * max(abs(float(a_hz)), abs(float(b_hz)))
