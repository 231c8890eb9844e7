"""The window test: statistic (8), decision (11), the mean test and their calibration.

With the normalised residuals ``z(k) = eps(k) / sigma(k)``, the variance statistic over the last
N samples is ``S(t) = sum z(k)^2`` and the mean statistic is ``M(t) = sum z(k)``. H0 (no change)
is rejected at level ``level`` when ``S`` leaves ``[lower, upper]`` or ``M`` leaves
``[mean_lower, mean_upper]``.

Calibrations
------------
``chi2`` (the paper's)
    Assumes the ``z(k)`` independent N(0, 1): ``S ~ chi2(N)`` and ``M ~ N(0, N)``. The
    thresholds are ``chi2.ppf(level/2, N)`` and ``chi2.ppf(1 - level/2, N)``.

``scaled``
    Real normalised residuals are neither independent nor exactly of unit variance: an ARX model
    of an output-error process leaves ``w(t) - a w(t-1)`` in its equation error (lag-1
    autocorrelation about -0.46 on the paper's loop), and the undermodelling law is only an
    average. ``scaled`` estimates the window sums' mean and variance from the training ``z``,

        ``E S = N m2``,  ``var S = N sum_{|j|<J} (1 - |j|/N) gamma_j(z^2)``

    (biased autocovariances ``gamma_j`` of ``z^2``, all lags ``|j| < N``), and matches a
    ``g chi2(h)`` law to them: ``g = var S / (2 E S)``, ``h = 2 (E S)^2 / var S``. The mean test
    gets ``N(N m1, var M)`` the same way. It assumes that the training record is long compared
    with the correlation time of ``z^2`` and representative of normal operation (the same input
    amplitudes and reference pattern). It fails when the training data are short compared with
    N (the variance estimate then has a relative error of order ``sqrt(N / n)``), and when the
    correlation extends beyond ``J`` lags, as it does for a slow periodic reference.

>>> lower, upper = chi2_band(500, 0.05)
>>> round(lower, 1), round(upper, 1)
(439.9, 563.9)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, overload

import numpy as np
from scipy.stats import chi2, norm

from loopwatch.core.arrays import Flags, Floats


@dataclass(frozen=True, slots=True)
class Thresholds:
    """The band of each test, and where it came from."""

    lower: float
    upper: float
    mean_lower: float
    mean_upper: float
    calibration: str = "chi2"
    scale: float = 1.0  # g of g*chi2(h); 1 for chi2
    dof: float = 0.0  # h of g*chi2(h); N for chi2

    def as_dict(self) -> dict[str, str | float]:
        return {
            "lower": self.lower,
            "upper": self.upper,
            "mean_lower": self.mean_lower,
            "mean_upper": self.mean_upper,
            "calibration": self.calibration,
            "scale": self.scale,
            "dof": self.dof,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Thresholds:
        fields: dict[str, Any] = {
            k: (str(v) if k == "calibration" else float(v)) for k, v in d.items()
        }
        return cls(**fields)

    @overload
    def rejects(self, statistic: float, mean_statistic: float) -> tuple[bool, bool]: ...
    @overload
    def rejects(self, statistic: Floats, mean_statistic: Floats) -> tuple[Flags, Flags]: ...
    def rejects(self, statistic: float | Floats, mean_statistic: float | Floats) -> tuple[Any, Any]:
        """The decisions (11) of the variance test and of the mean test, for numbers or arrays
        alike (False while the window is not full: the statistics are NaN then).

        >>> Thresholds(1.0, 5.0, -2.0, 2.0).rejects(9.0, 0.0)
        (True, False)
        """
        return (
            (statistic < self.lower) | (statistic > self.upper),
            (mean_statistic < self.mean_lower) | (mean_statistic > self.mean_upper),
        )


def band_severity(statistic: float, lower: float, upper: float) -> float:
    """How far ``statistic`` is outside its band ``[lower, upper]``, in band widths; inside, minus
    the distance to the nearer edge (so that the loops nearest their thresholds rank first).

    >>> band_severity(700.0, 400.0, 600.0), band_severity(450.0, 400.0, 600.0)
    (0.5, -0.25)
    """
    width = upper - lower
    return (
        (statistic - upper)
        if statistic > upper
        else (lower - statistic)
        if statistic < lower
        else -min(statistic - lower, upper - statistic)
    ) / width


def chi2_band(window: int, level: float) -> tuple[float, float]:
    """``(c_{level/2}, c_{1-level/2})`` of chi2(window), the decision (11)."""
    return float(chi2.ppf(level / 2.0, window)), float(chi2.ppf(1.0 - level / 2.0, window))


def chi2_thresholds(window: int, level: float) -> Thresholds:
    """The paper's calibration: ``S ~ chi2(N)``, ``M ~ N(0, N)``."""
    lower, upper = chi2_band(window, level)
    half = float(norm.ppf(1.0 - level / 2.0) * np.sqrt(window))
    return Thresholds(lower, upper, -half, half, "chi2", 1.0, float(window))


def _window_sum_variance(x: np.ndarray, window: int) -> float:
    """``var(sum of `window` consecutive x)`` from the autocovariances of ``x``."""
    n = len(x)
    xc = x - x.mean()
    # All lags below the window, with the biased (divide-by-n) autocovariances: this is a Bartlett
    # lag-window estimate of the spectrum at zero, hence never negative. Truncating it earlier
    # would cut its variance but can make it negative on periodic data.
    lags = min(window, n)
    # autocovariances by FFT, padded against wrap-around
    f = np.fft.rfft(xc, 2 * n)
    acov = np.fft.irfft(f * np.conj(f))[:lags] / n
    j = np.arange(lags)
    weight = np.where(j == 0, 1.0, 2.0) * (1.0 - j / window)
    return float(window * np.sum(weight * acov))


def scaled_thresholds(z: np.ndarray, window: int, level: float) -> Thresholds:
    """Thresholds matched to the training ``z``'s window-sum mean and variance (see module doc).

    Raises
    ------
    ValueError
        When there are fewer training residuals than twice the window, or the estimated
        window-sum variance is not positive.
    """
    z = np.asarray(z, float)
    if len(z) < 2 * window:
        raise ValueError(
            f"'scaled' calibration needs at least 2 windows of training residuals "
            f"({2 * window}), got {len(z)}"
        )
    z2 = z * z
    mean_s = window * float(z2.mean())
    var_s = _window_sum_variance(z2, window)
    var_m = _window_sum_variance(z, window)
    if not (var_s > 0.0 and var_m > 0.0):
        raise ValueError(
            "the estimated window-sum variance is not positive; use calibration 'chi2'"
        )
    g = var_s / (2.0 * mean_s)
    h = 2.0 * mean_s * mean_s / var_s
    centre = window * float(z.mean())
    half = float(norm.ppf(1.0 - level / 2.0) * np.sqrt(var_m))
    return Thresholds(
        g * float(chi2.ppf(level / 2.0, h)),
        g * float(chi2.ppf(1.0 - level / 2.0, h)),
        centre - half,
        centre + half,
        "scaled",
        g,
        h,
    )


def window_sums(history: np.ndarray, x: np.ndarray, window: int, block: int = 65536) -> np.ndarray:
    """Sums of the last ``window`` values of ``concat(history, x)`` ending at each ``x[k]``.

    ``history`` holds the ``window`` values before ``x`` (zeros where none exist). Both may have
    leading dimensions (rows summed independently, in one pass: a batch's two statistics). The
    cumulative sum restarts every ``block`` samples, so that its rounding error stays bounded by
    the block rather than growing with the record.
    """
    ext = np.concatenate((history, x), axis=-1)
    n = x.shape[-1]
    out = np.empty(x.shape)
    for b in range(0, n, block):
        # c[i] = ext[b] + ... + ext[b + i], so the window ending at x[b + k] is c[k + N] - c[k]
        c = np.cumsum(ext[..., b : b + block + window], axis=-1)
        m = min(block, n - b)
        np.subtract(c[..., window : window + m], c[..., :m], out=out[..., b : b + m])
    return out
