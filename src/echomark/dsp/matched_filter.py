"""Matched filtering with the emitted call, in the frequency domain."""

from __future__ import annotations

import numpy as np
from scipy import fft as sfft

from ..sensor.call import Call


def call_spectrum(call: Call, n_fft: int) -> np.ndarray:
    """Conjugate call spectrum scaled by the call energy: the matched filter's transfer function.

    With this scaling an echo that is an exact copy of the call with amplitude A gives a
    matched-filter peak of A.
    """
    s = call.samples
    return np.conj(sfft.rfft(s, n_fft)) / np.dot(s, s)


def matched_filter(signals, call: Call, *, n_out: int | None = None) -> np.ndarray:
    """Cross-correlate each channel with the call: output sample n is the echo arriving at n / fs.

    Parameters
    ----------
    signals : array (C, N) or (N,)
    call : Call
    n_out : int, optional
        Output length (default N).

    Returns
    -------
    array like ``signals``: ``y[n] = sum_t x[n + t] s[t] / sum s^2``.

    Examples
    --------
    >>> import numpy as np
    >>> from echomark.sensor import Call
    >>> c = Call.default()
    >>> x = np.zeros(4000); x[1000:1000 + c.samples.size] = c.samples
    >>> int(np.argmax(matched_filter(x, c)))
    1000
    """
    x = np.asarray(signals, dtype=np.float64)
    n = x.shape[-1]
    n_out = n if n_out is None else n_out
    n_fft = sfft.next_fast_len(n + call.samples.size, real=True)
    y = sfft.irfft(sfft.rfft(x, n_fft, axis=-1) * call_spectrum(call, n_fft), n_fft, axis=-1)
    return y[..., :n_out]
