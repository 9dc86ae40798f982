"""The real-time landmark detector: a recording in, landmarks out.

:class:`Detector` runs the front end (matched filter, delay-and-sum, energyscape, echo
candidates), takes a cochleogram of every candidate, and classifies them with ONNX Runtime
(torch is not needed at run time). A candidate whose most probable class is a dish becomes a
:class:`Landmark`; the orientation network then gives its orientation.

The class probabilities are softmax((logits + logit_offsets) / temperature), both from the run's
``config.json`` and fitted on the validation split (see :mod:`echomark.models.calibrate`): the
offsets undo the class weights of training (the Bayes decision under the training data's class
frequencies), the temperature calibrates the confidence. Their reliability on the test split
is in the evaluation report. Detections below ``min_confidence`` are still returned, marked
``low_confidence``; a robot that wants only confident ones filters on it.

Models are folders written by ``echomark train`` (``model.onnx`` + ``config.json``). The
detector loads either one folder (a ``classify`` or ``multitask`` run) or a bundle folder holding
``classify/`` and ``orient/`` runs; by default the ``robot`` bundle shipped in the package
(``echomark/bundles/robot``: a 3D front end, trained on the ``robot`` and ``paper3d``
simulated datasets); ``Detector("paper")`` loads the paper's 2D models.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from ._threads import tune_openmp_spin
from .errors import InputError
from .features.context import context_of_echoes
from .frontend import FrontEnd, FrontEndResult, FrontEndSpec
from .inference import ONNX_THREADS, OnnxModel, bundled_model_dir
from .schema import EMPTY, LABEL_ANGLE_DEG, LABEL_RANGE_M, N_CLASSES, radius_mm, same_rate
from .sensor.recording import Recording, load_recording

#: a measurement's candidates are split into this many batches that run at once, one per core
#: (ONNX Runtime releases the GIL); on two cores this beat two intra-op threads, whose pool either
#: spins between runs (stealing the cores from the next front end) or wakes slowly (see
#: benchmarks/detect.py)
CNN_PARALLEL = 2

__all__ = ["CNN_PARALLEL", "Detector", "Landmark", "bundled_model_dir", "floor_ghosts", "landmark_position", "late_echoes"]

#: The echo of a dish forms inside its bowl (the reflections between its walls), behind the rim
#: plane the landmark's position refers to: the reported echo range exceeds the rim's by about
#: this times the dish's sphere radius (least squares through the origin over simulated dishes;
#: docs/robot.md, "The detections' error model").
ECHO_DEPTH_PER_RADIUS = 0.73
#: class hypotheses kept with each landmark (for consumers that weigh confusable classes)
N_HYPOTHESES = 3
#: The measurement's one-sigma errors (rms, on the same dishes; range after the bowl offset). The
#: azimuth's does not fall with SNR: clutter and the centroid dominate, not noise. The 2D fan does
#: not measure elevation: a dish is found within about +/- 5 deg of the fan's plane, which is taken
#: as its one-sigma width.
RANGE_SIGMA_M = 0.012
AZIMUTH_SIGMA_DEG = 0.77
ELEVATION_SIGMA_2D_DEG = 5.0
#: The same for a 3D front end (the robot bundle: 5-deg sector, refined, CLEAN), on dishes of paper
#: and robot scenes found with the right class; none of them falls with SNR.
AZIMUTH_SIGMA_3D_DEG = 0.62
ELEVATION_SIGMA_3D_DEG = 0.89


def landmark_position(range_m: float, azimuth_deg: float, elevation_deg: float, radius_mm: float, *,
                      elevation_measured: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The dish's rim-plane centre in the sensor frame (x forward, y left, z up; metres) and its
    3 x 3 covariance (m^2), from one echo: the echo range less the bowl offset
    (:data:`ECHO_DEPTH_PER_RADIUS`), with the measured errors along range, azimuth and elevation
    (``elevation_measured``: a 3D front end's, else the 2D fan's).

    >>> p, cov = landmark_position(2.0, 0.0, 0.0, 50.0)
    >>> [round(float(v), 4) for v in p], round(float(np.sqrt(cov[0, 0])), 3)
    ([1.9635, 0.0, 0.0], 0.012)
    """
    from .dsp.grids import tangent_basis, unit_vectors

    r = max(float(range_m) - ECHO_DEPTH_PER_RADIUS * radius_mm * 1e-3, 0.0)
    radial = unit_vectors(azimuth_deg, elevation_deg).reshape(3)
    along_az, along_el = (v[0] for v in tangent_basis(radial))
    sigma_az, sigma_el = ((AZIMUTH_SIGMA_3D_DEG, ELEVATION_SIGMA_3D_DEG) if elevation_measured
                          else (AZIMUTH_SIGMA_DEG, ELEVATION_SIGMA_2D_DEG))
    basis = np.stack([radial, along_az, along_el], axis=1)
    spread = np.diag([RANGE_SIGMA_M**2, (r * np.deg2rad(sigma_az)) ** 2, (r * np.deg2rad(sigma_el)) ** 2])
    return r * radial, basis @ spread @ basis.T


@dataclass(frozen=True)
class Landmark:
    """A detected landmark (sensor frame: x forward, azimuth toward +y, elevation toward +z).

    ``orientation_deg``: the dish's turn about the vertical away from facing the sensor, as the
    orientation model regresses it; the bundled model gives its magnitude |turn| in 0..60 deg
    (``Detector.orientation_target == "unsigned"``: a mirror-symmetric dish turned +g or -g
    echoes alike, so one echo cannot tell the sign). ``None`` without an orientation model.
    ``confidence``: the calibrated probability of ``class_name``; ``low_confidence`` when it is
    below the detector's ``min_confidence``.

    ``range_m``, ``azimuth_deg``, ``elevation_deg`` are the echo's. ``position_m`` is the dish's
    rim-plane centre (x, y, z in metres, sensor frame): the echo forms inside the bowl, so its range
    is corrected by the bowl offset (:data:`ECHO_DEPTH_PER_RADIUS`, about 0.73 x the sphere
    radius). ``covariance_m2`` is its 3 x 3 covariance (:func:`landmark_position`). ``timestamp_s``
    is the recording's (seconds since 1970), if it has one.
    """

    class_name: str
    radius_mm: float
    range_m: float
    azimuth_deg: float
    elevation_deg: float
    orientation_deg: float | None
    confidence: float
    snr_db: float
    low_confidence: bool
    position_m: tuple | None = None
    covariance_m2: tuple | None = None
    timestamp_s: float | None = None
    #: the echo is another detection's landmark heard another way: its image in the floor
    #: (:func:`floor_ghosts`) or its late echo (:func:`late_echoes`), not a landmark of its own
    ghost: bool = False
    #: the most probable classes and their calibrated probabilities, most probable first
    #: (:data:`N_HYPOTHESES` of them; "empty" may be among them)
    hypotheses: tuple = ()
    #: the share (0-1) of the echo's energy across the microphones that one plane wave from its
    #: direction explains (:attr:`echomark.dsp.peaks.Echo.plane_wave_fraction`): near 1 for a dish
    #: heard alone, low where other echoes overlap it; ``None`` when directions are not refined
    plane_wave_fraction: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


class Detector:
    """Find, classify and orient dish landmarks in recordings.

    Parameters
    ----------
    model : path or name, optional
        A run folder (``classify`` or ``multitask``), a bundle folder with ``classify/`` and
        ``orient/``, or a bundled set by name: ``"robot"`` (the default: 3D, landmarks anywhere in view)
        or ``"paper"`` (the paper's 2D set-up: boresight, one height).
    orient_model : path, optional
        A separate orientation run, used with a ``classify`` model.
    min_confidence : float, default 0.5
        Detections below it are returned with ``low_confidence=True``.
    onnx_threads : int, default 1
        ONNX Runtime intra-op threads per network.
    cnn_parallel : int, default 2
        Split a measurement's candidates into up to this many batches that run at the same time
        (at least 4 cochleograms each); 1 runs them as one batch on the calling thread.
    ghosts : "drop" or "keep", default "drop"
        Detections that are another detection's landmark heard another way (its image in the
        floor, :func:`floor_ghosts`, or its late echo, :func:`late_echoes`): dropped, or kept
        with ``ghost=True``.
    sensor_height_m : float, optional
        The floor's distance below the array centre, if known: then any detection under the
        floor is a ghost too.
    min_plane_wave_fraction : float, optional
        Detections whose echo one plane wave explains less of (``Landmark.plane_wave_fraction``)
        are not reported: a dish is one compact reflector, and most false detections in cluttered
        rooms are echoes of several things at once (:meth:`analyse` lists them as ``"diffuse"``).
        ``None`` (the default): the model's own (``detector.min_plane_wave_fraction`` in its
        config.json), else 0 (off). Echoes without a measured fraction (unrefined directions)
        are kept.
    diffuse_min_confidence : float, optional
        Diffuse detections at least this confident are reported all the same (a dish whose echo
        overlaps its mount's is still recognisable); 1: none is. ``None`` (the default): the
        model's own (``detector.diffuse_min_confidence``), else none is.
    sensor_pitch_deg, sensor_roll_deg : float, default 0
        The sensor's attitude against the floor (an IMU's; pitch up and roll left side up
        positive, as :func:`echomark.dsp.grids.sensor_rotation`): the floor test works in
        the level frame. A robot that knows them sets them per measurement (attributes).
    front_end : FrontEnd, optional
        Default: one built for each recording's geometry, call, rate and temperature (cached),
        with the grid, equaliser, direction refinement and CLEAN of the classifier's training data
        (its ``data_config``; in its config.json a ``front_end.grid`` names a cheaper grid to run
        on, a ``front_end.clean`` turns the search for hidden echoes on or off, a
        ``front_end.separate`` the subtraction of strong echoes from the channels).
    **front_end_kwargs
        Passed to :class:`FrontEnd` when the detector builds it (e.g. ``grid="3d:1000"``); they
        override the training data's grid and equaliser.

    Examples
    --------
    >>> from echomark import Detector
    >>> from echomark.simulate import random_scene, render
    >>> det = Detector()
    >>> scene = random_scene(4)
    >>> scene.truth["class_name"], round(scene.truth["range_m"], 2)
    ('R50', 2.16)
    >>> [(l.class_name, round(l.range_m, 1)) for l in det.detect(render(scene)) if not l.low_confidence]
    [('R50', 2.2)]
    """

    def __init__(self, model=None, *, orient_model=None, min_confidence: float = 0.5, ghosts: str = "drop",
                 sensor_height_m: float | None = None, sensor_pitch_deg: float = 0.0, sensor_roll_deg: float = 0.0,
                 min_plane_wave_fraction: float | None = None, diffuse_min_confidence: float | None = None,
                 front_end: FrontEnd | None = None, onnx_threads: int = ONNX_THREADS, cnn_parallel: int = CNN_PARALLEL,
                 **front_end_kwargs):
        tune_openmp_spin()
        if isinstance(min_confidence, bool) or not isinstance(min_confidence, (int, float)) or \
                not 0 <= min_confidence <= 1:
            raise InputError(f"min_confidence must be a number within 0..1, got {min_confidence!r}", "e.g. 0.5 (the default)")
        if ghosts not in ("drop", "keep"):
            raise InputError(f"ghosts must be 'drop' or 'keep', got {ghosts!r}", "e.g. ghosts='keep' to see them flagged")
        if sensor_height_m is not None and (isinstance(sensor_height_m, bool) or not isinstance(sensor_height_m, (int, float))
                                            or not 0 < sensor_height_m < 20):
            raise InputError(f"sensor_height_m must be a height in metres (0-20), got {sensor_height_m!r}",
                             "give the array centre's height above the floor, e.g. 0.8, or None")
        for name, v in (("sensor_pitch_deg", sensor_pitch_deg), ("sensor_roll_deg", sensor_roll_deg)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not -60 <= v <= 60:
                raise InputError(f"{name} must be an angle within -60..60 deg, got {v!r}",
                                 "give the sensor's attitude against the floor in degrees, e.g. 0 for a level sensor")
        self.ghosts, self.sensor_height_m = ghosts, sensor_height_m
        self.sensor_pitch_deg, self.sensor_roll_deg = float(sensor_pitch_deg), float(sensor_roll_deg)
        if int(onnx_threads) < 1 or int(cnn_parallel) < 1:
            raise InputError(f"onnx_threads and cnn_parallel must be >= 1, got {onnx_threads}, {cnn_parallel}",
                             "e.g. onnx_threads=1, cnn_parallel=2 (the defaults on two cores)")
        self.classifier, self.orienter = load_models(model, orient_model, threads=int(onnx_threads),
                                                     parallel=int(cnn_parallel))
        self.class_names = list(self.classifier.class_names)
        if len(self.class_names) != N_CLASSES:
            raise InputError(f"the model's classes {self.class_names} are not ten dishes R<mm> + 'empty'",
                             "the detector reports the paper's ten classes; retrain on a dataset with them",
                             str(self.classifier.path))
        self.radii_mm = [radius_mm(n) for n in self.class_names[:EMPTY]]
        self.min_confidence = float(min_confidence)
        self.min_plane_wave_fraction = self._from_model(
            "min_plane_wave_fraction", min_plane_wave_fraction, 0.0,
            "e.g. 0.5 (keep detections one plane wave explains half of), or 0 to keep every one")
        self.diffuse_min_confidence = self._from_model("diffuse_min_confidence", diffuse_min_confidence, None, "e.g. 0.9")
        orienting = self.orienter or (self.classifier if self.classifier.task == "multitask" else None)
        self.orientation_target = orienting.orientation_target if orienting is not None else None
        self._front_end = front_end
        # the front end the classifier's training data was made with (its grid, its equaliser),
        # unless the caller says otherwise
        where = str(self.classifier.path)
        made = self.classifier.config.get("data_config") or {}
        spec = FrontEndSpec.from_dict(made, prefix="the model's data_config.", source=where)
        named = set(spec.changed()) | ({"grid"} if made.get("grid") is not None else set())
        # a model may name how it is run where that serves as well and costs less than its data's
        # recipe (the robot bundle's 5-deg sector and CLEAN: docs/robot.md, "The 3D front end")
        deploy = self.classifier.config.get("front_end") or {}
        if not isinstance(deploy, dict):
            raise InputError(f"the model's front_end section must be an object, got {deploy!r}", "fix config.json",
                             where)
        deploy = {k: v for k, v in deploy.items() if k in FrontEndSpec.__dataclass_fields__ and v is not None}
        if deploy:
            spec = FrontEndSpec.from_dict({**spec.to_dict(), **deploy}, prefix="the model's front_end.", source=where)
            named |= set(deploy)
        front_end_kwargs = {**spec.frontend_kwargs(named), **front_end_kwargs}
        self._front_end_kwargs = front_end_kwargs
        if front_end_kwargs:
            FrontEnd(**front_end_kwargs)  # bad front-end options fail here, not at the first recording
        self._front_ends: dict = {}

    # -- the pipeline --------------------------------------------------------------------------
    def _from_model(self, name: str, given, default, hint: str):
        """A fraction (0..1) of the detector's rule: given, else the model's ``detector.<name>``, else ``default``."""
        where, source = given, name
        if given is None:
            deploy = self.classifier.config.get("detector") or {}
            if not isinstance(deploy, dict):
                raise InputError(f"the model's detector section must be an object, got {deploy!r}", "fix config.json",
                                 str(self.classifier.path))
            where, source = deploy.get(name, default), f"the model's detector.{name}"
            if where is None:
                return None
        if isinstance(where, bool) or not isinstance(where, (int, float)) or not 0 <= where <= 1:
            raise InputError(f"{source} must be a fraction within 0..1, got {where!r}", hint,
                             None if given is not None else str(self.classifier.path))
        return float(where)

    def front_end_for(self, rec: Recording) -> FrontEnd:
        """The front end used for this recording (built once per geometry / call / rate)."""
        if self._front_end is not None:
            return self._front_end
        import hashlib

        g, call = rec.geometry, rec.call
        h = hashlib.sha1(np.ascontiguousarray(g.positions_m, np.float64).tobytes())
        h.update(np.asarray(g.enabled if g.enabled is not None else [], bool).tobytes())
        h.update(np.asarray(g.emitter_m, np.float64).tobytes())
        if call is not None:
            h.update(np.ascontiguousarray(call.samples).tobytes())
            h.update(np.array([call.f_low_hz, call.f_high_hz]).tobytes())
        # not the temperature: one front end follows every recording's air (a new speed of sound
        # costs a beamformer plan, not a new front end)
        key = (h.hexdigest(), float(rec.fs_hz))
        fe = self._front_ends.get(key)
        if fe is None:
            if len(self._front_ends) > 8:
                self._front_ends.clear()
            fe = self._front_ends[key] = FrontEnd.for_recording(rec, **self._front_end_kwargs)
        return fe

    def analyse(self, recording, *, fs_hz: float | None = None, geometry=None, timings: dict | None = None
                ) -> tuple[FrontEndResult, list[Landmark], dict]:
        """Like :meth:`detect`, also returning the front end's result and every candidate's
        class probabilities (``{"echoes": [...], "probabilities": (n, N_CLASSES), "diffuse": [...]}``;
        ``diffuse``: the detections set aside by ``min_plane_wave_fraction``).

        ``timings``, if given, receives the seconds spent in ``front_end``, ``cochleograms`` and
        ``cnn`` (for ``benchmarks/detect.py``).
        """
        from ._timing import stage_timer

        lap = stage_timer(timings)
        rec = self._as_recording(recording, fs_hz=fs_hz, geometry=geometry)
        if not same_rate(rec.fs_hz, self.classifier.fs_hz):
            # the cochleogram window and frames are counted in samples: another rate is another image
            raise InputError(f"recording at {rec.fs_hz:.0f} Hz; the models take {self.classifier.fs_hz:.0f} Hz",
                             "resample the recording (scipy.signal.resample_poly) or train models at its rate",
                             rec.source)
        res = self.front_end_for(rec).process(rec)
        lap("front_end")
        ok = res.can_window(np.array([e.range_m for e in res.echoes]))
        echoes = [e for e, keep in zip(res.echoes, ok) if keep]
        if not echoes:
            return res, [], dict(echoes=[], probabilities=np.zeros((0, N_CLASSES), np.float32), diffuse=[])
        x = np.ascontiguousarray(res.cochleograms(echoes), dtype=np.float32)
        lap("cochleograms")
        ctx = {m.context: context_of_echoes(echoes, m.context)  # each model's own feature set
               for m in (self.classifier, self.orienter) if m is not None and m.context}
        out = self.classifier.run(x, ctx.get(self.classifier.context))
        prob = self.classifier.probabilities(out["logits"])
        cls = prob.argmax(axis=1)
        hits = np.flatnonzero(cls != EMPTY)
        orient = None
        if hits.size:
            if self.orienter is not None:
                c = ctx.get(self.orienter.context)
                orient = self.orienter.run(x[hits], None if c is None else c[hits])["orientation"]
                orient = orient * self.orienter.orientation_scale_deg
            elif "orientation" in out:
                orient = out["orientation"][hits] * self.classifier.orientation_scale_deg
        lap("cnn")
        found = []
        for k, i in enumerate(hits):
            e, c = echoes[i], int(cls[i])
            name = self.class_names[c]
            conf = float(prob[i, c])
            pos, cov = landmark_position(e.range_m, e.azimuth_deg, e.elevation_deg, self.radii_mm[c],
                                         elevation_measured=res.directions.kind == "3d")
            found.append(Landmark(class_name=name, radius_mm=self.radii_mm[c], range_m=float(e.range_m),
                                  azimuth_deg=float(e.azimuth_deg), elevation_deg=float(e.elevation_deg),
                                  orientation_deg=None if orient is None else float(orient[k]), confidence=conf,
                                  snr_db=float(e.snr_db), low_confidence=conf < self.min_confidence,
                                  position_m=tuple(float(v) for v in pos),
                                  covariance_m2=tuple(tuple(float(v) for v in row) for row in cov),
                                  timestamp_s=rec.timestamp_s,
                                  hypotheses=tuple((self.class_names[j], float(prob[i, j]))
                                                   for j in np.argsort(-prob[i])[:N_HYPOTHESES]),
                                  plane_wave_fraction=None if e.plane_wave_fraction is None else float(e.plane_wave_fraction)))
        found = _suppress_duplicates(found)
        # ghosts are judged against every detection, diffuse ones too (a dish's floor echo may
        # be diffuse while the dish is not), and only then the diffuse ones set aside
        exempt = self.diffuse_min_confidence  # None or 1: none exempt, not even the certain
        diffuse = [lm.plane_wave_fraction is not None and lm.plane_wave_fraction < self.min_plane_wave_fraction
                   and (exempt is None or exempt >= 1 or lm.confidence < exempt) for lm in found]
        flags = floor_ghosts(found, sensor_height_m=self.sensor_height_m, sensor_pitch_deg=self.sensor_pitch_deg,
                             sensor_roll_deg=self.sensor_roll_deg)
        flags = [f or t for f, t in zip(flags, late_echoes(found))]
        found = [replace(lm, ghost=True) if g else lm for lm, g in zip(found, flags)]
        set_aside = [lm for lm, d in zip(found, diffuse) if d]
        found = [lm for lm, d in zip(found, diffuse) if not d]
        if self.ghosts == "drop":
            found = [lm for lm in found if not lm.ghost]
        return res, found, dict(echoes=echoes, probabilities=prob.astype(np.float32), diffuse=set_aside)

    def detect(self, recording, *, fs_hz: float | None = None, geometry=None) -> list[Landmark]:
        """Landmarks in one recording, most confident first.

        ``recording``: a :class:`Recording`, a path to ``.bin`` / ``.h5`` / ``.npy`` / ``.npz``, or an
        array (channels, samples). Arrays and ``.npy`` files need ``fs_hz`` (450 kHz for the
        bundled models); ``geometry`` (an :class:`ArrayGeometry`) for layouts other than v3D1.
        """
        return self.analyse(recording, fs_hz=fs_hz, geometry=geometry)[1]

    def detect_stream(self, recordings: Iterable, **kw) -> Iterator[list[Landmark]]:
        """Landmarks of each recording of a sequence, lazily, in order (one front end reused)."""
        for rec in recordings:
            yield self.detect(rec, **kw)

    @staticmethod
    def _as_recording(recording, *, fs_hz=None, geometry=None) -> Recording:
        if isinstance(recording, Recording):
            return recording
        if isinstance(recording, (str, Path)):
            return load_recording(recording, fs_hz=fs_hz, geometry=geometry)
        if isinstance(recording, np.ndarray):
            if fs_hz is None:
                raise InputError("an array recording needs its sample rate", "pass fs_hz=450e3 (or its rate)")
            return Recording(recording, fs_hz, **({} if geometry is None else dict(geometry=geometry)))
        raise InputError(f"cannot detect in a {type(recording).__name__}",
                         "give a Recording, a file path (.bin, .h5, .npy, .npz) or an array (channels, samples)")


def late_echoes(found: list[Landmark], *, angle_deg: float = 8.0, min_behind_m: float = 0.1,
                max_behind_m: float = 1.0) -> list[bool]:
    """Which detections are a stronger detection's late echo: the same class, within
    ``angle_deg`` of its direction, ``min_behind_m`` to ``max_behind_m`` farther.

    A dish is heard again later from its own direction: by way of the floor when the sensor's
    height is not known or the sensor is pitched (:func:`floor_ghosts`), by way of a wall behind
    the sensor and back, through its mount. The classifier rightly calls that echo the dish. A
    second dish of the same class there would sit in the first one's shadow (the beam is 5-10
    deg wide; dishes stand at least 0.25 m apart). ``angle_deg`` is wide enough for the late floor
    echo of the localisation hall and takes no dish found with the right class (docs/robot.md,
    "Floor ghosts").

    >>> a = Landmark("R30", 30.0, 2.0, 10.0, 5.0, None, 0.9, 50.0, False, position_m=(1.96, 0.35, 0.17))
    >>> b = Landmark("R30", 30.0, 2.2, 11.0, 6.0, None, 0.8, 40.0, False, position_m=(2.14, 0.42, 0.23))
    >>> c = Landmark("R40", 40.0, 2.2, 11.0, 6.0, None, 0.8, 40.0, False, position_m=(2.14, 0.42, 0.23))
    >>> late_echoes([a, b]), late_echoes([a, c]), late_echoes([b, a])
    ([False, True], [False, False], [True, False])
    """
    cos = np.cos(np.deg2rad(angle_deg))
    units = [None if lm.position_m is None else np.asarray(lm.position_m, float) / max(np.linalg.norm(lm.position_m), 1e-9)
             for lm in found]
    late = [False] * len(found)
    for i, b in enumerate(found):
        for k, a in enumerate(found):
            if k == i or a.snr_db <= b.snr_db or a.class_name != b.class_name or units[k] is None or units[i] is None:
                continue
            if min_behind_m < b.range_m - a.range_m <= max_behind_m and float(units[k] @ units[i]) >= cos:
                late[i] = True
                break
    return late


def floor_ghosts(found: list[Landmark], *, sensor_height_m: float | None = None, azimuth_tol_deg: float = 4.0,
                 elevation_tol_deg: float = 7.0, range_tol_m: float = 0.10, height_tol_m: float = 0.15,
                 sensor_pitch_deg: float = 0.0, sensor_roll_deg: float = 0.0) -> list[bool]:
    """Which detections are a landmark heard by way of the floor.

    A dish's echo also reaches the sensor over the floor, by two paths of the same length:
    emitter -> dish -> floor -> microphones arrives from the dish's mirror image under the floor
    (the dish's azimuth, a lower elevation); emitter -> floor -> dish -> microphones arrives from
    the dish itself. Both come at half the sum of the direct and the image's distance. The image's
    own echo (a bounce on both legs) comes from the image at the image's distance. So a detection B
    weaker than a detection A is a ghost of A when

    * it lies on A's azimuth below A, at either range A's floor image would give for the floor
      height h that B's elevation implies (h free, or within ``height_tol_m`` of
      ``sensor_height_m``); or
    * it lies in A's direction at that floor range (known from A's mirrored ghost, or from
      ``sensor_height_m``).

    The echo from A's own direction is matched to A's elevation within ``elevation_tol_deg``,
    wider than the azimuth's: A's own floor paths arrive within the envelope's range resolution
    and pull A's measured elevation toward the floor (docs/robot.md, "Floor ghosts").

    The geometry is the floor's: detections are turned into the level frame by the sensor's
    ``sensor_pitch_deg`` and ``sensor_roll_deg`` first (default: a level sensor). With
    ``sensor_height_m`` (the floor's distance below the array centre) any detection below the
    floor is a ghost too.

    >>> a = Landmark("R50", 50.0, 2.0, 0.0, 0.0, None, 0.99, 60.0, False, position_m=(2.0, 0.0, 0.0))
    >>> z_img = -2 * 1.0  # a floor 1 m below: the image 2 m under the dish
    >>> r_floor = (2.0 + float(np.hypot(2.0, z_img))) / 2
    >>> b = Landmark("R50", 50.0, r_floor, 0.0, float(np.rad2deg(np.arctan2(z_img, 2.0))), None, 0.9,
    ...              40.0, False, position_m=(1.4, 0.0, -1.4))
    >>> c = Landmark("R45", 45.0, r_floor, 0.5, 0.3, None, 0.8, 35.0, False, position_m=(2.4, 0.0, 0.0))
    >>> floor_ghosts([a, b, c]), floor_ghosts([a, c]), floor_ghosts([a, c], sensor_height_m=1.0)
    ([False, True, True], [False, False], [False, True])
    """
    if sensor_pitch_deg or sensor_roll_deg:
        found = _levelled(found, sensor_pitch_deg, sensor_roll_deg)
    n = len(found)
    ghost = [False] * n
    floor_range: list[float | None] = [None] * n

    def geometry(a):
        ra, ea = a.range_m, np.deg2rad(a.elevation_deg)
        return ra, ra * np.cos(ea), ra * np.sin(ea)  # range, horizontal distance, height re the sensor

    def same_azimuth(a, b):
        return abs((b.azimuth_deg - a.azimuth_deg + 180) % 360 - 180) <= azimuth_tol_deg

    for i, b in enumerate(found):
        if sensor_height_m is not None and b.position_m is not None and b.position_m[2] < -sensor_height_m:
            ghost[i] = True
            continue
        for k, a in enumerate(found):
            if k == i or a.snr_db <= b.snr_db or b.elevation_deg >= a.elevation_deg - 3.0 or not same_azimuth(a, b):
                continue
            ra, d, z_a = geometry(a)
            z_img = d * np.tan(np.deg2rad(b.elevation_deg))  # the image lies on B's line of sight
            h = -(z_a + z_img) / 2
            if not 0.05 < h < 10.0 or z_img >= min(z_a, -h):
                continue
            if sensor_height_m is not None and abs(h - sensor_height_m) > height_tol_m:
                continue
            r_image = np.hypot(d, z_img)
            r_floor = (ra + r_image) / 2
            one_bounce = abs(r_floor - b.range_m) <= range_tol_m
            if one_bounce or abs(r_image - b.range_m) <= range_tol_m:
                ghost[i] = True
                # either echo places the one from A's own direction: at B's range, or half-way
                # between A and the image B is
                floor_range[k] = b.range_m if one_bounce else r_floor
                break
    for k, a in enumerate(found):
        if ghost[k]:
            continue
        r_floor = floor_range[k]
        if r_floor is None and sensor_height_m is not None:
            ra, d, z_a = geometry(a)
            r_floor = (ra + np.hypot(d, 2 * sensor_height_m + z_a)) / 2
        if r_floor is None:
            continue
        for i, b in enumerate(found):
            if i != k and not ghost[i] and b.snr_db < a.snr_db and same_azimuth(a, b) and \
                    abs(b.elevation_deg - a.elevation_deg) <= elevation_tol_deg and abs(b.range_m - r_floor) <= range_tol_m:
                ghost[i] = True
    return ghost


def _levelled(found: list[Landmark], pitch_deg: float, roll_deg: float) -> list[Landmark]:
    """The detections in the level frame of a sensor pitched and rolled so (the yaw kept)."""
    from .dsp.grids import angles_of, sensor_rotation, unit_vectors

    R = sensor_rotation(0.0, pitch_deg, roll_deg)
    out = []
    for lm in found:
        az, el = angles_of(R @ unit_vectors(lm.azimuth_deg, lm.elevation_deg).reshape(3))
        pos = None if lm.position_m is None else tuple(float(v) for v in R @ np.asarray(lm.position_m, float))
        out.append(replace(lm, azimuth_deg=float(az), elevation_deg=float(el), position_m=pos))
    return out


def _suppress_duplicates(found: list[Landmark], *, range_m: float = LABEL_RANGE_M,
                         angle_deg: float = LABEL_ANGLE_DEG) -> list[Landmark]:
    """One landmark per place: of detections within the dataset's labelling tolerance of each
    other (the same dish seen as a bowl echo and a plate echo), the most confident is kept."""
    from .dsp.grids import same_place

    kept: list[Landmark] = []
    for lm in sorted(found, key=lambda l: -l.confidence):
        if not any(same_place(lm, k, range_m=range_m, angle_deg=angle_deg) for k in kept):
            kept.append(lm)
    return kept


def load_models(model=None, orient_model=None, *, threads: int = ONNX_THREADS, parallel: int = 1
                ) -> tuple[OnnxModel, OnnxModel | None]:
    """The classifier and orientation models a detector runs: ``(classifier, orienter or None)``.

    ``model`` is a run folder (``classify`` or ``multitask``), a bundle folder holding
    ``classify/`` (and ``orient/``), or a bundled set by name (``"robot"``, the default, or
    ``"paper"``; :data:`echomark.inference.BUNDLES`). ``orient_model`` is a separate
    orientation run. A multitask run orients with its own head unless ``orient_model`` is given.
    """
    from .inference import BUNDLES

    if model is None:
        root = bundled_model_dir()
    elif isinstance(model, str) and model in BUNDLES and not Path(model).exists():
        root = bundled_model_dir(model)  # a bundle by name ("paper", "robot"), unless such a folder is here
        if not root.is_dir():
            raise InputError(f"the {model!r} models are not installed in this copy of echomark",
                             "build them with scripts/reproduce_robot.sh, or give a model folder", str(root))
    else:
        root = Path(model)
    if not root.is_dir():
        raise InputError("model folder not found", "give a folder written by `echomark train`", str(root))
    load = lambda path: OnnxModel(path, threads=threads, parallel=parallel)  # noqa: E731
    if (root / "config.json").exists():
        classifier = load(root)
        orienter = load(Path(orient_model)) if orient_model is not None else None
    else:
        if not (root / "classify").is_dir():
            raise InputError("not a model folder: no config.json and no classify/ inside",
                             "give a run folder from `echomark train`, or a bundle with classify/ and orient/",
                             str(root))
        classifier = load(root / "classify")
        orient = Path(orient_model) if orient_model is not None else root / "orient"
        # a multitask classifier orients with its own head unless told otherwise
        use_bundled = orient_model is None and classifier.task != "multitask"
        orienter = load(orient) if orient_model is not None or (use_bundled and orient.is_dir()) else None
    if classifier.task == "orient":
        raise InputError("the main model regresses orientation only; a classifier is needed",
                         "give a classify or multitask run as the model (and the orient run as orient_model)",
                         str(classifier.path))
    if orienter is not None and orienter.task == "classify":
        raise InputError("the orientation model is a classifier",
                         "give an orient or multitask run as orient_model", str(orienter.path))
    return classifier, orienter
