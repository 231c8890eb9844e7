"""The local approach to a change of the model's parameters (Basseville and Nikiforov 1993,
sec. 4.2.9 and 7.2; Benveniste, Basseville and Moustakides 1987).

While the model ``theta0`` holds, the score of the prediction error with respect to the
parameters, ``H(k) = psi(k) e(k) / sigma`` with ``psi = -de/dtheta``, has mean zero; a change
``theta0 -> theta0 + delta / sqrt(N)`` gives the normalised sum ``zeta = N^-1/2 sum H`` the mean
``I delta`` (``I`` the Fisher information), so that ``zeta^T Sigma^-1 zeta`` is chi2(d) under no
change and non-central chi2 after it. For the ARARX innovation
``e = D(q) [A(q) y - B(q) u]`` the score directions are the filtered regressors
``psi = [-D y(k-1), ..., -D y(k-na), D u(k-nk), ..., D u(k-nk-nb+1)]``.

A change of gain or dynamics moves the innovations' correlation with these regressors long
before it grows their variance: this is the test for the gain change the variance tests miss.

``Sigma`` is the long-run covariance of ``H`` on the training record (Bartlett weights), which
is ``I`` when the innovations are white and remains right when they are not quite. On a
reduced model it is still too small out of sample: the best parameters of a misspecified model
depend on the excitation (set-point steps against load disturbances), and a training record's
own score sums to zero by construction. So ``Sigma`` is scaled by a leave-one-block-out
cross-validation on the training record (the least-squares estimate without block ``j`` is
exact at fixed ``D``: ``theta_-j = theta - G_-j^-1 Psi_j^T e_j``): the scale is the mean of
the held-out blocks' statistics divided by ``d``, when it exceeds 1. The test is run on
consecutive, non-overlapping blocks of ``N`` samples, so that its false-alarm rate is
``level`` per block, ``ARL0 = N / level``, as far as chi2(d) describes the scaled statistic.

>>> import numpy as np
>>> from loopwatch.core.noise import identify_ararx
>>> rng = np.random.default_rng(0)
>>> def loop(n, gain):
...     u = np.repeat(rng.normal(size=n // 25), 25); y = np.zeros(n)
...     for k in range(1, n):
...         y[k] = 0.9 * y[k - 1] + gain * 0.1 * u[k - 1] + 0.05 * rng.normal()
...     return u, y
>>> m = identify_ararx(*loop(4000, 1.0), na=1, nb=1, nk=1, nd=0)
>>> test = ScoreTest.fit(m, *loop(4000, 1.0), block=500, arl0=1e5)
>>> test.dof, round(test.threshold, 1)
(2, 10.6)
>>> bool(np.any(test.statistics(m, *loop(3000, 1.0)) > test.threshold))
False
>>> bool(np.any(test.statistics(m, *loop(3000, 1.3)) > test.threshold))
True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from loopwatch.core.arrays import Floats
from loopwatch.core.noise import ArarxModel, whiten


def score_directions(model: ArarxModel, u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``psi(k)`` (rows), aligned with :meth:`ArarxModel.innovations`."""
    arx = model.arx
    return filtered_directions(
        model,
        whiten(model.d, np.asarray(u, float) - arx.u0),
        whiten(model.d, np.asarray(y, float) - arx.y0),
    )


def filtered_directions(model: ArarxModel, uf: np.ndarray, yf: np.ndarray) -> np.ndarray:
    """``psi(k)`` from the filtered deviations ``u_f = D(q)(u - u0)``, ``y_f = D(q)(y - y0)``."""
    arx = model.arx
    n, lag = len(yf), arx.lag
    cols = [-yf[lag - i : n - i] for i in range(1, len(arx.a) + 1)]
    cols += [uf[lag - arx.nk - j : n - arx.nk - j] for j in range(len(arx.b))]
    return np.column_stack(cols)


def long_run_covariance(h: np.ndarray, max_lag: int) -> np.ndarray:
    """Bartlett-weighted ``sum_j (1 - |j|/m) Gamma(j)`` of the rows of ``h`` (mean removed)."""
    h = h - h.mean(axis=0)
    n = len(h)
    s: Floats = h.T @ h / n
    for j in range(1, max_lag):
        g = h[j:].T @ h[:-j] / n
        s += (1.0 - j / max_lag) * (g + g.T)
    return s


def held_out_scale(
    model: ArarxModel, u: np.ndarray, y: np.ndarray, cov: np.ndarray, block: int
) -> float:
    """Mean over training blocks of ``zeta_j^T cov^-1 zeta_j / d``, each block's score taken at
    the estimate fitted without it."""
    psi = score_directions(model, u, y)
    e = model.innovations(u, y)
    gram = psi.T @ psi
    inv = np.linalg.inv(cov)
    stats = []
    for j in range(len(e) // block):
        pj, ej = psi[j * block : (j + 1) * block], e[j * block : (j + 1) * block]
        ej = ej + pj @ np.linalg.solve(gram - pj.T @ pj, pj.T @ ej)
        zeta = pj.T @ ej / np.sqrt(block * model.sigma2)
        stats.append(float(zeta @ inv @ zeta))
    d: int = cov.shape[0]
    return float(np.mean(stats)) / d


@dataclass(frozen=True)
class ScoreTest:
    """The chi2(d) test of the normalised score over blocks of ``block`` samples."""

    block: int
    level: float
    threshold: float
    whitener: np.ndarray  # Sigma^-1/2, so that the statistic is a plain sum of squares
    sigma: float

    @property
    def dof(self) -> int:
        d: int = self.whitener.shape[0]
        return d

    @classmethod
    def fit(
        cls,
        model: ArarxModel,
        u: np.ndarray,
        y: np.ndarray,
        *,
        block: int,
        arl0: float,
        max_lag: int = 50,
    ) -> ScoreTest:
        """Sigma from the training record; the level that gives ``arl0`` samples between alarms.

        Raises ``ValueError`` when the score's covariance is singular (a regressor without
        excitation) or the training record is shorter than four blocks.
        """
        if block < 10:
            raise ValueError(f"score test block must be >= 10 samples, got {block}")
        if not arl0 > block:
            raise ValueError(f"arl0 ({arl0}) must exceed the block ({block})")
        sigma = float(np.sqrt(model.sigma2))
        h = score_directions(model, u, y) * (model.innovations(u, y) / sigma)[:, None]
        if len(h) < 4 * block:
            raise ValueError(f"{len(h)} training samples are too few for score blocks of {block}")
        cov = long_run_covariance(h, max_lag)
        w = np.linalg.eigvalsh(cov)
        if not w[0] > 1e-9 * w[-1]:
            raise ValueError(
                "the score's covariance is singular: a regressor is not excited "
                "in the training data"
            )
        cov = cov * max(1.0, held_out_scale(model, u, y, cov, block))
        w, v = np.linalg.eigh(cov)
        level = block / arl0
        return cls(block, level, float(chi2.isf(level, cov.shape[0])), (v / np.sqrt(w)).T, sigma)

    def statistics(self, model: ArarxModel, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The chi2 statistic of each complete block of a record (block ``i`` ends at innovation
        ``(i + 1) * block - 1``)."""
        return self.block_statistics(score_directions(model, u, y), model.innovations(u, y))

    def filtered_statistics(
        self, model: ArarxModel, uf: np.ndarray, yf: np.ndarray, e: np.ndarray
    ) -> np.ndarray:
        """:meth:`block_statistics` from the filtered deviations (as
        :func:`filtered_directions` takes them), a direction at a time: no matrix of the
        directions is formed, and each block's sum is numpy's pairwise one (equal to a few
        units in the last place)."""
        arx = model.arx
        lag = arx.lag
        nb = len(e) // self.block
        m = nb * self.block
        w = e[:m] / self.sigma
        cols = [(yf, lag - i, -1.0) for i in range(1, len(arx.a) + 1)]
        cols += [(uf, lag - arx.nk - j, 1.0) for j in range(len(arx.b))]
        sums = np.empty((nb, len(cols)))
        col = np.empty(m)  # one product buffer for all directions: no fresh pages per direction
        for c, (x, start, sign) in enumerate(cols):
            np.multiply(x[start : start + m], w, out=col)
            sums[:, c] = col.reshape(nb, self.block).sum(axis=1)
            if sign < 0:
                sums[:, c] *= -1.0
        sums /= np.sqrt(self.block)
        out: Floats = np.sum((sums @ self.whitener.T) ** 2, axis=1)
        return out

    def block_statistics(self, psi: np.ndarray, e: np.ndarray) -> np.ndarray:
        """:meth:`statistics` from the score directions and the innovations."""
        nb = len(e) // self.block
        m = nb * self.block
        h = psi[:m] * (e[:m] / self.sigma)[:, None]
        sums = h.reshape(nb, self.block, -1).sum(axis=1) / np.sqrt(self.block)
        out: Floats = np.sum((sums @ self.whitener.T) ** 2, axis=1)
        return out
