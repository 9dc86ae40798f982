"""JSON read from files a user hands us: numbers bounded, nesting bounded, every failure named.

Python's ``json`` accepts ``NaN`` and ``Infinity``, reads ``1e400`` as ``inf`` and a 400-digit
integer as an int that overflows the first float or numpy conversion, and raises
``RecursionError`` on a deeply nested file. None of that is a number a sensor, a map or a model
config can hold, so it is refused here, at the boundary, with the file's name.

>>> loads_checked('{"seed": 3, "x_m": [1.5, -2]}', source="map.json")
{'seed': 3, 'x_m': [1.5, -2]}
>>> loads_checked('{"x_m": NaN}', source="map.json")  # doctest: +ELLIPSIS
Traceback (most recent call last):
...
echomark.errors.InputError: map.json: holds NaN, which is not a number a file may give (...)
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from .errors import InputError

#: digits an integer may have (a seed, a count or a nanosecond time fits; 10**18 is a very large count)
MAX_INT_DIGITS = 18
#: a float beyond this is no physical quantity and overflows float32 and most sums
MAX_ABS_FLOAT = 1e300


def _int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise _Refused(f"an integer of {len(text.lstrip('-'))} digits")
    return int(text)


def _float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v) or abs(v) > MAX_ABS_FLOAT:
        raise _Refused(f"the number {text[:40]}")
    return v


def _constant(name: str):
    raise _Refused(name)


class _Refused(ValueError):
    pass


def loads_checked(text: str, *, source: str, fix: str = "restore the file, or write it again") -> object:
    """``json.loads`` for a file's text, refusing non-finite, huge and deeply nested values."""
    try:
        return json.loads(text, parse_int=_int, parse_float=_float, parse_constant=_constant)
    except _Refused as exc:
        raise InputError(f"holds {exc}, which is not a number a file may give", fix, source) from None
    except RecursionError:
        raise InputError("is nested too deeply to be a file of ours", fix, source) from None
    except ValueError as exc:  # json.JSONDecodeError, and a text that is no UTF-8
        raise InputError(f"is not JSON ({exc})", fix, source) from None


def read_json(path, *, fix: str = "restore the file, or write it again") -> object:
    """The checked JSON content of a file (see :func:`loads_checked`); unreadable files named."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")  # a byte-order mark from a spreadsheet is no error
    except OSError as exc:
        raise InputError(f"cannot read it ({exc.strerror or exc})", "check the path and its permissions",
                         str(path)) from None
    except UnicodeDecodeError:
        raise InputError("is not text (not UTF-8)", fix, str(path)) from None
    return loads_checked(text, source=str(path), fix=fix)
