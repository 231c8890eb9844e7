"""The streaming kernel: one sample in, one :class:`Update` out, in O(1).

A daemon calls ``update()`` once per sample for thousands of loops, so this is the hot path, with
a budget of about a microsecond. The kernel is therefore a closure whose state lives in cell
variables, and the ARX part of it is generated for the model's orders, so that the residual is
a handful of float multiplications with no loops and no attribute look-ups (both cost more than
the arithmetic itself in CPython). Everything else is fixed code below.

Per sample it

1. forms the residual ``eps = A(q) y - B(q) u`` on the deviations from the operating point;
2. takes the variance ``sigma2 = sigma_w2 + alpha s`` with the lagged energy
   ``s = sum_{i=1..L} lambda^i u(k-i)^2``, and advances ``s`` by the recursion
   ``s <- lambda (s + u(k)^2) - lambda^(L+1) u(k-L)^2`` (the tail term removed);
3. adds ``z = eps / sigma`` to the running sums of ``z^2`` and ``z`` over a ring buffer of the
   last N values of ``z`` (the square that leaves the window is recomputed, bit for bit the
   one that entered it).

The recursion subtracts, so rounding could build up: ``s`` is re-summed exactly every L
samples and the window sums every N samples (amortised O(1)), which bounds the drift by what
one ring's worth of updates can accumulate.

The state is exported as plain lists (:func:`build` takes it back), which is what the detector
persists and what its vectorised ``process()`` continues from.
"""

from __future__ import annotations

import functools
import math
import sys
from array import array
from operator import mul
from typing import Callable

from .model import ArxModel

__all__ = ["Update", "build", "empty_state", "result_type"]


class Update:
    """The result of one ``update()``: the paper's quantities for one sample.

    Attributes are ``residual``, ``variance``, ``statistic`` (S of eq. (8), NaN until the window
    is full), ``lower``, ``upper`` (the band of (11)), ``alarm`` (True when (11) rejects),
    ``mean_statistic``, ``mean_lower``, ``mean_upper`` and ``mean_alarm`` (the mean test).
    """

    # Only the four per-sample numbers are stored. The thresholds are a class attribute of a
    # subclass made for each kernel, and the decisions are computed on demand: building the
    # object is then an allocation and four slot stores, the cheapest named
    # result in CPython (a tuple subclass costs twice as much to build).
    __slots__ = ("residual", "variance", "statistic", "mean_statistic")
    thresholds = None

    lower = property(lambda self: self.thresholds.lower)
    upper = property(lambda self: self.thresholds.upper)
    mean_lower = property(lambda self: self.thresholds.mean_lower)
    mean_upper = property(lambda self: self.thresholds.mean_upper)

    @property
    def alarm(self) -> bool:
        s, th = self.statistic, self.thresholds
        return s < th.lower or s > th.upper

    @property
    def mean_alarm(self) -> bool:
        m, th = self.mean_statistic, self.thresholds
        return m < th.mean_lower or m > th.mean_upper

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("residual", "variance", "statistic", "lower", "upper",
                                              "alarm", "mean_statistic", "mean_lower", "mean_upper",
                                              "mean_alarm")}

    def __repr__(self) -> str:
        return "Update(" + ", ".join(f"{k}={v!r}" for k, v in self.as_dict().items()) + ")"


def empty_state(model: ArxModel, lags: int, window: int) -> dict:
    """A kernel state with no history: zeros everywhere and an empty window."""
    return {"y_hist": [0.0] * len(model.a), "u_hist": [0.0] * model.u_lags,
            "u2": [0.0] * lags, "z": [0.0] * window, "filled": 0}


def _source(model: ArxModel, lags: int, window: int) -> str:
    """The Python source of the kernel factory for this model's orders."""
    na, nu = len(model.a), model.u_lags
    ys = [f"y_{i}" for i in range(1, na + 1)]
    us = [f"u_{i}" for i in range(1, nu + 1)]
    terms = "".join(f" + {a!r} * y_{i}" for i, a in enumerate(model.a, start=1))
    terms += "".join(f" - {b!r} * {'u' if model.nk + j == 0 else f'u_{model.nk + j}'}"
                     for j, b in enumerate(model.b))
    shift_y = [f"{ys[i]} = {ys[i - 1]}" for i in range(na - 1, 0, -1)] + (["y_1 = y"] if na else [])
    shift_u = [f"{us[i]} = {us[i - 1]}" for i in range(nu - 1, 0, -1)] + (["u_1 = u"] if nu else [])
    cells = ys + us + ["pz", "S", "M", "filled"] + (["pu", "s"] if lags else [])
    i8 = "\n        "
    # the operating point is subtracted only where there is one, to spare two subtractions
    offsets = "".join(f"        {v} -= {c!r}\n" for v, c in (("y", model.y0), ("u", model.u0)) if c)
    undermodelling = f"""
        var = sw + al * s
        uu = u * u
        s = lam * (s + uu) - lam_tail * u2[pu]
        u2[pu] = uu
        pu += 1
        if pu == {lags}:
            pu = 0
            s = sum(map(mul, w_rev, u2))""" if lags else """
        var = sw"""
    return f"""
def factory(sw, al, lam, lam_tail, w_rev, Result, y_hist, u_hist, u2, zs, filled, nan, pu, pz, sums):
    {', '.join(ys + ['_'])} = y_hist + [None]
    {', '.join(us + ['_'])} = u_hist + [None]
    if sums is None:
        s = sum(map(mul, w_rev, u2))
        S = sum(map(mul, zs, zs))
        M = sum(zs)
    else:
        s, S, M = sums
    # the rings are handed over oldest first; rotate them back to where they were written. The
    # window is an array of doubles, not a list: 8 bytes a slot instead of a pointer and a float
    # object (32 bytes), which is most of a loop's memory at N=500
    u2 = u2[len(u2) - pu:] + u2[:len(u2) - pu]
    zs = zs[len(zs) - pz:] + zs[:len(zs) - pz]

    def update(u, y):
        nonlocal {', '.join(cells)}
        if (u + y) * 0.0 != 0.0:
            raise ValueError(f"non-finite sample u={{u!r}}, y={{y!r}}")
{offsets}        e = y{terms}
        {i8.join(shift_y + shift_u) or 'pass'}{undermodelling}
        z = e * var ** -0.5
        old = zs[pz]
        S += z * z - old * old
        M += z - old
        zs[pz] = z
        pz += 1
        if pz == {window}:
            pz = 0
            S = sum(map(mul, zs, zs))
            M = sum(zs)
        r = Result()
        r.residual = e
        r.variance = var
        if filled == {window}:
            r.statistic = S
            r.mean_statistic = M
        else:
            filled += 1
            if filled == {window}:
                r.statistic = S
                r.mean_statistic = M
            else:
                r.statistic = r.mean_statistic = nan
        return r

    def export():
        return {{"y_hist": [{', '.join(ys)}], "u_hist": [{', '.join(us)}],
                "u2": u2[pu:] + u2[:pu],
                "z": zs[pz:] + zs[:pz], "filled": filled, "phase": [pu, pz], "sums": [s, S, M]}}

    return update, export
"""


@functools.lru_cache(maxsize=512)
def _factory(model: ArxModel, lags: int, window: int) -> Callable:
    """The compiled kernel factory for a model's orders and coefficients (cached: compiling
    costs far more than building a kernel from it)."""
    namespace = {"mul": mul}
    exec(compile(_source(model, lags, window),
                 f"<loopwatch kernel na={len(model.a)} nb={len(model.b)} nk={model.nk}>", "exec"), namespace)
    return namespace["factory"]


def double_bytes(values: array) -> bytes:
    """The little-endian float64 bytes of an ``array('d')``: how a window is saved."""
    if sys.byteorder != "little":
        values = array("d", values)
        values.byteswap()
    return values.tobytes()


def doubles(values) -> array:
    """An ``array('d')`` of a list, an array, a numpy array, or little-endian float64 bytes."""
    if isinstance(values, (bytes, bytearray)):
        out = array("d", values)
        if sys.byteorder != "little":
            out.byteswap()
        return out
    if hasattr(values, "dtype"):   # numpy: through its buffer, not element by element
        return array("d", values.astype("<f8", copy=False).tobytes())
    return array("d", values)


@functools.lru_cache(maxsize=4096)
def _weights(lam: float, lags: int) -> tuple[float, ...]:
    """``lambda^L, ..., lambda^1``: read-only, so loops with equal parameters share one tuple."""
    return tuple(lam ** (lags - j) for j in range(lags))


def result_type(thresholds) -> type:
    """The :class:`Update` subclass whose instances share ``thresholds``.

    A class costs about 1.5 KB: detectors with equal thresholds (every loop with the same
    window, level and ``chi2`` calibration) share one."""
    key = repr(sorted(thresholds.as_dict().items()))
    cls = _RESULT_TYPES.get(key)
    if cls is None:
        if len(_RESULT_TYPES) >= 4096:
            _RESULT_TYPES.pop(next(iter(_RESULT_TYPES)))
        cls = _RESULT_TYPES[key] = type("Update", (Update,), {"__slots__": (), "thresholds": thresholds})
    return cls


_RESULT_TYPES: dict[str, type] = {}


def build(model: ArxModel, sigma_w2: float, alpha: float, lam: float, lags: int, window: int,
          result: type, state: dict) -> tuple[Callable[[float, float], Update], Callable[[], dict]]:
    """Make ``(update, export)`` for a trained detector, continuing from ``state``.

    ``result`` is the :func:`result_type` of the detector's thresholds. ``state`` has ``y_hist``
    and ``u_hist`` (most recent first), ``u2`` (the last L squared input deviations, oldest
    first), ``z`` (the last N normalised residuals, oldest first) and ``filled`` (how many of
    those are real), lists of floats (``z`` may also be an array or the bytes of
    :func:`double_bytes`). ``phase`` (the ring positions) and ``sums`` (the
    running sums) are optional: with them a restored kernel continues bit for bit, without them
    the sums are recomputed exactly from the rings.
    """
    return _factory(model, lags, window)(
        float(sigma_w2), float(alpha), float(lam), float(lam) ** (lags + 1), _weights(float(lam), lags), result,
        list(state["y_hist"]), list(state["u_hist"]), list(state["u2"]), doubles(state["z"]),
        int(state["filled"]), math.nan, *state.get("phase", (0, 0)), state.get("sums"))
