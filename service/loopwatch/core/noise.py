"""The noise model: ARARX ``A(q) y = B(q) u + e / D(q)`` by generalised least squares.

The paper's residual ``eps = A(q) y - B(q) u`` is white only when the process is ARX. In a
real loop it is coloured (measurement noise through ``A(q)``, load disturbances), and a test
that assumes it white over-rejects. Here the equation error is modelled as an autoregression,
``D(q) eps(t) = e(t)`` with ``D = 1 + d1 q^-1 + ... + d_nd q^-nd`` and ``e`` white, so that the
*innovation* ``e(t) = D(q) [A(q) y(t) - B(q) u(t)]`` is what the tests see (Ljung, System
Identification, 2nd ed., sec. 4.2 and 7.x; the iterative GLS of Clarke 1967).

The noise order ``nd`` is chosen by BIC on the equation error and raised until the innovations
are white at low frequencies too (:func:`select_noise_order`).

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

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import solve_triangular

from loopwatch.core.arrays import Floats
from loopwatch.core.calibration import inflation_se, long_run_variance
from loopwatch.core.model import ArxModel, equation_error, identify

#: the largest noise order searched: whitening a slow load down to its own frequencies takes
#: tens of lags
MAX_NOISE_ORDER = 60
#: the largest order BIC chooses among (the first step of :func:`select_noise_order`)
BIC_NOISE_ORDER = 10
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
    lagged = _lagged(x, order, start)
    d = _coefficients(_triangle(lagged), order, lagged)
    e = x[start:] - lagged[:, :order] @ d
    return d, float(np.mean(e**2))


def _lagged(x: np.ndarray, order: int, start: int) -> np.ndarray:
    """The columns ``-x(t-1) .. -x(t-order)`` and ``x(t)`` for ``t = start .. len(x) - 1``."""
    cols = [-x[start - i : len(x) - i] for i in range(1, order + 1)]
    return np.column_stack([*cols, x[start:]])


def _triangle(lagged: np.ndarray) -> np.ndarray:
    """The upper triangle ``r`` of ``lagged = Q r`` (rows up to sign): the Cholesky factor of
    its Gram matrix, a tenth of a QR's cost; the QR where the Gram is singular to rounding."""
    try:
        r: np.ndarray = np.linalg.cholesky(lagged.T @ lagged).T
    except np.linalg.LinAlgError:
        r = np.asarray(np.linalg.qr(lagged, mode="r"))
    return r


def _coefficients(r: np.ndarray, order: int, lagged: np.ndarray) -> np.ndarray:
    """The AR(order) coefficients from the triangular factor ``r`` of :func:`_lagged`'s columns
    (of its first ``order`` lags and the target, its last column; :func:`_triangle`); least
    squares where the lags are collinear (a record with no noise)."""
    d = np.zeros(0)
    if order:
        diag = np.abs(np.diag(r)[:order])
        if diag.min() > 1e-12 * max(diag.max(), 1e-300):
            d = solve_triangular(r[:order, :order], r[:order, -1])
        else:
            d, *_ = np.linalg.lstsq(lagged[:, :order], lagged[:, -1], rcond=None)
    return d


def select_noise_order(
    eps: np.ndarray,
    max_order: int = MAX_NOISE_ORDER,
    bic_order: int = BIC_NOISE_ORDER,
    validation: float = 0.3,
) -> tuple[int, dict[int, float], dict[int, float], float]:
    """The noise order: BIC's, raised until the whitened error is white at low frequencies.

    1. BIC, ``n log var(e) + p log n`` for the orders up to ``bic_order``, all fitted on the
       same samples (one triangular factor: its leading columns are every lower order's fit);
    2. from BIC's order up to ``max_order``, the first whose innovations' long-run variance
       over ``n / 20`` samples (the longest the calibration measures,
       :func:`~loopwatch.core.calibration.long_run_variance`) is within two of its standard
       errors (:func:`~loopwatch.core.calibration.inflation_se`) of their variance; where none
       is, the order where that ratio is the smallest. An order whose ``1 / D`` has a pole at
       ``MAX_NOISE_POLE`` or beyond is not a candidate: the record cannot tell it from a drift.
       Step 2 is taken only where BIC's order is not white on the last ``validation`` of the
       record either (fitted on the rest, the same test over a twentieth of it): a
       correlation that the held-out part does not show is the fit's own (a few set-point
       steps' transients), not a load's, and a long noise model would only learn it.

    One-step prediction weighs every frequency alike, so BIC stops at an order that leaves a
    slow load in the innovations: a small share of their variance, but one the mean CUSUMs sum
    over hundreds of samples (``docs/method.md``, "Slow loads: the noise order"). Returns the
    order, the BIC values, the long-run variance ratios of the candidates of step 2 (BIC's
    order the first of them) and BIC's order's ratio on the held-out part (NaN: not needed).

    >>> rng = np.random.default_rng(1)
    >>> w = rng.normal(size=5000)
    >>> select_noise_order(w - 0.8 * np.r_[0.0, w[:-1]], 10)[0] > 2   # an MA(1) needs a long AR
    True
    >>> select_noise_order(w, 10)[0]
    0
    """
    eps = np.asarray(eps, float)
    # at least ten samples a coefficient: a short record's search stops short of the bound
    p_max = max(0, min(max_order, len(eps) // 10))
    n = len(eps) - p_max
    lagged = _lagged(eps, p_max, p_max)
    r = _triangle(lagged)
    # the residual sum of squares of order p: the last column's squares from row p down
    rss = np.cumsum((r[:, -1] ** 2)[::-1])[::-1]
    bic = {
        p: float(n * np.log(rss[p] / n) + p * np.log(n)) for p in range(min(bic_order, p_max) + 1)
    }
    best = min(bic, key=bic.__getitem__)
    bandwidth = max(1, n // 20)
    limit = 1.0 + 2.0 * inflation_se(bandwidth, n)
    ratios: dict[int, float] = {}
    held_out = math.nan
    for p in range(best, p_max + 1):
        d = _coefficients(r, p, lagged)
        if p > best and np.max(np.abs(noise_poles(d))) >= MAX_NOISE_POLE:
            continue
        ratios[p] = _whiteness(lagged[:, -1] - lagged[:, :p] @ d, bandwidth)
        if ratios[p] <= limit:
            return p, bic, ratios, held_out
        if p == best:
            held_out = _held_out_whiteness(eps, best, validation)
            # the same bound: a twentieth of any length has the same relative error
            if held_out <= limit:
                return best, bic, ratios, held_out
    return min(ratios, key=ratios.__getitem__), bic, ratios, held_out


def _whiteness(e: np.ndarray, bandwidth: int) -> float:
    """The Bartlett long-run variance of ``e`` over its variance (1: white; 1 where ``e`` is
    identically 0)."""
    variance = float(np.var(e))
    return long_run_variance(e, bandwidth) / variance if variance > 0 else 1.0


def _held_out_whiteness(eps: np.ndarray, order: int, validation: float) -> float:
    """:func:`_whiteness` over a twentieth of the last ``validation`` of ``eps``, whitened by
    an AR(order) fitted on the rest."""
    split = int((1.0 - validation) * len(eps))
    d, _ = fit_ar(eps[:split], order)
    e = whiten(d, eps[split - order :])
    return _whiteness(e, max(1, len(e) // 20))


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
        the noise model ``1 / D(q)`` comes out unstable (a pole of modulus >= MAX_NOISE_POLE:
        :class:`UnstableNoiseModel`).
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


class UnstableNoiseModel(ValueError):
    """The noise model ``1 / D(q)`` came out with a pole of modulus ``pole >= MAX_NOISE_POLE``."""

    def __init__(self, message: str, pole: float) -> None:
        super().__init__(message)
        self.pole = pole


def _check_noise_filter(d: np.ndarray) -> None:
    poles = noise_poles(d)
    if len(poles) and np.max(np.abs(poles)) >= MAX_NOISE_POLE:
        raise UnstableNoiseModel(
            f"the noise model 1/D(q) is unstable or at the stability limit (pole modulus "
            f"{np.max(np.abs(poles)):.4f} >= {MAX_NOISE_POLE}): the training equation error "
            "is not stationary (a drift or an integrating disturbance?)",
            float(np.max(np.abs(poles))),
        )
