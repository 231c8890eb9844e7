"""The undermodelling variance of the stochastic embedding approach, eq. (10) of the paper.

The unmodelled dynamics are an FIR model ``phi(k)^T eta`` on the past inputs with independent
coefficients ``E[eta_i^2] = alpha * lambda^i``. Under "no change" the residual variance is then

    ``sigma2(k) = sigma_w2 + alpha * sum_{i=1..L} lambda^i u(k-i)^2``

where ``u`` is the input's deviation from the operating point. The sum is called the lagged
*energy* here. This module has the vectorised path; the streaming O(1) recursion lives in the
detector's kernel (:mod:`loopwatch.core.kernel`) and is tested against :func:`lagged_energy`.

>>> import numpy as np
>>> u = np.array([1.0, 2.0, 0.0, 0.0])
>>> lagged_energy(u**2, lam=0.5, lags=2).tolist()   # k=1: 0.5*1; k=2: 0.5*4 + 0.25*1; k=3: 0.25*4
[0.0, 0.5, 2.25, 1.0]
"""

from __future__ import annotations

import functools

import numpy as np


def weights(lam: float, lags: int) -> np.ndarray:
    """``[lambda^1, ..., lambda^L]``: the variance of each FIR coefficient divided by alpha."""
    return lam ** np.arange(1, lags + 1, dtype=float)


def lagged_energy(u2: np.ndarray, lam: float, lags: int, ahead: int = 0) -> np.ndarray:
    """``s(k) = sum_{i=1..L} lambda^i u2(k-i)`` for every k, with zeros before the first sample,
    and for ``ahead`` more k after the last (the energy the next samples will start from).

    Computed as a direct convolution (no recursion, hence no cancellation), which makes it the
    exact reference that the streaming recursion is held to.
    """
    u2 = np.asarray(u2, float)
    n = len(u2) + ahead
    if lags == 0 or len(u2) == 0:
        return np.zeros(n)
    return np.convolve(u2, _taps(float(lam), lags))[:n]


#: the longest kernel numpy convolves by its own unrolled loop (a longer one costs a BLAS dot
#: call per output sample, far more than its multiplications)
SHORT_TAPS = 8


def lagged_energy_by_pieces(u2: np.ndarray, lam: float, lags: int) -> np.ndarray:
    """:func:`lagged_energy` (``ahead = 0``) as the sum of convolutions of at most
    :data:`SHORT_TAPS` taps each, shifted: the same terms summed in another order (equal to a
    few units in the last place; every term is >= 0, so nothing cancels). For whole-record
    passes; a fit keeps :func:`lagged_energy`, so that its estimates stay where they are."""
    u2 = np.asarray(u2, float)
    n = len(u2)
    out = np.zeros(n)
    if lags == 0 or n < 2:
        return out
    w = _taps(float(lam), lags)[1:]  # lambda^1.. : s(k) = sum_t w[t] u2(k - 1 - t)
    for j in range(0, min(lags, n - 1), SHORT_TAPS):
        part = np.convolve(u2[: n - 1 - j], w[j : j + SHORT_TAPS])[: n - 1 - j]
        if j == 0:
            out[1:] = part
        else:
            out[1 + j :] += part
    return out


@functools.lru_cache(maxsize=1024)
def _taps(lam: float, lags: int) -> np.ndarray:
    """``[0, lambda^1, ..., lambda^L]`` (read-only; a detector's batches all use the same)."""
    taps = np.concatenate(([0.0], weights(lam, lags)))
    taps.flags.writeable = False
    return taps


def lag_matrix(x: np.ndarray, lags: int, start: int) -> np.ndarray:
    """Rows ``[x(k-1), ..., x(k-L)]`` for ``k = start, ..., len(x) - 1`` (``start >= lags``)."""
    x = np.asarray(x, float)
    n = len(x)
    return (
        np.column_stack([x[start - i : n - i] for i in range(1, lags + 1)])
        if lags
        else np.zeros((n - start, 0))
    )
