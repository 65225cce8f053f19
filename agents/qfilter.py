"""Zero-phase low-pass Q-filter for iteration-domain learning (numpy only).

ILC applies the filter to a whole finished iteration, so it may be non-causal: the filter below
multiplies the spectrum by the real, positive Butterworth magnitude ``1 / (1 + (f/fc)^(2n))``
(the same magnitude as a forward-backward ``filtfilt`` of an order-``n`` Butterworth), so it adds
no phase. The signal is extended by odd reflection about both end points before the FFT, so the
filtered signal keeps its end values and no wrap-around step is created. The extension is then
padded up to a length whose only prime factors are 2, 3 and 5 (an FFT of a length with a large
prime factor, 3·10000 − 2 = 2·53·283 for a 10-s iteration at 1 kHz, is three times slower); the
padding, a linear ramp between the extension's two ends, sits a whole iteration away from the
samples kept.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from agents.errors import InvalidAgentConfigError

__all__ = ["ZeroPhaseLowPass", "fast_length"]


def fast_length(n: int) -> int:
    """The smallest ``m >= n`` whose prime factors are 2, 3 and 5 (FFT lengths numpy is fast at)."""
    best = 1
    while best < n:
        best *= 2
    p5 = 1
    while p5 < best:
        p35 = p5
        while p35 < best:
            m = p35
            while m < n:
                m *= 2
            best = min(best, m)
            p35 *= 3
        p5 *= 5
    return best


class ZeroPhaseLowPass:
    """Zero-phase low-pass filter along axis 0 of ``(T, n)`` signals sampled every ``dt`` s.

    Args:
        cutoff_hz: frequency (Hz) where the gain is 1/2 (-6 dB, as for ``filtfilt``).
        dt: sample period (s).
        order: Butterworth order ``n`` of the magnitude ``1 / (1 + (f/fc)^(2n))``.
    """

    def __init__(self, cutoff_hz: float, dt: float, order: int = 2) -> None:
        if not (math.isfinite(cutoff_hz) and cutoff_hz > 0):
            raise InvalidAgentConfigError(
                f"Q-filter cutoff must be a positive Hz value, got {cutoff_hz}"
            )
        if not (math.isfinite(dt) and dt > 0) or cutoff_hz >= 0.5 / dt:
            raise InvalidAgentConfigError(
                f"Q-filter cutoff {cutoff_hz} Hz must lie below the Nyquist frequency {0.5 / dt} Hz"
            )
        if int(order) != order or order < 1:
            raise InvalidAgentConfigError(f"Q-filter order must be a positive integer, got {order}")
        self.cutoff_hz = float(cutoff_hz)
        self.dt = float(dt)
        self.order = int(order)
        self._gain_cache: dict[int, NDArray[np.float64]] = {}

    def gain(self, n_fft: int) -> NDArray[np.float64]:
        """Filter magnitude at the ``rfft`` frequencies of an ``n_fft``-sample signal."""
        cached = self._gain_cache.get(n_fft)
        if cached is not None:
            return cached
        f = np.fft.rfftfreq(n_fft, self.dt)
        g = np.asarray(1.0 / (1.0 + (f / self.cutoff_hz) ** (2 * self.order)), dtype=np.float64)
        self._gain_cache[n_fft] = g
        return g

    def __call__(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Filtered copy of ``x`` (shape ``(T,)`` or ``(T, n)``)."""
        a = np.asarray(x, dtype=np.float64)
        flat = a.ndim == 1
        if flat:
            a = a[:, None]
        T = a.shape[0]
        if T < 2:
            return np.array(x, dtype=np.float64, copy=True)
        # Odd extension: [2 x0 - x reversed, x, 2 xT - x reversed] keeps value and slope at ends.
        head = 2.0 * a[0] - a[T - 1 : 0 : -1]
        tail = 2.0 * a[-1] - a[-2::-1]
        n_fft = fast_length(3 * T - 2)
        # The padding ramps from the tail's last value to the head's first, so the periodic
        # signal the FFT sees has no jump where it wraps around.
        ramp = np.arange(1, n_fft - (3 * T - 2) + 1)[:, None] / (n_fft - (3 * T - 2) + 1)
        pad = tail[-1] + (head[0] - tail[-1]) * ramp
        ext = np.concatenate([head, a, tail, pad], axis=0)
        spec = np.fft.rfft(ext, axis=0) * self.gain(n_fft)[:, None]
        out = np.fft.irfft(spec, n=n_fft, axis=0)[T - 1 : 2 * T - 1]
        return out[:, 0] if flat else out
