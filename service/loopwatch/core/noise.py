"""The noise model: ARARX ``A(q) y = B(q) u + e / D(q)`` by generalised least squares.

The paper's residual ``eps = A(q) y - B(q) u`` is white only when the process is ARX. In a
real loop it is coloured (measurement noise through ``A(q)``, load disturbances), and a test
that assumes it white over-rejects. Here the equation error is modelled as an autoregression,
``D(q) eps(t) = e(t)`` with ``D = 1 + d1 q^-1 + ... + d_nd q^-nd`` and ``e`` white, so that the
*innovation* ``e(t) = D(q) [A(q) y(t) - B(q) u(t)]`` is what the tests see (Ljung, System
Identification, 2nd ed., sec. 4.2 and 7.x; the iterative GLS of Clarke 1967).

The noise order ``nd`` is chosen by BIC on the equation error (:func:`select_noise_order`).

>>> import numpy as np
>>> rng = np.random.default_rng(0)
>>> n = 6000
>>> u = np.repeat(rng.normal(size=n // 20), 20)
>>> e = 0.05 * rng.normal(size=n)
>>> v = np.zeros(n); y = np.zeros(n)
>>> for k in range(1, n):
...     v[k] = 0.7 * v[k - 1] + e[k]                       # 1 / D(q), D = 1 - 0.7 q^-1
...     y[k] = 0.9 * y[k - 1] + 0.2 * u[k - 1] + v[k]
>>> m = identify_ararx(u, y, na=1, nb=1, nk=1, nd=1)
>>> [round(c, 2) for c in m.arx.a], [round(c, 2) for c in m.arx.b], [round(c, 1) for c in m.d]
([-0.9], [0.2], [-0.7])
>>> round(m.sigma2 ** 0.5, 3)
0.05
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from loopwatch.core.arrays import Floats
from loopwatch.core.model import ArxModel, equation_error, identify

#: the largest pole modulus of 1/D(q) accepted: beyond it the noise model is not stationary
MAX_NOISE_POLE = 0.995


@dataclass(frozen=True, slots=True)
class ArarxModel:
    """An ARX process model with the autoregressive noise model ``1 / D(q)``."""

    arx: ArxModel
    d: tuple[float, ...]
    sigma2: float

    @property
    def lag(self) -> int:
        """Samples of history before the first innovation."""
        return self.arx.lag + len(self.d)

    def innovations(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """``e(k) = D(q) eps(k)`` for ``k = lag, ..., len(y) - 1``."""
        return whiten(self.d, self.arx.residuals(u, y))

    def as_dict(self) -> dict[str, Any]:
        return {**self.arx.as_dict(), "d": list(self.d), "sigma2": self.sigma2}


def whiten(d: tuple[float, ...] | Floats, x: Floats) -> Floats:
    """``D(q) x`` for the samples that have ``len(d)`` predecessors (``len(x) - len(d)`` values);
    ``x`` may be a matrix, filtered along its rows (the regressors of a GLS step)."""
    p = len(d)
    out: Floats = x[p:].copy()
    for i, di in enumerate(d, start=1):
        out += di * x[p - i : len(x) - i]
    return out


def fit_ar(x: np.ndarray, order: int, start: int | None = None) -> tuple[np.ndarray, float]:
    """Least-squares AR(order) ``D(q) x = e``: the coefficients ``d`` and ``var e``.

    ``start`` (default ``order``) is the first sample predicted, so that fits of several orders
    can be compared on the same samples.
    """
    start = order if start is None else start
    if order == 0:
        return np.zeros(0), float(np.mean(x[start:] ** 2))
    phi = np.column_stack([-x[start - i : len(x) - i] for i in range(1, order + 1)])
    d, *_ = np.linalg.lstsq(phi, x[start:], rcond=None)
    e = x[start:] - phi @ d
    return d, float(np.mean(e**2))


def select_noise_order(eps: np.ndarray, max_order: int = 10) -> tuple[int, dict[int, float]]:
    """The noise order by BIC, ``n log var(e) + p log n``, all orders fitted on the same samples.

    >>> rng = np.random.default_rng(1)
    >>> w = rng.normal(size=5000)
    >>> select_noise_order(w - 0.8 * np.r_[0.0, w[:-1]])[0] > 2   # an MA(1) needs a long AR
    True
    >>> select_noise_order(w)[0]
    0
    """
    n = len(eps) - max_order
    bic = {}
    for p in range(max_order + 1):
        _, s2 = fit_ar(eps, p, start=max_order)
        bic[p] = float(n * np.log(s2) + p * np.log(n))
    return min(bic, key=bic.__getitem__), bic


def noise_poles(d: tuple[float, ...] | np.ndarray) -> np.ndarray:
    """Poles of ``1 / D(q)`` (the roots of ``z^nd + d1 z^(nd-1) + ... + d_nd``)."""
    return np.roots(np.r_[1.0, d]) if len(d) else np.zeros(0)


def identify_ararx(
    u: np.ndarray,
    y: np.ndarray,
    *,
    na: int,
    nb: int,
    nk: int,
    nd: int,
    iterations: int = 6,
    u0: float | None = None,
    y0: float | None = None,
) -> ArarxModel:
    """ARARX by iterated generalised least squares.

    Alternates an AR fit of the equation error with a least-squares ARX fit on the signals
    filtered by ``D(q)``; the filtered fit is the least-squares estimate of the innovation form.

    Raises
    ------
    ValueError
        On data that cannot identify the model (from :func:`loopwatch.model.identify`), and when
        the noise model ``1 / D(q)`` comes out unstable (a pole of modulus >= MAX_NOISE_POLE).
    """
    if nd < 0:
        raise ValueError(f"noise order nd must be >= 0, got {nd}")
    arx = identify(u, y, na=na, nb=nb, nk=nk, u0=u0, y0=y0)
    ud = np.asarray(u, float) - arx.u0
    yd = np.asarray(y, float) - arx.y0
    d = np.zeros(0)
    for _ in range(iterations if nd else 0):
        d, _ = fit_ar(arx.residuals(u, y), nd)
        _check_noise_filter(d)
        # the filtered signals are deviations already: the operating point stays the raw fit's
        f = identify(whiten(d, ud), whiten(d, yd), na=na, nb=nb, nk=nk, u0=0.0, y0=0.0)
        arx = ArxModel(f.a, f.b, f.nk, arx.u0, arx.y0)
    eps = equation_error(arx, ud, yd, arx.lag)
    d, _ = fit_ar(eps, nd)
    _check_noise_filter(d)
    e = whiten(d, eps)
    sigma2 = float(np.mean(e**2))
    if not sigma2 > 0:
        raise ValueError("the training innovations are identically zero: no noise to model")
    return ArarxModel(arx, tuple(float(c) for c in d), sigma2)


def _check_noise_filter(d: np.ndarray) -> None:
    poles = noise_poles(d)
    if len(poles) and np.max(np.abs(poles)) >= MAX_NOISE_POLE:
        raise ValueError(
            f"the noise model 1/D(q) is unstable or at the stability limit (pole modulus "
            f"{np.max(np.abs(poles)):.4f} >= {MAX_NOISE_POLE}): the training equation error "
            "is not stationary (a drift or an integrating disturbance?)"
        )
