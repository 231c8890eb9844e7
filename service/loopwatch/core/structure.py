"""Structure selection: the orders ``na``, ``nb``, the dead time ``nk`` and the noise order.

Real users rarely know their loop's dead time. Every candidate is fitted by least squares on
the first part of the training record (``estimation``) and scored on the rest (``validation``)
by a validation information criterion, ``n_v log(V) + p log(n_v)`` with ``V`` the mean square
one-step prediction error on the validation samples and ``p`` the number of parameters (Ljung,
sec. 16.4-16.5, "cross-validation" with a BIC penalty). The search is greedy, to stay cheap:

1. the dead time ``nk = 1 .. max_delay`` with ``na = nb = 2`` and a long AR noise model
   (``nd = 4``, so that a coloured equation error does not pull the delay);
2. ``na = 1 .. 3``, ``nb = 1 .. 3`` at that dead time and the next, ``nd = 4``;
3. the noise order ``nd`` by BIC on the equation error
   (:func:`loopwatch.core.noise.select_noise_order`).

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

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from loopwatch.core.noise import fit_ar, select_noise_order, whiten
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

    def as_dict(self) -> dict[str, Any]:
        return {
            "na": self.na,
            "nb": self.nb,
            "nk": self.nk,
            "nd": self.nd,
            "criteria": self.criteria,
        }


def _columns(ud: np.ndarray, yd: np.ndarray, na: int, nb: int, nk: int, start: int) -> np.ndarray:
    n = len(yd)
    cols = [-yd[start - i : n - i] for i in range(1, na + 1)]
    cols += [ud[start - nk - j : n - nk - j] for j in range(nb)]
    return np.column_stack(cols)


def validation_criterion(
    ud: np.ndarray, yd: np.ndarray, na: int, nb: int, nk: int, nd: int, split: int, start: int
) -> float:
    """The criterion of one candidate: a two-step GLS fit on ``[start, split)``, scored on
    ``[split, end)`` by its one-step prediction error."""
    phi = _columns(ud, yd, na, nb, nk, start)
    target = yd[start:]
    m = split - start
    theta, *_ = np.linalg.lstsq(phi[:m], target[:m], rcond=None)
    eps = target - phi @ theta
    if nd:
        d, _ = fit_ar(eps[:m], nd)
        theta, *_ = np.linalg.lstsq(whiten(d, phi[:m]), whiten(d, target[:m]), rcond=None)
        eps = whiten(d, target - phi @ theta)
    v = eps[m - len(target) + len(eps) :] if nd else eps[m:]
    nv = len(v)
    p = na + nb + nd
    return float(nv * np.log(np.mean(v * v)) + p * np.log(nv))


def select(
    u: np.ndarray,
    y: np.ndarray,
    *,
    na: int | None = None,
    nb: int | None = None,
    nk: int | None = None,
    max_delay: int = MAX_DELAY,
    max_order: int = 3,
    max_noise_order: int = 10,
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
        delays = {
            k: validation_criterion(ud, yd, 2, 2, k, nd, split, start)
            for k in range(1, max_delay + 1)
        }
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
    orders = {
        (a, b, k): delays[k]
        if (a, b) == (2, 2) and k in delays
        else validation_criterion(ud, yd, a, b, k, nd, split, start)
        for k in nks
        for a in nas
        for b in nbs
    }
    na, nb, nk = min(orders, key=orders.__getitem__)
    phi = _columns(ud, yd, na, nb, nk, start)
    theta, *_ = np.linalg.lstsq(phi, yd[start:], rcond=None)
    nd, bic = select_noise_order(yd[start:] - phi @ theta, max_noise_order)
    return Structure(
        na,
        nb,
        nk,
        nd,
        {
            "delay": {str(k): round(v, 2) for k, v in delays.items()},
            "orders": {f"{a},{b},{k}": round(v, 2) for (a, b, k), v in orders.items()},
            "noise_order_bic": {str(k): round(v, 2) for k, v in bic.items()},
        },
    )
