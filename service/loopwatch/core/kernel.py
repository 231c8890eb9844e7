"""The streaming kernel: one sample in, the paper's four numbers out, in O(1).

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
   one that entered it);
4. returns the tuple ``(residual, variance, statistic, mean_statistic)`` (:data:`FIELDS`), the
   two statistics NaN until the window is full. A tuple, not a named object: the cheapest
   result to build (``benchmarks/README.md``, "What the hot path's shape is for").

The recursion subtracts, so rounding could build up where the input's energy falls by orders
of magnitude within L samples and lambda is near 1 (the error of the large terms stays while
the sum becomes small). So ``s`` is replaced every L samples by an exact sum: one that is
accumulated over the ring's pass without subtraction, ``h <- lambda (h + u(k)^2)`` from 0 (two
operations a sample: cheaper than an L-term sum at each wrap, ``benchmarks/README.md``). The
window sums are re-summed every N samples. Both bound the drift by what one ring's worth of
updates can accumulate (amortised O(1)).

The state is the closure's cells: :func:`export` reads them by name into plain lists (which
:func:`build` takes back), which is what the detector persists and what its vectorised
``process()`` continues from (a second closure to export them would cost every loop memory).
"""

from __future__ import annotations

import functools
import math
import sys
from array import array
from collections.abc import Callable, Iterable, Mapping
from operator import mul
from typing import Any

import numpy as np

from loopwatch.core.arrays import Floats
from loopwatch.core.model import ArxModel

__all__ = ["FIELDS", "KernelState", "Step", "build", "empty_state", "export", "result"]

#: What ``update()`` returns, in order.
FIELDS = ("residual", "variance", "statistic", "mean_statistic")

#: ``update(u, y) -> (residual, variance, statistic, mean_statistic)``.
Step = Callable[[float, float], tuple[float, float, float, float]]
#: A kernel's state as plain data (see :func:`build` for its keys): what a file or the wire holds.
KernelState = dict[str, Any]
#: ``(sigma_w2, alpha, lambda, lambda^(L+1))``: the variance law's numbers, as a kernel uses them.
Constants = tuple[float, float, float, float]


def empty_state(model: ArxModel, lags: int, window: int) -> KernelState:
    """A kernel state with no history: zeros everywhere and an empty window."""
    return {
        "y_hist": [0.0] * len(model.a),
        "u_hist": [0.0] * model.u_lags,
        "u2": [0.0] * lags,
        "z": [0.0] * window,
        "filled": 0,
    }


def _source(model: ArxModel, lags: int, window: int, owner: Constants | None = None) -> str:
    """The Python source of the kernel factory for this model's orders: a factory of ``step``,
    or (``owner``) of ``step`` and ``update``, the same body on the same cells, where ``update``
    keeps the residual and its variance in cells of their own (``e``, ``var``; :func:`result`
    reads them) and returns ``det`` (one call a sample, not two; a cell is the cheapest place to
    keep a result: no tuple to build). An owner's kernels have its :data:`Constants` written
    into their code, as the model's coefficients are: a constant is cheaper to load than a cell."""
    template = _template(model, lags, window, owner)
    head, rest = template.split("    def {name}(u, y):\n", 1)
    body, _ = rest.split("    {returns}\n", 1)
    body = "    def {name}(u, y):\n" + body

    def function(name: str, finish: str) -> str:
        return body.replace("{name}", name).replace("{finish}", finish)

    step = function(
        "step",
        f"if filled == {window}:\n            return e, var, S, M\n        return e, var, nan, nan",
    )
    if owner is None:
        return head + step + "    return step\n"
    # update() needs no look at the window's fill: result() makes it when asked
    update = function("update", "return det").replace(
        "        nonlocal ", "        nonlocal e, var, ", 1
    )
    return head + "    e, var = last\n" + step + update + "    return step, update\n"


def _template(model: ArxModel, lags: int, window: int, owner: Constants | None) -> str:
    """The factory's source with the kernel's name and its last line left as ``{name}`` and
    ``{finish}`` (and the factory's return as ``{returns}``); an ``owner``'s rings are a list."""
    na, nu = len(model.a), model.u_lags
    ys = [f"y_{i}" for i in range(1, na + 1)]
    us = [f"u_{i}" for i in range(1, nu + 1)]
    terms = "".join(f" + {a!r} * y_{i}" for i, a in enumerate(model.a, start=1))
    terms += "".join(
        f" - {b!r} * {'u' if model.nk + j == 0 else f'u_{model.nk + j}'}"
        for j, b in enumerate(model.b)
    )
    shift_y = [f"{ys[i]} = {ys[i - 1]}" for i in range(na - 1, 0, -1)] + (["y_1 = y"] if na else [])
    shift_u = [f"{us[i]} = {us[i - 1]}" for i in range(nu - 1, 0, -1)] + (["u_1 = u"] if nu else [])
    cells = ys + us + ["pz", "S", "M", "filled"] + (["pu", "s", "h"] if lags else [])
    i8 = "\n        "
    # the operating point is subtracted only where there is one, to spare two subtractions
    offsets = "".join(f"        {v} -= {c!r}\n" for v, c in (("y", model.y0), ("u", model.u0)) if c)
    # the variance law's numbers: the factory's arguments, or an owner's written in
    sw, al, lam, tail = (
        ("sw", "al", "lam", "lam_tail") if owner is None else (repr(c) for c in owner)
    )
    # the squared input that leaves the lagged energy is read back from its ring, bit for bit
    # the one that entered; h is the exact sum of this pass over the ring, which s becomes when
    # the pass is complete
    undermodelling = (
        f"""
        var = {sw} + {al} * s
        uu = u * u
        s = {lam} * (s + uu) - {tail} * rv[pu]
        h = {lam} * (h + uu)
        rv[pu] = uu
        pu += 1
        if pu == {lags}:
            pu = 0
            s = h
            h = 0.0"""
        if lags
        else f"""
        var = {sw}"""
    )
    end = lags + window
    # the window's exact sums: numpy's for a long window (the faster there), Python's for a short one
    view = (
        f"to_numpy(rv[{lags}:])"
        if owner is not None
        else f"frombuffer(rv, float, {window}, {8 * lags})"
    )
    resum = (
        f"v = {view}\n            S = float(v @ v)\n            M = float(v.sum())"
        if window >= 64
        else f"S = sum(map(mul, rv[{lags}:], rv[{lags}:]))\n            M = sum(rv[{lags}:])"
    )
    # a detector's own update() (not the daemon's step) reads and writes its rings as a list:
    # cheaper item access for more memory (figures in benchmarks/README.md)
    rings = "ring.tolist()" if owner is not None else "memoryview(ring)"
    return f"""
def factory(sw, al, lam, lam_tail, w_rev, y_hist, u_hist, u2, zs, filled, pu, pz, sums, det, last):
    {", ".join(ys + ["_"])} = y_hist + [None]
    {", ".join(us + ["_"])} = u_hist + [None]
    if sums is None:
        s = sum(map(mul, w_rev, u2))
        S = sum(map(mul, zs, zs))
        M = sum(zs)
    else:
        s, S, M = sums
    # Both rings in one array of doubles, the L squared inputs then the N normalised residuals,
    # rotated back to where they were written (they are handed over oldest first): a quarter
    # of a list's memory, read and written through a memoryview.
    ring = array("d", u2[len(u2) - pu:] + u2[:len(u2) - pu]) + zs[len(zs) - pz:] + zs[:len(zs) - pz]
    rv = {rings}
    pz += {lags}
    h = 0.0   # this pass's sum so far, by the very recursion that update() runs
    for uu in ring[:pu]:
        h = lam * (h + uu)

    def {{name}}(u, y):
        nonlocal {", ".join(cells)}
        if (u + y) * 0.0:   # NaN is true and 0.0 false: a comparison less than "!= 0.0"
            raise ValueError(f"non-finite sample u={{u!r}}, y={{y!r}}")
{offsets}        e = y{terms}
        {i8.join(shift_y + shift_u) or "pass"}{undermodelling}
        z = e / sqrt(var)   # correctly rounded, as process()'s: a power of -0.5 is neither
        old = rv[pz]
        d = z - old
        S += d * (z + old)   # z^2 - old^2 in one operation less, and more accurately
        M += d
        rv[pz] = z
        pz += 1
        if pz == {end}:
            pz = {lags}
            {resum}
            filled = {window}
        {{finish}}

    {{returns}}
"""


@functools.lru_cache(maxsize=512)
def _factory(
    model: ArxModel, lags: int, window: int, owner: Constants | None = None
) -> Callable[..., Any]:
    """The compiled kernel factory for a model's orders and coefficients, and an owner's
    constants (cached: compiling costs far more than building a kernel from it)."""
    # globals of the kernel, not cells: a cell is memory in every loop
    namespace: dict[str, Any] = {
        "mul": mul,
        "array": array,
        "frombuffer": np.frombuffer,
        "to_numpy": np.array,
        "sqrt": math.sqrt,
        "nan": math.nan,
    }
    exec(
        compile(
            _source(model, lags, window, owner),
            f"<loopwatch kernel na={len(model.a)} nb={len(model.b)} nk={model.nk}>",
            "exec",
        ),
        namespace,
    )
    factory: Callable[..., Any] = namespace["factory"]
    return factory


def double_bytes(values: array[float]) -> bytes:
    """The little-endian float64 bytes of an ``array('d')``: how a window is saved."""
    if sys.byteorder != "little":
        values = array("d", values)
        values.byteswap()
    return values.tobytes()


def doubles(values: bytes | bytearray | Floats | Iterable[float]) -> array[float]:
    """An ``array('d')`` of a list, an array, a numpy array, or little-endian float64 bytes."""
    if isinstance(values, (bytes, bytearray)):
        out = array("d", values)
        if sys.byteorder != "little":
            out.byteswap()
        return out
    if hasattr(values, "astype"):  # numpy: through its buffer, not element by element
        return array("d", values.astype("<f8", copy=False).tobytes())
    return array("d", values)


@functools.lru_cache(maxsize=4096)
def _weights(lam: float, lags: int) -> tuple[float, ...]:
    """``lambda^L, ..., lambda^1``: read-only, so loops with equal parameters share one tuple."""
    return tuple(lam ** (lags - j) for j in range(lags))


def build(
    model: ArxModel,
    sigma_w2: float,
    alpha: float,
    lam: float,
    lags: int,
    window: int,
    state: Mapping[str, Any],
    owner: Any = None,
    last: tuple[float, float] = (math.nan, math.nan),
) -> Any:
    """Make ``update`` for a trained detector, continuing from ``state`` (:func:`export` gives
    the state back).

    ``update(u, y)`` returns the tuple of :data:`FIELDS`. ``state`` has ``y_hist``
    and ``u_hist`` (most recent first), ``u2`` (the last L squared input deviations, oldest
    first), ``z`` (the last N normalised residuals, oldest first) and ``filled`` (how many of
    those are real), lists of floats (``z`` may also be an array or the bytes of
    :func:`double_bytes`). ``phase`` (the ring positions) and ``sums`` (the
    running sums) are optional: with them a restored kernel continues bit for bit, without them
    the sums are recomputed exactly from the rings.

    With an ``owner`` (a detector), the pair ``(step, update)`` on one state, where
    ``update(u, y)`` returns ``owner`` and :func:`result` reads what it gave; ``last`` is the
    ``(residual, variance)`` it starts from (NaN, or what the kernel it replaces gave).
    """
    pu, pz = state.get("phase", (0, 0))
    filled = int(state["filled"])
    if filled < window:
        # a window that is filling starts at the ring's start, so that it is full when the ring
        # wraps (then the kernel marks it so) and until then holds pz - L values
        pz = filled
    constants = (float(sigma_w2), float(alpha), float(lam), float(lam) ** (lags + 1))
    return _factory(model, lags, window, None if owner is None else constants)(
        *constants,
        _weights(float(lam), lags),
        list(state["y_hist"]),
        list(state["u_hist"]),
        list(state["u2"]),
        doubles(state["z"]),
        filled,
        pu,
        pz,
        state.get("sums"),
        owner,
        last,
    )


def result(update: Callable[..., Any], window: int) -> tuple[float, float, float, float]:
    """What the owner's ``update`` (of :func:`build`) gave last, as :data:`FIELDS`: the two
    statistics NaN until the window is full (all four NaN before its first sample)."""
    cells = dict(zip(update.__code__.co_freevars, update.__closure__ or ()))
    e, var = cells["e"].cell_contents, cells["var"].cell_contents
    if cells["filled"].cell_contents < window:
        return e, var, math.nan, math.nan
    return e, var, cells["S"].cell_contents, cells["M"].cell_contents


def export(update: Step, model: ArxModel, lags: int) -> KernelState:
    """The state of the kernel ``update`` (made by :func:`build` for ``model`` and ``lags``), in
    the form that :func:`build` takes."""
    cells = dict(
        zip(update.__code__.co_freevars, (c.cell_contents for c in update.__closure__ or ()))
    )
    rv = cells["rv"]
    # the daemon's kernel views an array; a detector's own update() keeps a list
    ring: array[float] = rv.obj if isinstance(rv, memoryview) else array("d", rv)  # type: ignore[assignment]
    pu, pz = cells.get("pu", 0), cells["pz"]
    window = len(ring) - lags
    return {
        "y_hist": [cells[f"y_{i}"] for i in range(1, len(model.a) + 1)],
        "u_hist": [cells[f"u_{i}"] for i in range(1, model.u_lags + 1)],
        "u2": ring[pu:lags].tolist() + ring[:pu].tolist(),
        "z": ring[pz:] + ring[lags:pz],
        # all once the ring has wrapped since the window began filling (the kernel marks that),
        # else those written since the ring's start (where build() begins a filling window)
        "filled": window if cells["filled"] == window else pz - lags,
        "phase": [pu, pz - lags],
        "sums": [cells.get("s", 0.0), cells["S"], cells["M"]],
    }
