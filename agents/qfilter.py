"""Zero-phase low-pass Q-filter for iteration-domain learning (numpy only).

ILC applies the filter to a whole finished iteration, so it may be non-causal: the filter below
multiplies the spectrum by the real, positive Butterworth magnitude ``1 / (1 + (f/fc)^(2n))``
(the same magnitude as a forward-backward ``filtfilt`` of an order-``n`` Butterworth), so it adds
no phase. The signal is extended by odd reflection about both end points before the FFT, so the
filtered signal keeps its end values and no wrap-around step is created.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from agents.errors import InvalidAgentConfigError

__all__ = ["ZeroPhaseLowPass"]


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
        ext = np.concatenate([head, a, tail], axis=0)
        n_fft = ext.shape[0]
        spec = np.fft.rfft(ext, axis=0) * self.gain(n_fft)[:, None]
        out = np.fft.irfft(spec, n=n_fft, axis=0)[T - 1 : 2 * T - 1]
        return out[:, 0] if flat else out
