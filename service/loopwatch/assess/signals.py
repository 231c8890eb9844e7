"""Signal helpers shared by the assessments: stretches in automatic, detrending, correlations.

>>> x = np.sin(2 * np.pi * np.arange(400) / 40)
>>> rho = autocorrelation(x)
>>> round(float(rho[0]), 6), int(np.argmax(rho[10:])) + 10
(1.0, 40)
"""

from __future__ import annotations

import numpy as np

#: relative spread below which a signal is taken as constant (no assessment can use it)
CONSTANT_SPREAD = 1e-9


class Unassessable(ValueError):
    """The data cannot support an assessment; the message is the reason reported with ``null``."""


def longest_run(auto: np.ndarray) -> slice:
    """The longest stretch of consecutive ``True`` samples (the first of equal ones).

    >>> longest_run(np.array([True, False, True, True, False]))
    slice(2, 4, None)
    >>> longest_run(np.array([False, False]))
    slice(0, 0, None)
    """
    a = np.asarray(auto, dtype=bool)
    if not a.any():
        return slice(0, 0)
    edges = np.diff(np.r_[0, a.astype(np.int8), 0])
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    k = int(np.argmax(stops - starts))
    return slice(int(starts[k]), int(stops[k]))


def detrend(x: np.ndarray, name: str, minimum: int) -> np.ndarray:
    """``x`` less its least-squares line; :class:`Unassessable` if too short or constant.

    >>> detrend(np.arange(5.0), "y", 3)
    Traceback (most recent call last):
    ...
    loopwatch.assess.signals.Unassessable: y is constant after removing its trend
    """
    x = np.asarray(x, dtype=np.float64)
    if len(x) < minimum:
        raise Unassessable(f"{len(x)} samples of {name}, at least {minimum} needed")
    t = np.arange(len(x), dtype=np.float64)
    t -= t.mean()
    centred = x - x.mean()
    out = centred - t * (t @ centred) / (t @ t)
    scale = max(float(np.max(np.abs(x))), 1.0)
    if float(np.std(out)) <= CONSTANT_SPREAD * scale:
        raise Unassessable(f"{name} is constant after removing its trend")
    return out


class Detrended:
    """:func:`detrend` of one signal, computed once for assessments that need different lengths.

    >>> d = Detrended(np.r_[0.0, 1.0, 0.0, 1.0], "e")
    >>> d.at_least(4).round(2).tolist()
    [-0.2, 0.6, -0.6, 0.2]
    >>> d.at_least(5)
    Traceback (most recent call last):
    ...
    loopwatch.assess.signals.Unassessable: 4 samples of e, at least 5 needed
    """

    def __init__(self, x: np.ndarray, name: str) -> None:
        self.x, self.name = np.asarray(x, dtype=np.float64), name
        self._out: np.ndarray | None = None
        self._error: Unassessable | None = None

    def at_least(self, minimum: int) -> np.ndarray:
        """The detrended signal; :class:`Unassessable` if shorter than ``minimum`` or constant."""
        if len(self.x) < minimum:
            detrend(self.x, self.name, minimum)  # raises the length's reason
        if self._out is None and self._error is None:
            try:
                self._out = detrend(self.x, self.name, 0)
            except Unassessable as exc:
                self._error = exc
        if self._error is not None:
            raise Unassessable(str(self._error))
        assert self._out is not None
        return self._out


def autocorrelation(x: np.ndarray) -> np.ndarray:
    """Biased autocorrelation of a zero-mean ``x`` at lags ``0 .. n-1``, normalised to 1 at 0."""
    n = len(x)
    size = 1 << (2 * n - 1).bit_length()
    f = np.fft.rfft(x, size)
    full = np.fft.irfft(f.real**2 + f.imag**2, size)[:n]
    return full / float(x @ x)


def cross_correlation(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``sum_t x(t) y(t+k) / (n sx sy)`` for ``k = -(n-1) .. n-1`` (index ``k + n - 1``), by FFT."""
    n = len(x)
    size = 1 << (2 * n - 1).bit_length()
    fx, fy = np.fft.rfft(x, size), np.fft.rfft(y, size)
    full = np.fft.irfft(np.conj(fx) * fy, size)
    c = np.r_[full[size - n + 1 :], full[:n]]
    return c / np.sqrt(float(x @ x) * float(y @ y))


def zero_crossings(x: np.ndarray, start: int = 0) -> np.ndarray:
    """Where ``x`` changes sign, at or after index ``start``, interpolated (fractional indices).

    >>> zero_crossings(np.array([1.0, -1.0, -1.0, 3.0]))
    array([0.5 , 2.25])
    """
    s = np.asarray(x[start:], dtype=np.float64)
    i = np.flatnonzero(np.signbit(s[:-1]) != np.signbit(s[1:]))
    return start + i + s[i] / (s[i] - s[i + 1])
