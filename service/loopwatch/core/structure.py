"""Structure selection: the orders ``na``, ``nb``, the dead time ``nk`` and the noise order.

Real users rarely know their loop's dead time. Every candidate is fitted by least squares on
the first part of the training record (``estimation``) and scored on the rest (``validation``)
by a validation information criterion, ``n_v log(V) + p log(n_v)`` with ``V`` the mean square
one-step prediction error on the validation samples and ``p`` the number of parameters (Ljung,
sec. 16.4-16.5, "cross-validation" with a BIC penalty). The search is greedy, to stay cheap:

1. the dead time ``nk = 1 .. max_delay`` with ``na = nb = 2`` and a long AR noise model
   (``nd = 4``, so that a coloured equation error does not pull the delay);
2. ``na = 1 .. 3``, ``nb = 1 .. 3`` at that dead time and the next, ``nd = 4``;
3. the noise order ``nd`` (up to 60) by BIC on the equation error, raised until the
   innovations are white at low frequencies (:func:`loopwatch.core.noise.select_noise_order`).

A dead time chosen at the bound of the search is refused (the loop's real dead time may be
longer). All candidates' criterion values are returned, for the status and ``analyze``.

>>> import numpy as np
>>> rng = np.random.default_rng(2)
>>> n = 5000
>>> u = np.repeat(rng.normal(size=n // 50), 50) + 0.3 * rng.normal(size=n)
>>> y = np.zeros(n)
>>> for k in range(8, n):
...     y[k] = 0.85 * y[k - 1] + 0.3 * u[k - 7] + 0.05 * rng.normal()
>>> s = select(u, y)
>>> s.na, s.nb, s.nk, s.nd
(1, 1, 7, 0)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from loopwatch.core.noise import MAX_NOISE_ORDER, select_noise_order
from loopwatch.spec.loop import MAX_DELAY

#: the AR noise order used while the process structure is searched
SEARCH_NOISE_ORDER = 4


@dataclass(frozen=True)
class Structure:
    na: int
    nb: int
    nk: int
    nd: int
    criteria: dict[str, Any] = field(default_factory=dict)

    @property
    def bic_noise_order(self) -> int | None:
        """BIC's noise order, before the whiteness raised it (None: the structure was given,
        not selected)."""
        return bic_noise_order(self.criteria)

    def as_dict(self) -> dict[str, Any]:
        return {
            "na": self.na,
            "nb": self.nb,
            "nk": self.nk,
            "nd": self.nd,
            "criteria": self.criteria,
        }


def bic_noise_order(criteria: dict[str, Any]) -> int | None:
    """BIC's noise order from a structure's ``criteria`` (None: no noise order was selected)."""
    bic = criteria.get("noise_order_bic")
    return int(min(bic, key=bic.__getitem__)) if bic else None


def _columns(ud: np.ndarray, yd: np.ndarray, na: int, nb: int, nk: int, start: int) -> np.ndarray:
    n = len(yd)
    cols = [-yd[start - i : n - i] for i in range(1, na + 1)]
    cols += [ud[start - nk - j : n - nk - j] for j in range(nb)]
    return np.column_stack(cols)


def validation_criterion(
    ud: np.ndarray, yd: np.ndarray, na: int, nb: int, nk: int, nd: int, split: int, start: int
) -> float:
    """The criterion of one candidate: a two-step GLS fit on ``[start, split)``, scored on
    ``[split, end)`` by its one-step prediction error (:func:`criteria`)."""
    return float(criteria(ud, yd, [(na, nb, nk)], nd, split, start)[0])


def criteria(
    ud: np.ndarray,
    yd: np.ndarray,
    candidates: Sequence[tuple[int, int, int]],
    nd: int,
    split: int,
    start: int,
) -> np.ndarray:
    """:func:`validation_criterion` of each ``(na, nb, nk)``, all from one matrix of lagged
    signals and one Gram matrix of it.

    Each candidate is: least squares of ``yd`` on its regressors over the estimation rows
    ``[start, split)``, an AR(nd) fit of that equation error, least squares on the signals
    filtered by ``D(q)``, and the filtered prediction error on ``[split, end)``. A filtered
    regressor is a combination of lagged signals, so its normal equations are sums over the
    Gram matrix of the lags up to ``nd`` further back; the equation errors themselves are
    formed from the data (not from the Gram matrix), so that their sums of squares lose no
    digits. The same estimates as ``lstsq`` on the regressors, to rounding (about 1e-16
    relative in the criterion on the regulating loop).
    """
    if not candidates:
        return np.zeros(0)
    n, m = len(yd), split - start
    # the lagged signals: y lags 0 .. ya, u lags ulo .. uhi, nd further back for the filter
    ya = max(a for a, _, _ in candidates) + nd
    ulo = min(k for _, _, k in candidates)
    uhi = max(k + b - 1 for _, b, k in candidates) + nd
    ycols = np.lib.stride_tricks.sliding_window_view(yd, ya + 1)[start - ya : n - ya, ::-1]
    ucols = np.lib.stride_tricks.sliding_window_view(ud, uhi - ulo + 1)[start - uhi : n - uhi]
    x = np.concatenate((ycols, ucols[:, ::-1]), axis=1)
    # Gram over the filtered rows [start + nd, split); the first nd rows added for step 1
    gram = x[nd:m].T @ x[nd:m]
    gram1 = gram + x[:nd].T @ x[:nd] if nd else gram
    out = np.empty(len(candidates))
    groups: dict[int, list[int]] = {}
    for c, (a, b, _) in enumerate(candidates):
        groups.setdefault(a + b, []).append(c)
    for p, members in groups.items():
        idx = np.array(
            [
                [*range(1, a + 1), *(ya + 1 + k - ulo + j for j in range(b))]
                for a, b, k in (candidates[c] for c in members)
            ]
        ).reshape(len(members), p)
        sign = np.array(
            [[-1.0] * a + [1.0] * b for a, b, _ in (candidates[c] for c in members)]
        ).reshape(len(members), p)
        g1 = gram1[idx[:, :, None], idx[:, None, :]] * sign[:, :, None] * sign[:, None, :]
        theta = _solve(g1, gram1[idx, 0] * sign)
        w = _residual_weights(theta, idx, sign, x.shape[1])
        eps = x[:m] @ w.T  # the equation errors on the estimation rows
        # one step of refinement from the data's residual (corrected semi-normal equations)
        theta += _solve(g1, np.take_along_axis(x[:m].T @ eps, idx.T, axis=0).T * sign)
        w = _residual_weights(theta, idx, sign, x.shape[1])
        if nd == 0:
            v = x[m:] @ w.T
        else:
            eps = x[:m] @ w.T
            d = _ar_fits(eps, nd)
            taps = np.concatenate((np.ones((len(members), 1)), d), axis=1)
            # the filtered regressors and target as combinations of the lagged signals
            a_phi = np.zeros((len(members), p, x.shape[1]))
            a_y = np.zeros((len(members), x.shape[1]))
            rows, cols = np.arange(len(members))[:, None], np.arange(p)[None, :]
            for i in range(nd + 1):
                a_phi[rows, cols, idx + i] = sign * taps[:, i : i + 1]
                a_y[:, i] = taps[:, i]
            ak = a_phi @ gram
            gw = ak @ a_phi.transpose(0, 2, 1)
            theta = _solve(gw, np.einsum("cpq,cq->cp", ak, a_y))
            w = _residual_weights(theta, idx, sign, x.shape[1])
            r = _filtered(x[:m] @ w.T, taps)
            theta += _solve(gw, np.einsum("cpq,qc->cp", a_phi, x[nd:m].T @ r))
            w = _residual_weights(theta, idx, sign, x.shape[1])
            # equation errors from nd rows before the validation, filtered
            v = _filtered(x[m - nd :] @ w.T, taps)
        nv = len(v)
        out[members] = nv * np.log(np.mean(v * v, axis=0)) + (p + nd) * np.log(nv)
    return out


def _solve(g: np.ndarray, b: np.ndarray) -> np.ndarray:
    try:
        theta: np.ndarray = np.linalg.solve(g, b[..., None])[..., 0]
    except np.linalg.LinAlgError:
        raise ValueError(
            "the training data do not excite the candidate structures enough to compare "
            "them (a singular regressor matrix); is the input constant?"
        ) from None
    return theta


def _residual_weights(theta: np.ndarray, idx: np.ndarray, sign: np.ndarray, q: int) -> np.ndarray:
    """Rows ``w`` with ``x @ w = yd - phi @ theta`` (the target is the lagged signals' first)."""
    w = np.zeros((len(theta), q))
    w[:, 0] = 1.0
    w[np.arange(len(theta))[:, None], idx] = -sign * theta
    return w


def _filtered(r: np.ndarray, taps: np.ndarray) -> np.ndarray:
    """``sum_i taps[c, i] r(t - i, c)`` for the rows with ``nd`` predecessors, per column."""
    nd = taps.shape[1] - 1
    nv = len(r) - nd
    v: np.ndarray = r[nd:] * taps[:, 0]
    tmp = np.empty_like(v)
    for i in range(1, nd + 1):
        v += np.multiply(r[nd - i : nd - i + nv], taps[:, i], out=tmp)
    return v


def _ar_fits(eps: np.ndarray, nd: int) -> np.ndarray:
    """:func:`~loopwatch.core.noise.fit_ar` of order ``nd`` of each column of ``eps``."""
    m = len(eps)
    lagged = [eps[nd - i : m - i] for i in range(nd + 1)]
    g = np.empty((eps.shape[1], nd + 1, nd + 1))
    for i in range(nd + 1):
        for j in range(i, nd + 1):
            g[:, i, j] = g[:, j, i] = np.einsum("tc,tc->c", lagged[i], lagged[j])
    # phi = -[e(t-1) .. e(t-nd)]: normal equations G d = -b, refined once from the residual
    d = _solve(g[:, 1:, 1:], -g[:, 1:, 0])
    r = _filtered(eps, np.concatenate((np.ones((len(d), 1)), d), axis=1))
    back = np.stack([np.einsum("tc,tc->c", lagged[i], r) for i in range(1, nd + 1)], axis=1)
    refined: np.ndarray = d + _solve(g[:, 1:, 1:], -back)
    return refined


def select(
    u: np.ndarray,
    y: np.ndarray,
    *,
    na: int | None = None,
    nb: int | None = None,
    nk: int | None = None,
    max_delay: int = MAX_DELAY,
    max_order: int = 3,
    max_noise_order: int = MAX_NOISE_ORDER,
    validation: float = 0.3,
) -> Structure:
    """Choose ``na, nb, nk, nd`` on a training record (see the module docstring); an order
    given (not None) is kept and only the others are searched.

    Raises
    ------
    ValueError
        When the record is too short for the search, the input is constant, or the best dead
        time is at the bound ``max_delay``.
    """
    u = np.asarray(u, float)
    y = np.asarray(y, float)
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise ValueError("training data for structure selection are not finite")
    if np.ptp(u) <= 1e-12 * max(1.0, float(np.max(np.abs(u)))):
        raise ValueError("the training input is constant: no structure can be identified")
    top = max(max_order, na or 0, nb or 0)
    start = max(max_delay, nk or 0) + top + SEARCH_NOISE_ORDER
    split = start + int((1.0 - validation) * (len(y) - start))
    if split - start < 20 * (2 * top + SEARCH_NOISE_ORDER) or len(y) - split < 100:
        raise ValueError(
            f"{len(y)} training samples are too few for a structure search with "
            f"dead times up to {max_delay}"
        )
    ud, yd = u - u.mean(), y - y.mean()
    nd = SEARCH_NOISE_ORDER
    delays: dict[int, float] = {}
    nks: Sequence[int]
    if nk is None:
        # the search's own orders, whatever is given: a first-order search in closed loop
        # cannot tell the dead time from the feedback
        scores = criteria(ud, yd, [(2, 2, k) for k in range(1, max_delay + 1)], nd, split, start)
        delays = {k: float(v) for k, v in zip(range(1, max_delay + 1), scores)}
        nk = min(delays, key=delays.__getitem__)
        if nk == max_delay:
            raise ValueError(
                f"the dead time came out at the bound of its search ({max_delay} "
                "samples): raise the bound or give nk"
            )
        # nb = 2 in the delay search ties nk with nk + 1 when the first tap is the only one
        nks = range(nk, min(nk + 1, max_delay) + 1)
    else:
        nks = (nk,)
    nas = range(1, max_order + 1) if na is None else (na,)
    nbs = range(1, max_order + 1) if nb is None else (nb,)
    # (2, 2, nk) and (2, 2, nk + 1) were scored in the delay search already
    grid = [(a, b, k) for k in nks for a in nas for b in nbs]
    todo = [c for c in grid if not (c[:2] == (2, 2) and c[2] in delays)]
    scored = dict(zip(todo, criteria(ud, yd, todo, nd, split, start).tolist()))
    orders = {c: delays[c[2]] if c not in scored else scored[c] for c in grid}
    na, nb, nk = min(orders, key=orders.__getitem__)
    phi = _columns(ud, yd, na, nb, nk, start)
    theta, *_ = np.linalg.lstsq(phi, yd[start:], rcond=None)
    nd, bic, whiteness, held_out = select_noise_order(yd[start:] - phi @ theta, max_noise_order)
    return Structure(
        na,
        nb,
        nk,
        nd,
        {
            "delay": {str(k): round(v, 2) for k, v in delays.items()},
            "orders": {f"{a},{b},{k}": round(v, 2) for (a, b, k), v in orders.items()},
            "noise_order_bic": {str(k): round(v, 2) for k, v in bic.items()},
            "noise_order_whiteness": {str(k): round(v, 3) for k, v in whiteness.items()},
            **({} if math.isnan(held_out) else {"noise_order_held_out": round(held_out, 3)}),
        },
    )
