"""Maximum-likelihood estimation of the noise and undermodelling variances.

Two likelihoods estimate ``sigma_w2`` (noise), ``alpha`` and ``lambda`` (undermodelling) from the
training residuals ``eps`` and past inputs:

``diagonal`` (the default)
    ``eps(k) ~ N(0, sigma2(k))`` independently, with ``sigma2(k)`` of eq. (10). This is the very
    model that the window test (8) assumes, so its estimate makes the test's normalised
    residuals as close to unit variance as the model allows. The FIR coefficients ``eta`` are
    treated as drawn afresh at every sample, which is what makes the variance input-dependent
    but diagonal.

``marginal``
    Goodwin, Gevers and Ninness's full Gaussian likelihood
    ``eps ~ N(0, sigma_w2 I + Phi C_eta Phi^T)``, one ``eta`` for the whole record, with
    ``Phi`` the matrix of lagged inputs and ``C_eta = alpha diag(lambda^i)``. It assumes an
    open loop: the inputs independent of the noise. It is evaluated with the Woodbury identity
    and the matrix determinant lemma, so only L x L matrices are ever formed.

Under feedback that assumption fails: ``u(t-1)`` carries ``w(t-1)`` through the controller, so
an FIR on the lagged inputs can rebuild part of the noise itself, and the marginal likelihood
buys that with a huge ``alpha``. On the paper's closed loop ``marginal`` gives ``alpha`` between
about 6 and 40 against about 10^-5 for ``diagonal`` (six orders of magnitude; the note we started
from measured 10^2), and thresholds that are useless: the undermodelling variance it implies
is hundreds of times the residuals' real variance. ``tests/test_core.py`` reproduces this.

Both enforce ``sigma_w2 > 0``, ``alpha >= 0`` and ``0 < lambda < 1``, and start the optimiser
from several points, because the likelihood in ``lambda`` is often flat or has several optima.
The best finite optimum wins even when the optimiser flagged it (L-BFGS-B's line search often
stops "abnormally" right at a good optimum): it is then polished by Nelder-Mead and returned
with ``converged=False`` and the optimiser's message, never silently. Only when no start gives
a finite likelihood does :class:`EstimationError` carry the messages. A parameter that ends on
its bound is reported in :attr:`NoiseEstimate.on_bound`.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import minimize

from loopwatch.core.arrays import Floats
from loopwatch.core.undermodelling import lag_matrix

#: lambda is kept inside (LAMBDA_MIN, LAMBDA_MAX); ending on either is reported.
LAMBDA_MIN, LAMBDA_MAX = 1e-4, 1.0 - 1e-6


class EstimationError(RuntimeError):
    """The maximum-likelihood optimisation did not converge."""


@dataclass(frozen=True, slots=True)
class NoiseEstimate:
    """The estimated variances, and how the optimiser got there."""

    sigma_w2: float
    alpha: float
    lam: float
    estimator: str
    nll: float
    iterations: int = 0
    on_bound: tuple[str, ...] = field(default=())
    converged: bool = True
    message: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {
            "sigma_w2": self.sigma_w2,
            "alpha": self.alpha,
            "lambda": self.lam,
            "estimator": self.estimator,
            "nll": self.nll,
            "iterations": self.iterations,
            "on_bound": list(self.on_bound),
            "converged": self.converged,
            "message": self.message,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> NoiseEstimate:
        return cls(
            float(d["sigma_w2"]),
            float(d["alpha"]),
            float(d["lambda"]),
            str(d["estimator"]),
            float(d["nll"]),
            int(d.get("iterations", 0)),
            # interned: thousands of loops restored from disk share a handful of messages
            tuple(sys.intern(str(b)) for b in d.get("on_bound", ())),
            bool(d.get("converged", True)),
            sys.intern(str(d.get("message", ""))),
        )


def estimate(
    eps: np.ndarray,
    ud: np.ndarray,
    lags: int,
    *,
    estimator: str = "diagonal",
    noise_variance: float | None = None,
) -> NoiseEstimate:
    """Estimate ``sigma_w2, alpha, lambda`` from residuals and input deviations.

    Parameters
    ----------
    eps
        Residuals ``eps(k)`` aligned with the *last* ``len(eps)`` samples of ``ud``; ``ud`` must
        have at least ``lags`` samples more, so that every residual has its full input history.
    ud
        Input deviations ``u - u0``.
    lags
        The FIR length L; 0 disregards undermodelling (``alpha = 0``).
    estimator
        ``"diagonal"`` or ``"marginal"``.
    noise_variance
        A known ``sigma_w2``, fixed instead of estimated.

    Examples
    --------
    Residuals whose variance really is ``0.01 + 0.01 * sum 0.6^i u(k-i)^2``:

    >>> import numpy as np
    >>> from loopwatch.core.undermodelling import lagged_energy
    >>> rng = np.random.default_rng(1)
    >>> u = rng.normal(size=20000)
    >>> s2 = 0.01 + 0.01 * lagged_energy(u**2, 0.6, 10)
    >>> eps = rng.normal(size=20000) * np.sqrt(s2)
    >>> est = estimate(eps[10:], u, 10)
    >>> round(est.sigma_w2, 3), round(est.alpha, 3), round(est.lam, 1)
    (0.009, 0.01, 0.6)
    """
    eps = np.asarray(eps, float)
    ud = np.asarray(ud, float)
    start = len(ud) - len(eps)
    if start < lags:
        raise ValueError(f"need {lags} inputs of history before the first residual, got {start}")
    if len(eps) < 3 * (lags + 3):
        raise ValueError(
            f"{len(eps)} residuals are too few to estimate the variances with L={lags}"
        )
    if not (np.all(np.isfinite(eps)) and np.all(np.isfinite(ud))):
        raise ValueError("training residuals or inputs are not finite")
    e2 = eps * eps
    v = float(e2.mean())
    if v <= 0.0:
        raise ValueError(
            "the training residuals are all zero: the model reproduces the data exactly"
        )
    if lags == 0:
        s2 = float(noise_variance) if noise_variance is not None else v
        nll = 0.5 * float(np.sum(np.log(s2) + e2 / s2))
        return NoiseEstimate(s2, 0.0, 0.0, estimator, nll)
    if estimator == "diagonal":
        return _diagonal(e2, lag_matrix(ud * ud, lags, start), v, noise_variance)
    if estimator == "marginal":
        return _marginal(eps, lag_matrix(ud, lags, start), v, noise_variance)
    raise ValueError(f"unknown estimator {estimator!r}: use 'diagonal' or 'marginal'")


def _best_of(
    objective: Callable[[Floats], Any],
    starts: Sequence[Sequence[float]],
    *,
    jac: bool,
    bounds: Sequence[tuple[float, float]],
    what: str,
) -> tuple[Any, bool, str]:
    """Minimise from each start; the best finite result, polished when it did not converge."""
    # scipy has no type stubs: its OptimizeResult is Any here
    results: list[Any] = []
    messages: list[str] = []
    for x0 in starts:
        res = minimize(
            objective,
            np.asarray(x0, float),
            jac=jac,
            method="L-BFGS-B",
            bounds=bounds,
            options={"maxiter": 500},
        )
        if np.isfinite(res.fun):
            results.append(res)
        else:
            messages.append(str(res.message))
    if not results:
        raise EstimationError(
            f"{what} likelihood is not finite from any start: " + "; ".join(messages)
        )
    best = min(results, key=lambda r: r.fun)
    if best.success:
        return best, True, str(best.message)
    f = (lambda x: objective(x)[0]) if jac else objective
    polished = minimize(
        f,
        best.x,
        method="Nelder-Mead",
        bounds=bounds,
        options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 4000},
    )
    if np.isfinite(polished.fun) and polished.fun <= best.fun:
        best.x, best.fun = polished.x, polished.fun
    return best, False, f"L-BFGS-B: {best.message}; polished by Nelder-Mead: {polished.message}"


def _bounds_report(alpha: float, lam: float, alpha_floor: float) -> tuple[str, ...]:
    hit = []
    if alpha <= alpha_floor:
        hit.append("alpha at 0: no undermodelling detected")
    if lam <= LAMBDA_MIN * 1.0001:
        hit.append("lambda at its lower bound")
    if lam >= LAMBDA_MAX - 1e-6:
        hit.append("lambda at its upper bound: the undermodelling energy spreads over all L lags")
    return tuple(hit)


def _diagonal(
    e2: np.ndarray, p2: np.ndarray, v: float, noise_variance: float | None
) -> NoiseEstimate:
    """Maximise ``sum -1/2 [log sigma2 + eps^2/sigma2]`` with an analytic gradient.

    The parameters are scaled so that all are of order one: ``sigma_w2 = v x0`` and
    ``alpha = v / mean(u^2) x1``, where ``v`` is the residuals' mean square.
    """
    n, lags = p2.shape
    i = np.arange(1, lags + 1, dtype=float)
    scale_a = v / max(float(p2[:, 0].mean()), 1e-300)
    fixed = noise_variance is not None

    def unpack(x: Floats) -> tuple[float, float, float]:
        if noise_variance is not None:
            return float(noise_variance), x[0] * scale_a, x[1]
        return x[0] * v, x[1] * scale_a, x[2]

    def nll_and_grad(x: Floats) -> tuple[float, Floats]:
        sw, al, lam = unpack(x)
        w = lam**i
        s = p2 @ w
        s2 = sw + al * s
        g = 0.5 * (1.0 / s2 - e2 / (s2 * s2))  # d nll / d sigma2(k)
        nll = 0.5 * float(np.sum(np.log(s2) + e2 / s2))
        d_al = float(g @ s) * scale_a
        d_lam = al * float(g @ (p2 @ (i * lam ** (i - 1))))
        grad = [d_al, d_lam] if fixed else [float(g.sum()) * v, d_al, d_lam]
        return nll / n, np.array(grad) / n

    # Nelder-Mead needs finite bounds; 1e6 in scaled units is far beyond any sensible variance
    bounds = ([] if fixed else [(1e-8, 1e6)]) + [(0.0, 1e6), (LAMBDA_MIN, LAMBDA_MAX)]
    # a short and a long undermodelling memory can explain the same data: start from both
    starts = [
        ([] if fixed else [1.0 - frac]) + [frac / float((lam0**i).sum()), lam0]
        for lam0 in (0.3, 0.7, 0.95)
        for frac in (0.2, 0.8)
    ]
    best, converged, message = _best_of(
        nll_and_grad, starts, jac=True, bounds=bounds, what="diagonal"
    )
    sw, al, lam = unpack(best.x)
    return NoiseEstimate(
        float(sw),
        float(al),
        float(lam),
        "diagonal",
        float(best.fun * n),
        int(best.nit),
        _bounds_report(al, lam, 1e-12 * scale_a),
        converged,
        message,
    )


def marginal_nll(
    sw: float, al: float, lam: float, gram: np.ndarray, phi_e: np.ndarray, e2: float, n: int
) -> float:
    """Negative log-likelihood of ``eps ~ N(0, sw I + Phi diag(al lam^i) Phi^T)``, constant dropped.

    With ``D = C^(1/2)`` and ``M = I + D Phi^T Phi D / sw`` (L x L), Woodbury gives
    ``eps^T S^-1 eps = (e2 - (D b)^T M^-1 (D b) / sw) / sw`` with ``b = Phi^T eps``, and the
    determinant lemma ``log det S = n log sw + log det M``.
    """
    lags = len(phi_e)
    d = np.sqrt(al * lam ** np.arange(1, lags + 1, dtype=float))
    m = np.eye(lags) + (d[:, None] * gram * d[None, :]) / sw
    chol = np.linalg.cholesky(m)
    db = d * phi_e
    x = np.linalg.solve(chol, db)
    quad = (e2 - float(x @ x) / sw) / sw
    logdet: float = n * np.log(sw) + 2.0 * float(np.sum(np.log(np.diag(chol))))
    return 0.5 * (logdet + quad)


def _marginal(
    eps: np.ndarray, phi: np.ndarray, v: float, noise_variance: float | None
) -> NoiseEstimate:
    """Maximise the stochastic-embedding marginal likelihood over log-scaled parameters.

    The logarithmic scaling lets the optimiser cover the many decades that alpha can take here.
    """
    n: int
    lags: int
    n, lags = phi.shape
    gram = phi.T @ phi
    phi_e = phi.T @ eps
    e2 = float(eps @ eps)
    scale_a = v / max(float(np.mean(phi[:, 0] ** 2)), 1e-300)
    fixed = noise_variance is not None

    def unpack(x: Floats) -> tuple[float, float, float]:
        sw = float(noise_variance) if noise_variance is not None else v * np.exp(x[0])
        la, ll = x[-2], x[-1]
        return (
            sw,
            scale_a * np.exp(la),
            LAMBDA_MIN + (LAMBDA_MAX - LAMBDA_MIN) / (1.0 + np.exp(-ll)),
        )

    def objective(x: Floats) -> float:
        try:
            return marginal_nll(*unpack(x), gram, phi_e, e2, n) / n
        except np.linalg.LinAlgError:
            return math.inf

    starts = [
        ([] if fixed else [0.0]) + [la0, ll0] for la0 in (-6.0, 0.0, 6.0) for ll0 in (-1.0, 2.0)
    ]
    bounds = ([] if fixed else [(-30.0, 5.0)]) + [(-40.0, 40.0), (-14.0, 14.0)]
    best, converged, message = _best_of(
        objective, starts, jac=False, bounds=bounds, what="marginal"
    )
    sw, al, lam = unpack(best.x)
    return NoiseEstimate(
        float(sw),
        float(al),
        float(lam),
        "marginal",
        float(best.fun * n),
        int(best.nit),
        _bounds_report(al, lam, scale_a * np.exp(-39.9)),
        converged,
        message,
    )
