"""The sensor's directivity: how the emitter's beam and the microphones' ports colour an echo
by the direction it comes from.

An echo from direction u (unit vector, sensor frame, x forward) is heard through the emitter's
far-field factor toward u and the microphones' factor from u. Both are modelled as baffled
pistons facing +x (the simulator's sensor, :class:`echomark.simulate.SensorModel`, uses the
same model), so on the axis the response is 1 at every frequency and off the axis it falls,
first at the high frequencies: for the eRTIS-like 5 mm emitter the 80 kHz end of the call has
its first null at 31.5 deg.

The front end can divide this colouring out of every steered echo before its cochleogram
(:meth:`Directivity.equaliser`), so that a dish seen 40 deg off the axis gives the spectrum it
gives on the axis, as far as the noise allows.

>>> import numpy as np
>>> d = Directivity()
>>> g = d.two_way(np.array([25e3, 80e3]), np.array([[1.0, 0, 0], [0.5, 0.866, 0]]), speed_of_sound_m_s=343.0)
>>> np.round(g, 2).tolist()
[[1.0, 1.0], [0.58, -0.06]]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import j1

from ..errors import InputError

def piston_directivity(ka, sin_theta) -> np.ndarray:
    """Baffled circular piston, 2 J1(ka sin t) / (ka sin t) (1 on the axis).

    ``ka`` and ``sin_theta`` broadcast against each other.

    >>> float(piston_directivity(np.array(3.8317), 1.0).round(4))  # the first null
    0.0
    """
    x = np.asarray(ka, dtype=np.float64) * np.asarray(sin_theta, dtype=np.float64)
    small = np.abs(x) < 1e-6
    safe = np.where(small, 1.0, x)
    return np.where(small, 1.0 - x**2 / 8, 2 * j1(safe) / safe)


@dataclass(frozen=True)
class Directivity:
    """The emitter's and microphones' directivity, baffled pistons facing +x.

    Parameters
    ----------
    emitter_radius_m : float, default 0.005
        The emitter's radiating radius (the simulator's default sensor).
    mic_port_radius_m : float, default 0.0
        The microphones' port radius; 0 is omnidirectional (the simulator's default).
    max_gain_db : float, default 20
        The most the equaliser boosts a frequency: near a null of the beam there is only noise to
        boost, so the inverse is regularised (Wiener-like, ``D / (D^2 + b^2)`` whose peak gain is
        ``1 / (2 b)``).
    """

    emitter_radius_m: float = 0.005
    mic_port_radius_m: float = 0.0
    max_gain_db: float = 20.0

    def __post_init__(self):
        for name, lo, hi in (("emitter_radius_m", 0.0, 0.1), ("mic_port_radius_m", 0.0, 0.05),
                             ("max_gain_db", 0.0, 60.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or not lo <= v <= hi:
                raise InputError(f"Directivity {name} must be a number within {lo:g}..{hi:g}, got {v!r}",
                                 f"e.g. Directivity({name}={getattr(Directivity, name)})")

    def two_way(self, freqs_hz, unit, *, speed_of_sound_m_s: float) -> np.ndarray:
        """The emitter's times the microphones' factor, (n_directions, n_freqs), for echoes from the
        unit vectors ``unit`` (n, 3); 0 behind the baffle (x < 0)."""
        u = np.atleast_2d(np.asarray(unit, dtype=np.float64))
        cos = np.clip(u[:, 0] / np.linalg.norm(u, axis=1), -1.0, 1.0)
        sin = np.sqrt(1.0 - cos**2)[:, None]
        k = 2 * np.pi * np.asarray(freqs_hz, dtype=np.float64)[None, :] / speed_of_sound_m_s
        g = piston_directivity(k * self.emitter_radius_m, sin)
        if self.mic_port_radius_m > 0:
            g = g * piston_directivity(k * self.mic_port_radius_m, sin)
        return np.where(cos[:, None] < 0, 0.0, g)

    def equaliser(self, freqs_hz, unit, *, speed_of_sound_m_s: float) -> np.ndarray:
        """The regularised inverse of :meth:`two_way`, float32 (n_directions, n_freqs): 1 on the axis.

        >>> import numpy as np
        >>> e = Directivity().equaliser([40e3], [[1.0, 0, 0]], speed_of_sound_m_s=343.0)
        >>> round(float(e[0, 0]), 6)
        1.0
        """
        d = self.two_way(freqs_hz, unit, speed_of_sound_m_s=speed_of_sound_m_s)
        b = 0.5 * 10 ** (-self.max_gain_db / 20)
        # normalised so that the on-axis response (D = 1) passes unchanged
        return ((1 + b**2) * d / (d**2 + b**2)).astype(np.float32)
