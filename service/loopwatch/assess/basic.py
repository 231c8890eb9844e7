"""Service factor, saturation, variability and set-point changes: the loop's plain facts.

>>> auto = np.array([True] * 90 + [False] * 10)
>>> service_factor(auto)
0.9
>>> saturation(np.r_[np.zeros(5), np.full(15, 50.0)], (0.0, 100.0))
0.25
"""

from __future__ import annotations

import numpy as np

#: a ``u`` within this fraction of the span from a limit counts as at the limit
LIMIT_TOLERANCE = 0.005
#: a reference step smaller than this fraction of the reference's scale is not a change
SETPOINT_TOLERANCE = 1e-6


def service_factor(auto: np.ndarray) -> float:
    """Fraction of samples in automatic."""
    return float(np.mean(auto))


def saturation(u: np.ndarray, limits: tuple[float, float]) -> float:
    """Fraction of ``u`` at (within :data:`LIMIT_TOLERANCE` of the span from) either limit."""
    low, high = limits
    tol = LIMIT_TOLERANCE * (high - low)
    return float(np.mean((u <= low + tol) | (u >= high - tol)))


def setpoint_changes(r: np.ndarray) -> int:
    """Number of samples at which the reference moved.

    >>> setpoint_changes(np.array([1.0, 1.0, 2.0, 2.0, 1.5]))
    2
    """
    scale = max(float(np.max(np.abs(r))), 1.0)
    return int(np.count_nonzero(np.abs(np.diff(r)) > SETPOINT_TOLERANCE * scale))


def variability(e: np.ndarray, sample_time: float) -> dict:
    """Standard deviation, mean and IAE (integral of ``|e|`` over time) of the control error.

    >>> variability(np.array([1.0, -1.0, 1.0, -1.0]), 2.0)
    {'std': 1.0, 'mean': 0.0, 'iae': 8.0}
    """
    return {
        "std": float(np.std(e)),
        "mean": float(np.mean(e)),
        "iae": float(np.sum(np.abs(e)) * sample_time),
    }
