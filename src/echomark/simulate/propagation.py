"""Propagation in air: spherical spreading and atmospheric absorption (ISO 9613-1:1993).

The absorption coefficient follows the standard's formulae (clause 6 and annex B: oxygen and
nitrogen relaxation frequencies, saturation vapour pressure), which it declares valid well into
the ultrasound used for scale modelling; at 50 kHz in room air (20 degC, 50 %) it is 1.66 dB/m.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..sensor.call import speed_of_sound

REFERENCE_PRESSURE_KPA = 101.325
REFERENCE_TEMPERATURE_K = 293.15
TRIPLE_POINT_K = 273.16


def absorption_db_per_m(f_hz, *, temperature_c: float = 20.0, humidity_pct: float = 50.0,
                        pressure_kpa: float = REFERENCE_PRESSURE_KPA):
    """Pure-tone atmospheric absorption coefficient (dB/m), ISO 9613-1.

    Parameters
    ----------
    f_hz : float or array
    temperature_c : float
    humidity_pct : float
        Relative humidity, 0-100 %.
    pressure_kpa : float

    Examples
    --------
    >>> round(float(absorption_db_per_m(1000.0)) * 1000, 2)  # dB/km at 20 degC, 50 %
    4.66
    """
    if not 0 <= humidity_pct <= 100:
        raise InputError(f"relative humidity must be within 0-100 %, got {humidity_pct}",
                         "give humidity_pct in percent within 0-100, e.g. 50 (not a fraction)")
    if pressure_kpa <= 0:
        raise InputError(f"pressure must be positive, got {pressure_kpa} kPa",
                         "give pressure_kpa in kPa above 0, e.g. 101.325 (sea level)")
    f = np.asarray(f_hz, dtype=np.float64)
    T = temperature_c + 273.15
    if T <= 0:
        raise InputError(f"temperature {temperature_c} degC is not physical",
                         "give temperature_c (--temperature-c) in degC above -273.15, e.g. 20")
    pr = pressure_kpa / REFERENCE_PRESSURE_KPA
    psat_rel = 10 ** (-6.8346 * (TRIPLE_POINT_K / T) ** 1.261 + 4.6151)
    h = humidity_pct * psat_rel / pr  # molar concentration of water vapour, %
    tr = T / REFERENCE_TEMPERATURE_K
    fr_o = pr * (24 + 4.04e4 * h * (0.02 + h) / (0.391 + h))
    fr_n = pr * tr ** -0.5 * (9 + 280 * h * np.exp(-4.170 * (tr ** (-1 / 3) - 1)))
    return 8.686 * f**2 * (
        1.84e-11 / pr * tr**0.5
        + tr**-2.5 * (0.01275 * np.exp(-2239.1 / T) / (fr_o + f**2 / fr_o)
                      + 0.1068 * np.exp(-3352.0 / T) / (fr_n + f**2 / fr_n))
    )


def propagation_factor(f_hz, distance_m, *, temperature_c: float = 20.0, humidity_pct: float = 50.0,
                       pressure_kpa: float = REFERENCE_PRESSURE_KPA, spreading: bool = True):
    """Complex pressure factor over a path: ``exp(-2j pi f d / c) * 10^(-alpha d / 20) / d``.

    Delay, absorption and (unless ``spreading=False``) spherical spreading re 1 m, in the
    ``exp(+j w t)`` convention of numpy's FFT (a delay multiplies the spectrum by exp(-j w d / c)).
    Broadcasts ``f_hz`` against ``distance_m``.
    """
    f = np.asarray(f_hz, dtype=np.float64)
    d = np.asarray(distance_m, dtype=np.float64)
    if np.any(d <= 0):
        raise InputError("path lengths must be positive",
                         "give every distance_m in metres above 0 (no point on the emitter or a microphone)")
    c = speed_of_sound(temperature_c)
    alpha = absorption_db_per_m(f, temperature_c=temperature_c, humidity_pct=humidity_pct, pressure_kpa=pressure_kpa)
    out = np.exp(-2j * np.pi * f * d / c) * 10 ** (-alpha * d / 20)
    return out / d if spreading else out
