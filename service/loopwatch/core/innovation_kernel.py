"""The streaming form of the whitened-innovation monitor: one sample in, O(1).

Per sample, as :class:`loopwatch.core.innovation.InnovationMonitor` does on a whole record:

1. the equation error ``eps = A(q) y - B(q) u`` on the deviations from the operating point;
2. the innovation ``e = D(q) eps`` and the filtered input ``u_f = D(q) u``;
3. the variance ``sigma_e2 + alpha s`` with the lagged energy of ``u_f`` advanced by the
   recursion of :mod:`loopwatch.core.kernel` (replaced by an exact pass sum every L samples);
4. ``z = e / sigma`` and the four CUSUMs of :mod:`loopwatch.core.sequential`, each restarted at
   0 when it crosses its threshold; the variance decrease reads ``e / sigma_e`` instead
   (:meth:`~loopwatch.core.innovation.InnovationMonitor.on_noise_floor`), and the mean and
   variance-increase tests ``z`` with their allowance for the gain's error
   (:attr:`~loopwatch.core.innovation.InnovationMonitor.bias_factor`).

``update(u, y, tested=True)`` returns ``(innovation, variance, z, alarms, variance_statistic,
mean_statistic)``: ``alarms`` a bit mask of the tests that crossed at this sample (bit i for
``calibration.tests[i]``; :data:`OUTSIDE_TRAINING` for a sample where the variance law
extrapolates beyond its training range or the input changed by more than in training
(:meth:`~loopwatch.core.innovation.InnovationMonitor.outside`), held unless
``monitor.hold_outside`` is False), and the two statistics the larger of the variance (mean) CUSUMs
as a fraction of its threshold, before a crossing's restart (so above 1 exactly when a bit of
theirs is set). The first ``model.lag`` samples fill the histories and return NaN and 0. A
sample with ``tested=False`` (manual, after a gap) carries the filters on and leaves the
CUSUMs where they are (its statistics are theirs, its mask 0). Like the paper's kernel it is
generated Python for the model's orders, so that the arithmetic is plain float operations on
local cells; :func:`export` reads the cells into plain data that :func:`build` takes back, so
that a kernel restored from a file goes on exactly as if it had never stopped.

:func:`build` gives the same kernel compiled (``core/_innovation.c``, built as the package
installs) unless told otherwise (``compiled=False``, or ``LOOPWATCH_KERNEL=python``): the same
sums in the same order, so the same numbers bit for bit, and the same cells by the same names,
so that a state of one restores into the other (``tests/test_innovation_compiled.py``). The
generated Python is its reference; the C is for speed (``benchmarks/README.md``).

>>> import numpy as np
>>> from loopwatch.core.innovation import InnovationMonitor
>>> from loopwatch.sim.regulation import regulating_fopdt
>>> loop = regulating_fopdt(seed=4)
>>> tr = loop.run(5000)
>>> mon = InnovationMonitor.fit(tr.u, tr.y, arl0=604_800)
>>> update = build(mon)
>>> test = loop.run(3000)
>>> z = [update(u, y)[2] for u, y in zip(test.u, test.y)][mon.model.lag:]
>>> bool(np.allclose(z, mon.normalised(test.u, test.y), rtol=1e-9, atol=1e-12))
True
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from loopwatch.core import sequential
from loopwatch.core.innovation import InnovationMonitor

#: ``update(u, y, tested=True) -> (innovation, variance, z, alarm, variance_statistic,
#: mean_statistic)``, ``alarm`` a bit per test that crossed its threshold.
InnovationStep = Callable[..., tuple[float, float, float, int, float, float]]
#: ``(innovation, variance, z, alarm mask, variance statistic, mean statistic)`` as arrays
Rows = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
#: a kernel's state as plain data (its cells by name): what :func:`export` gives
InnovationState = dict[str, Any]
#: the alarm mask's bit of a sample held because the input is outside the training's range
#: (``InnovationMonitor.variance_max``, ``change_max``): not tested, the CUSUMs hold
OUTSIDE_TRAINING = 1 << len(sequential.TESTS)
#: past inputs beyond the noise filter's kept in named cells before a ring takes over: a shift
#: is one load and one store, the ring's index arithmetic about eight
NAMED_EXTRA = 8


def layout(monitor: InnovationMonitor) -> tuple[int, bool, int, bool]:
    """``(lags, hold_change, window, change)``: the energy's L (0 without undermodelling),
    whether the CUSUMs hold on the input's change over L samples against its largest in
    training, the rings' length (one index for both) and whether the energy is of the change."""
    lags = monitor.lags if monitor.noise.alpha > 0.0 else 0
    hold_change = math.isfinite(monitor.change_max) and monitor.lags > 0
    window = monitor.lags if lags or hold_change else 0
    return lags, hold_change, window, monitor.input_change and bool(lags)


class _Term(NamedTuple):
    """One CUSUM's increment, as both kernels write it: a mean test adds ``read - k0`` (an
    increase) or subtracts ``read + k0`` (a decrease); a variance test adds ``k0 + k1 read``;
    each at most ``cap`` (:attr:`~loopwatch.core.sequential.Cusum.cap`)."""

    read: str  # z, zu, zd (mean); ee, zv, zz (the variance tests' squares)
    k0: float
    k1: float
    inv_h: float
    cap: float


def _terms(monitor: InnovationMonitor) -> list[_Term]:
    """The increments of ``monitor``'s tests, what each reads as
    :meth:`~loopwatch.core.innovation.InnovationMonitor._read` does: ``e / sigma_e`` on the
    noise floor; with an allowance, ``z`` less it in a mean test's direction and
    ``z / sqrt(1 + ab^2)`` squared for the variance increase; else ``z``."""
    bias = monitor.bias_factor
    out = []
    for t in monitor.calibration.tests:
        if t.kind == "mean":
            read = ("zu" if t.sign > 0 else "zd") if bias else "z"
            out.append(_Term(read, 0.5 * t.design, 0.0, 1.0 / t.h, t.cap))
        else:
            r = t.design if t.sign > 0 else 1.0 / t.design
            square = "ee" if monitor.on_noise_floor(t) else ("zv" if t.sign > 0 and bias else "zz")
            out.append(_Term(square, -0.5 * math.log(r), 0.5 * (1.0 - 1.0 / r), 1.0 / t.h, t.cap))
    return out


def _inverse_sd(monitor: InnovationMonitor) -> float:
    """``1 / sigma_e``, by which a test on the noise floor reads ``e``."""
    return 1.0 / math.sqrt(monitor.noise.sigma_w2)


def _source(monitor: InnovationMonitor) -> str:
    """The kernel factory's source for a fitted monitor: its coefficients are literals, so
    that the per-sample arithmetic reads no cells but the state."""
    m, arx, noise = monitor.model, monitor.model.arx, monitor.noise
    na, nd, nk, nb = len(arx.a), len(m.d), arx.nk, len(arx.b)
    lags, hold_change, window, change = layout(monitor)
    lam = float(noise.lam)
    nr = nk + nb - 1  # past inputs the process part needs
    ring = nr > nd + NAMED_EXTRA  # a long dead time reads a ring, not named cells
    ys = [f"y_{i}" for i in range(1, na + 1)]
    us = [f"u_{i}" for i in range(1, (nd if ring else max(nd, nr)) + 1)]
    ps = [f"p_{i}" for i in range(1, nd + 1)]
    tests = monitor.calibration.tests
    gs = [f"g_{i}" for i in range(len(tests))]
    cells = (
        ys
        + us
        + ps
        + gs
        + ["filled"]
        + (["pu"] if window else [])
        + (["s", "h"] if lags else [])
        + (["q"] if change or hold_change else [])
        + (["c", "hc"] if hold_change else [])
        + (["pr"] if ring else [])
    )

    def past_u(j: int) -> str:
        if j == 0:
            return "u"
        if not ring:
            return f"u_{j}"
        # the ring holds lag j at (pr - j) mod nr: lag nr is the slot pr itself, next written
        return "uring[pr]" if j == nr else f"uring[pr - {j}]"

    eps = (
        "y"
        + "".join(f" + {c!r} * y_{i}" for i, c in enumerate(arx.a, start=1))
        + "".join(f" - {c!r} * {past_u(nk + j)}" for j, c in enumerate(arx.b))
    )
    e = "eps" + "".join(f" + {c!r} * p_{i}" for i, c in enumerate(m.d, start=1))
    uf = "u" + "".join(f" + {c!r} * u_{i}" for i, c in enumerate(m.d, start=1))
    shifts = (
        [f"{ys[i]} = {ys[i - 1]}" for i in range(na - 1, 0, -1)]
        + (["y_1 = y"] if na else [])
        + [f"{us[i]} = {us[i - 1]}" for i in range(len(us) - 1, 0, -1)]
        + (["u_1 = u"] if us else [])
        + [f"{ps[i]} = {ps[i - 1]}" for i in range(nd - 1, 0, -1)]
        + (["p_1 = eps"] if nd else [])
    )
    if ring:
        shifts += ["uring[pr] = u", "pr += 1", f"if pr == {nr}:", "    pr = 0"]
    i8, i12 = "\n        ", "\n            "
    # the change of u_f (undermodelling.input: change, and the change hold), 0 at the first
    # u_f, as the record's
    lines = ["x = uf - q", "q = uf", "xx = x * x"] if change or hold_change else []
    if lags:
        sq = "xx" if change else "uu"
        lines += [] if change else ["uu = uf * uf"]
        lines += [
            f"s = {lam!r} * (s + {sq}) - {lam ** (lags + 1)!r} * er[pu]",
            f"h = {lam!r} * (h + {sq})",
            f"er[pu] = {sq}",
        ]
    if hold_change:
        # the plain sum of the last L changes (this one with them): the same ring index
        lines += ["c = c + xx - cr[pu]", "hc = hc + xx", "cr[pu] = xx"]
    if window:
        # the exact sums of the last L samples replace the recursions once a round
        lines += ["pu += 1", f"if pu == {window}:", "    pu = 0"]
        lines += ["    s = h", "    h = 0.0"] if lags else []
        lines += ["    c = hc", "    hc = 0.0"] if hold_change else []
    energy = "".join(i8 + line for line in lines)
    var = f"{noise.sigma_w2!r} + {noise.alpha!r} * s" if lags else f"{noise.sigma_w2!r}"
    steps: list[str] = []
    held_lines: list[str] = []
    # each kind's statistic (the larger ratio of its tests) is kept as the tests go: a clipped
    # test's ratio is 0.0, which changes no larger one (all are >= 0), so it stores nothing
    stat = {"variance": "sv", "mean": "sm"}
    # the allowance 2 b(k) = bias_factor |u_f| / sigma(k) of the mean and variance-up tests
    bias = monitor.bias_factor
    seen: set[str] = set()
    i12, i16 = "\n            ", "\n                "
    for i, (t, term) in enumerate(zip(tests, _terms(monitor))):
        if t.kind == "mean" and t.sign < 0:
            # g + ((-z) - c) is g - (z + c) exactly: one negation fewer (so the increment is
            # at most cap where z + c is at least -cap)
            inc, op, bound = f"{term.read} + {term.k0!r}", "-= inc if inc >", -term.cap
        elif t.kind == "mean":
            inc, op, bound = f"{term.read} - {term.k0!r}", "+= inc if inc <", term.cap
        else:
            inc, op, bound = f"{term.k0!r} + {term.k1!r} * {term.read}", "+= inc if inc <", term.cap
        add = f"inc = {inc}{i12}g_{i} {op} {bound!r} else {bound!r}"
        v, ratio = stat[t.kind], f"g_{i} * {term.inv_h!r}"
        if t.kind in seen:
            clipped = ""
            keep = [f"r = {ratio}", f"if r > {v}:", f"    {v} = r"]
        else:
            clipped = f"{i16}{v} = 0.0"
            keep = [f"{v} = {ratio}"]
            seen.add(t.kind)
        held_lines += keep
        # the ratio before the restart, so that a crossing shows as a statistic above 1; a
        # statistic held at 0 cannot cross (h > 0), and its ratio is 0 * (1/h) = 0.0
        steps.append(f"""
            {add}
            if g_{i} < 0.0:
                g_{i} = 0.0{clipped}
            else:
                {i16.join(keep)}
                if g_{i} > {t.h!r}:
                    g_{i} = 0.0
                    alarm |= {1 << i}""")
    # the first u_f's change is 0: q starts at that u_f
    first_change = (
        f"\n            if filled == {nd}:\n                q = uf" if change or hold_change else ""
    )
    held = i8.join(held_lines)
    allowance = (
        i8
        + i8.join(
            [
                f"ab = {bias!r} * (uf if uf > 0.0 else -uf) / sd",
                "zu = z - ab",
                "zd = z + ab",
                "zv = zz / (1.0 + ab * ab)",  # the square of z / sqrt(1 + ab^2), no root
            ]
        )
        if bias
        else ""
    )
    # the square of e / sigma_e, for a test on the noise floor (as InnovationMonitor._read)
    floor = (
        f"\n        ee = e * {_inverse_sd(monitor)!r}\n        ee = ee * ee"
        if any(monitor.on_noise_floor(t) for t in tests)
        else ""
    )
    stats = ", ".join(stat.values())
    zero = [c for c in cells if c not in ("filled", "pu", "pr")]
    restore = "".join(
        f"\n        {c} = float(state[{c!r}])"
        if c not in ("filled", "pu", "pr")
        else f"\n        {c} = int(state[{c!r}])"
        for c in cells
    )
    held_block = held.replace(i8, i12)
    tests_block = f"""
        if tested:{"".join(steps)}
        else:
            {held_block}"""
    # outside the training's range (InnovationMonitor.outside): the law beyond its largest,
    # or the input's change
    far = " or ".join(
        ([f"var > {monitor.variance_max!r}"] if math.isfinite(monitor.variance_max) else [])
        + ([f"c > {monitor.change_max!r}"] if hold_change else [])
    )
    if far and monitor.hold_outside:
        # one look at tested on the common path; the held samples take the rare branch
        tests_block = f"""
        if tested and not ({far}):{"".join(steps)}
        else:
            if tested:
                alarm = {OUTSIDE_TRAINING}
            {held_block}"""
    elif far:
        tests_block = (
            f"""
        if tested and ({far}):
            alarm = {OUTSIDE_TRAINING}"""
            + tests_block
        )
    # the lists are cells of update() only where it reads them
    lists = "".join(
        f"\n        {c} = [float(v) for v in state[{c!r}]]"
        for c, used in (("er", bool(lags)), ("cr", hold_change), ("uring", ring))
        if used
    )
    return f"""
def factory(state):
    {" = ".join(zero)} = 0.0
    filled = pu = pr = 0
    er = [0.0] * {max(lags, 1)}
    cr = [0.0] * {max(window, 1)}
    uring = [0.0] * {max(nr, 1)}
    if state is not None:{restore}{lists}

    def update(u, y, tested=True):
        nonlocal {", ".join(cells)}
        if (u + y) * 0.0 != 0.0:
            raise ValueError(f"non-finite sample u={{u!r}}, y={{y!r}}")
        u -= {arx.u0!r}
        y -= {arx.y0!r}
        eps = {eps}
        if filled < {m.lag}:
            # the histories fill; u_f and eps are zero where the record has no history for them
            uf = {uf} if filled >= {nd} else 0.0{first_change}
            if filled < {arx.lag}:
                eps = 0.0{energy.replace(i8, i12)}
            filled += 1
            {i12.join(shifts)}
            return nan, nan, nan, 0, nan, nan
        uf = {uf}
        e = {e}
        var = {var}{energy}
        {i8.join(shifts)}
        sd = sqrt(var)
        z = e / sd
        zz = z * z{floor}{allowance}
        alarm = 0{tests_block}
        return e, var, z, alarm, {stats}

    return update
"""


@functools.lru_cache(maxsize=256)
def _factory(source: str) -> Callable[[InnovationState | None], InnovationStep]:
    namespace: dict[str, Any] = {"sqrt": math.sqrt, "nan": math.nan}
    exec(compile(source, "<innovation kernel>", "exec"), namespace)
    factory: Callable[[InnovationState | None], InnovationStep] = namespace["factory"]
    return factory


def build(
    monitor: InnovationMonitor, state: InnovationState | None = None, compiled: bool | None = None
) -> InnovationStep:
    """``update(u, y, tested=True)`` for a fitted monitor, from empty histories or from what
    :func:`export` gave (of a kernel of the same monitor); ``compiled`` as :func:`factory`."""
    return factory(monitor, compiled)(state)


def factory(
    monitor: InnovationMonitor, compiled: bool | None = None
) -> Callable[[InnovationState | None], InnovationStep]:
    """:func:`build` for one monitor, its source made once (for a caller that rebuilds its
    kernel often).

    ``compiled``: True for the C kernel (``loopwatch.core._innovation``, the same numbers and
    state), False for the generated Python; None (the default) takes the C kernel unless the
    environment's ``LOOPWATCH_KERNEL`` is ``python``."""
    if _compiled_wanted(compiled):
        params = _compiled_params(monitor)
        kernel = _compiled_type()

        def restored_c(state: InnovationState | None = None) -> InnovationStep:
            named = None if state is None else _named_inputs(monitor, state)
            step: InnovationStep = kernel(**params, state=named)
            return step

        return restored_c
    make = _factory(_source(monitor))

    def restored(state: InnovationState | None = None) -> InnovationStep:
        return make(None if state is None else _named_inputs(monitor, state))

    return restored


#: the environment variable that picks the kernel: ``compiled`` (the default) or ``python``
KERNEL_ENV = "LOOPWATCH_KERNEL"
#: what the C kernel's tests read, by :class:`_Term`'s name (its enum's order)
_READS = {"z": 0, "zu": 1, "zd": 2, "ee": 3, "zv": 4, "zz": 5}


def _compiled_type() -> Any:
    try:
        from loopwatch.core import _innovation  # type: ignore[attr-defined]
    except ImportError as exc:  # a source tree run without the package's build
        raise RuntimeError(
            "the compiled innovation kernel (loopwatch.core._innovation) is not built: "
            "reinstall the package (pip install -e .), or set LOOPWATCH_KERNEL=python"
        ) from exc
    return _innovation.Kernel


def _compiled_wanted(compiled: bool | None) -> bool:
    if compiled is not None:
        return compiled
    choice = os.environ.get(KERNEL_ENV, "compiled")
    if choice not in ("compiled", "python"):
        raise ValueError(f"{KERNEL_ENV}={choice!r}: it is 'compiled' (the default) or 'python'")
    return choice == "compiled"


def _compiled_params(monitor: InnovationMonitor) -> dict[str, Any]:
    """The C kernel's layout and constants: what :func:`_source` writes into its literals."""
    m, arx, noise = monitor.model, monitor.model.arx, monitor.noise
    lags, hold_change, window, change = layout(monitor)
    nd, nr = len(m.d), arx.nk + len(arx.b) - 1
    ring = nr > nd + NAMED_EXTRA
    tests = [
        (
            t.kind == "mean",
            t.sign > 0,
            term.k0,
            term.k1,
            _READS[term.read],
            term.inv_h,
            t.h,
            term.cap,
        )
        for t, term in zip(monitor.calibration.tests, _terms(monitor))
    ]
    floor = any(monitor.on_noise_floor(t) for t in monitor.calibration.tests)
    return {
        "a": [float(c) for c in arx.a],
        "b": [float(c) for c in arx.b],
        "nk": int(arx.nk),
        "d": [float(c) for c in m.d],
        "u0": float(arx.u0),
        "y0": float(arx.y0),
        "lag": int(m.lag),
        "arx_lag": int(arx.lag),
        "lags": lags,
        "window": window,
        "change": change,
        "hold_change": hold_change,
        "ring": ring,
        "named_inputs": nd if ring else max(nd, nr),
        "lam": float(noise.lam),
        "lam_l1": float(noise.lam) ** (lags + 1),
        "sigma_w2": float(noise.sigma_w2),
        "alpha": float(noise.alpha),
        "tests": tests,
        "bias": float(monitor.bias_factor),
        "floor": floor,
        "inv_se": _inverse_sd(monitor) if floor else 0.0,
        "vmax": float(monitor.variance_max),
        "cmax": float(monitor.change_max),
        "hold_outside": bool(monitor.hold_outside),
        "outside": OUTSIDE_TRAINING,
    }


def _named_inputs(monitor: InnovationMonitor, state: InnovationState) -> InnovationState:
    """A state whose past inputs sit in a ring (a kernel made before named cells reached the
    process part's dead time) given as the named cells ``u_j`` this kernel reads instead."""
    arx = monitor.model.arx
    nr = arx.nk + len(arx.b) - 1
    nd = len(monitor.model.d)
    if nr <= nd or nr > nd + NAMED_EXTRA or f"u_{nr}" in state or "uring" not in state:
        return state
    ring, pr = state["uring"], int(state["pr"])
    # the ring holds the input of lag j at (pr - j) mod its length
    return {**state, **{f"u_{j}": float(ring[(pr - j) % len(ring)]) for j in range(1, nr + 1)}}


def run(step: InnovationStep, u: np.ndarray, y: np.ndarray, tested: np.ndarray) -> Rows:
    """``step`` over arrays, each sample as ``step(u, y, tested)`` takes it: innovation,
    variance, z, alarm mask, variance and mean statistics (the filling's rows NaN, mask 0).

    The C kernel runs the batch in C (the same numbers as sample by sample); a generated one
    sample by sample. A non-finite sample raises ValueError, the C kernel's before any sample
    of the batch is taken."""
    batch = getattr(step, "run", None)
    n = len(u)
    if batch is not None:
        rows = np.empty((6, n))
        batch(
            np.ascontiguousarray(u, float),
            np.ascontiguousarray(y, float),
            np.ascontiguousarray(tested, bool),
            rows,
        )
        return rows[0], rows[1], rows[2], rows[3].astype(np.int64), rows[4], rows[5]
    pairs = zip(np.asarray(u, float).tolist(), np.asarray(y, float).tolist())
    out = [step(a, b, t) for (a, b), t in zip(pairs, np.asarray(tested, bool).tolist())]
    # one conversion of the rows (the mask's small integers are exact as floats)
    table = np.array(out, float).reshape(-1, 6).T
    return table[0], table[1], table[2], table[3].astype(np.int64), table[4], table[5]


def export(update: InnovationStep) -> InnovationState:
    """The state of a kernel made by :func:`build`: its cells by name, lists copied."""
    exported = getattr(update, "export", None)
    if exported is not None:  # the C kernel
        state: InnovationState = exported()
        return state
    code = update.__code__
    cells = update.__closure__ or ()
    return {
        name: list(c.cell_contents) if type(c.cell_contents) is list else c.cell_contents
        for name, c in zip(code.co_freevars, cells)
    }
