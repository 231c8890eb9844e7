"""Harris index: the minimum-variance benchmark of the control error, from an AR fit.

Harris (1989), *Assessment of closed-loop performance*, Can. J. Chem. Eng. 67; Desborough and
Harris (1992). With a dead time of ``d`` samples the first ``d`` terms of the error's impulse
response ``e = psi(q) a`` cannot be changed by any controller, so the minimum achievable
variance is ``sigma_a^2 (psi_0^2 + ... + psi_{d-1}^2)``. ``psi`` comes from a least-squares AR
fit of the error. The index reported is ``sigma_mv^2 / sigma_e^2`` in ``[0, 1]``: 1 is
minimum-variance control, near 0 a loop far from it.

>>> rng = np.random.default_rng(2)
>>> a = rng.standard_normal(3600)
>>> round(harris_index(a, 1), 2)  # white error: nothing left for any controller to remove
0.99
>>> e = np.convolve(a, 0.9 ** np.arange(60))[:3600]  # slow, predictable: theory 1 - 0.9**2
>>> round(harris_index(e, 1), 2)
0.2
"""

from __future__ import annotations

import numpy as np
from scipy import linalg

from .signals import Unassessable

#: order of the AR model (Desborough and Harris use 15 to 30)
AR_ORDER = 25
#: samples needed per AR coefficient
SAMPLES_PER_COEFFICIENT = 10


#: squared ratio of the smallest to the largest Cholesky pivot below which the normal equations
#: are too ill-conditioned to trust (a near-noise-free oscillation): the SVD's least squares then
ILL_CONDITIONED = 1e-8


def _ar_coefficients(lagged: np.ndarray) -> np.ndarray:
    """Least-squares AR coefficients, ``lagged[:, 0]`` on ``lagged[:, 1:]``.

    By the normal equations (a 26x26 product and a Cholesky solve, cheaper than the SVD),
    unless they are ill-conditioned.
    """
    gram = lagged.T @ lagged
    try:
        factor = linalg.cho_factor(gram[1:, 1:], lower=True, check_finite=False)
    except linalg.LinAlgError:
        factor = None
    if factor is not None:
        pivots = np.diag(factor[0])
        if float(np.min(pivots)) ** 2 > ILL_CONDITIONED * float(np.max(pivots)) ** 2:
            return linalg.cho_solve(factor, gram[1:, 0], check_finite=False)
    coef, *_ = np.linalg.lstsq(lagged[:, 1:], lagged[:, 0], rcond=None)
    return coef


def harris_index(e: np.ndarray, dead_time: int, order: int = AR_ORDER) -> float:
    """``sigma_mv^2 / var(e)`` with dead time ``dead_time`` samples (``>= 1``)."""
    if dead_time < 1:
        raise Unassessable(f"dead time {dead_time} samples: at least 1 needed")
    x = np.asarray(e, dtype=np.float64) - float(np.mean(e))
    if len(x) < SAMPLES_PER_COEFFICIENT * order:
        raise Unassessable(
            f"{len(x)} samples, at least {SAMPLES_PER_COEFFICIENT * order} "
            f"needed for an AR({order}) fit"
        )
    lagged = np.ascontiguousarray(np.lib.stride_tricks.sliding_window_view(x, order + 1)[:, ::-1])
    coef = _ar_coefficients(lagged)
    residual = lagged[:, 0] - lagged[:, 1:] @ coef
    innovation = float(residual @ residual) / len(residual)
    psi = np.zeros(dead_time)
    psi[0] = 1.0
    for k in range(1, dead_time):
        m = min(k, order)
        psi[k] = float(coef[:m] @ psi[k - 1 :: -1][:m])
    variance = float(np.mean(x**2))
    return float(min(innovation * float(psi @ psi) / variance, 1.0))
