"""The compiled innovation kernel is the generated Python's, bit for bit and cell for cell."""

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest

from loopwatch.core import innovation_kernel
from loopwatch.core.innovation import InnovationMonitor
from loopwatch.core.innovation_kernel import build, export
from loopwatch.sim import plants
from loopwatch.sim.regulation import regulating_fopdt

STRUCTURES = [
    None,  # selected: na 2, nb 1, a short dead time, nd 4
    {"na": 1, "nb": 2, "nk": 23, "nd": 2},  # the ring
    {"na": 2, "nb": 1, "nk": 1, "nd": 0},  # no noise filter
    {"na": 1, "nb": 2, "nk": 0, "nd": 1},  # the current input in eps
]


def _same(a, b):
    """Equal tuples, NaN equal to NaN (the filling's rows), floats bit for bit."""
    return len(a) == len(b) and all(
        x == y or (isinstance(x, float) and math.isnan(x) and math.isnan(y)) for x, y in zip(a, b)
    )


def _record(seed):
    loop = regulating_fopdt(seed=seed)
    train = loop.run(5000)
    loop.schedule(plants.Fault("noise", at=loop.k + 1500, magnitude=2.0))
    loop.schedule(plants.Fault("gain", at=loop.k + 3000, magnitude=1.5))
    loop.schedule(plants.Fault("noise", at=loop.k + 5000, magnitude=0.1))  # the variance down
    test = loop.run(7000)
    rng = np.random.default_rng(seed)
    tested = rng.random(len(test.u)) > 0.02
    # a stretch far outside the training's range: the variance law and the change hold
    u = test.u.copy()
    u[4000:4050] += 40.0 * np.std(train.u)
    # spikes of the measurement, up and down: increments at their cap
    y = test.y.copy()
    y[[600, 2200]] += 40.0 * np.std(np.diff(train.y))
    y[[900, 2500]] -= 40.0 * np.std(np.diff(train.y))
    return train, u.tolist(), y.tolist(), tested.tolist()


@pytest.mark.parametrize("hold_outside", [True, False], ids=["hold", "test-outside"])
@pytest.mark.parametrize("change", [False, True], ids=["level", "change"])
@pytest.mark.parametrize("structure", STRUCTURES, ids=["auto", "ring", "nd0", "nk0"])
def test_the_compiled_kernel_gives_the_generated_kernels_numbers_and_cells(
    structure, change, hold_outside
):
    train, u, y, tested = _record(31)
    mon = InnovationMonitor.fit(
        train.u, train.y, arl0=5_000, structure=structure, score=False, input_change=change
    )
    mon = replace(mon, hold_outside=hold_outside)
    py, c = build(mon, compiled=False), build(mon, compiled=True)
    assert type(c) is not type(py)
    for k, (a, b, t) in enumerate(zip(u, y, tested)):
        assert _same(c(a, b, t), py(a, b, t)), k
        if k % 997 == 0:
            assert export(c) == export(py), k
    assert export(c) == export(py)


def test_the_comparison_covers_every_branch_of_the_kernel():
    # the cases above hold the compiled kernel to every path the generated one has: the ring,
    # the change, the change hold, the noise floor, the allowance, the outside bit, restarts, the
    # increments' cap
    train, u, y, tested = _record(31)
    seen: dict[str, bool] = {}
    masks = 0
    for structure in STRUCTURES:
        for change in (False, True):
            mon = InnovationMonitor.fit(
                train.u, train.y, arl0=5_000, structure=structure, score=False, input_change=change
            )
            p = innovation_kernel._compiled_params(mon)
            for key in ("ring", "change", "hold_change", "floor"):
                seen[key] = seen.get(key, False) or bool(p[key])
            seen["bias"] = seen.get("bias", False) or p["bias"] > 0.0
            seen["vmax"] = seen.get("vmax", False) or math.isfinite(p["vmax"])
            reads = mon.readings(np.asarray(u), np.asarray(y))
            for t in mon.calibration.tests[:3]:  # the variance decrease's increment is < 0.35
                raw = replace(t, h=math.inf).increments(reads[t.name])
                seen[f"cap {t.name}"] = seen.get(f"cap {t.name}", False) or bool(
                    np.any(raw > t.cap)
                )
            step = build(mon, compiled=True)
            for a, b, t in zip(u, y, tested):
                masks |= step(a, b, t)[3]
    assert all(seen.values()), seen
    # every test crossed somewhere, and samples were held outside the training's range
    assert masks == (1 << len(mon.calibration.tests)) - 1 | innovation_kernel.OUTSIDE_TRAINING


@pytest.mark.parametrize("structure", STRUCTURES[:2], ids=["auto", "ring"])
def test_a_state_of_either_kernel_goes_on_in_the_other(structure):
    train, u, y, tested = _record(32)
    mon = InnovationMonitor.fit(train.u, train.y, arl0=5_000, structure=structure, score=False)
    whole = build(mon, compiled=False)
    out = [whole(a, b, t) for a, b, t in zip(u, y, tested)]
    for cut in (3, mon.model.lag + 5, 2500):
        for first_compiled in (True, False):
            first = build(mon, compiled=first_compiled)
            for a, b, t in zip(u[:cut], y[:cut], tested[:cut]):
                first(a, b, t)
            then = build(mon, export(first), compiled=not first_compiled)
            rest = [then(a, b, t) for a, b, t in zip(u[cut:], y[cut:], tested[cut:])]
            assert all(_same(p, q) for p, q in zip(rest, out[cut:])), (cut, first_compiled)
    assert any(o[3] for o in out)


def test_the_compiled_kernel_refuses_what_the_generated_one_refuses():
    tr = plants.dc_motor(seed=3).run(5000)
    mon = InnovationMonitor.fit(tr.u, tr.y, arl0=1e5, score=False)
    step = build(mon, compiled=True)
    with pytest.raises(ValueError, match=r"non-finite sample u=nan, y=1\.0"):
        step(math.nan, 1.0)
    with pytest.raises(ValueError, match="non-finite sample"):
        step(1e308, 1e308)  # their sum overflows: the generated kernel refuses it too
    with pytest.raises(TypeError, match="2 or 3 arguments"):
        step(1.0)
    with pytest.raises(TypeError, match="unexpected keyword argument 'test'"):
        step(1.0, 2.0, test=True)
    with pytest.raises(TypeError):
        step("a", 2.0)
    assert step(1, 2, tested=False)[3] == 0  # ints are numbers; a keyword `tested` is taken
    state = export(step)
    with pytest.raises(KeyError):
        build(mon, {k: v for k, v in state.items() if k != "filled"}, compiled=True)
    train = _record(31)[0]
    mon = InnovationMonitor.fit(train.u, train.y, arl0=5_000, score=False, input_change=True)
    state = export(build(mon, compiled=True))
    assert len(state["er"]) == mon.lags > 1
    with pytest.raises(ValueError, match="er has 1 values, not"):
        build(mon, {**state, "er": [0.0]}, compiled=True)
    with pytest.raises(ValueError, match="pu or pr out of range"):
        build(mon, {**state, "pu": mon.lags}, compiled=True)


def test_the_environment_picks_the_kernel(monkeypatch):
    tr = plants.dc_motor(seed=4).run(5000)
    mon = InnovationMonitor.fit(tr.u, tr.y, arl0=1e5, score=False)
    monkeypatch.setenv(innovation_kernel.KERNEL_ENV, "python")
    assert hasattr(build(mon), "__code__")
    monkeypatch.setenv(innovation_kernel.KERNEL_ENV, "compiled")
    assert hasattr(build(mon), "export")
    monkeypatch.delenv(innovation_kernel.KERNEL_ENV)
    assert hasattr(build(mon), "export")  # the default
    monkeypatch.setenv(innovation_kernel.KERNEL_ENV, "C")
    with pytest.raises(ValueError, match="LOOPWATCH_KERNEL='C'"):
        build(mon)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "generated"])
def test_a_batch_gives_the_samples_rows_and_leaves_the_same_kernel(compiled):
    train, u, y, tested = _record(33)
    mon = InnovationMonitor.fit(train.u, train.y, arl0=5_000, score=False)
    one = build(mon, compiled=False)
    ref = np.array([one(a, b, t) for a, b, t in zip(u, y, tested)], float)
    step = build(mon, compiled=compiled)
    ua, ya, ta = np.array(u), np.array(y), np.array(tested)
    rows, i, sizes = [], 0, itertools.cycle([3, 1, 0, 500, 7, 2000])
    while i < len(u):  # the first batch ends while the histories fill
        j = i + next(sizes)
        rows.append(np.column_stack(innovation_kernel.run(step, ua[i:j], ya[i:j], ta[i:j])))
        i = j
    got = np.vstack(rows)
    assert np.array_equal(got, ref, equal_nan=True)  # bit for bit, NaN where filling
    assert innovation_kernel.run(step, ua[:0], ya[:0], ta[:0])[3].dtype == np.int64
    assert export(step) == export(one)
    assert (got[:, 3] != 0).sum() > 10  # crossings and held samples: the rows have teeth


def test_a_batch_with_a_non_finite_sample_is_refused_whole():
    train, u, y, tested = _record(34)
    mon = InnovationMonitor.fit(train.u, train.y, arl0=5_000, score=False)
    step = build(mon, compiled=True)
    innovation_kernel.run(step, np.array(u[:100]), np.array(y[:100]), np.ones(100, bool))
    before = export(step)
    bad = np.array(y[100:200])
    bad[57] = math.inf
    with pytest.raises(ValueError, match=r"non-finite sample u=.*, y=inf"):
        innovation_kernel.run(step, np.array(u[100:200]), bad, np.ones(100, bool))
    assert export(step) == before  # no sample of the refused batch was taken
    with pytest.raises(ValueError, match="6 n doubles"):
        step.run(np.zeros(3), np.zeros(3), np.ones(3, bool), np.zeros(17))


@pytest.mark.parametrize(
    "structure",
    [
        {"na": 1, "nb": 2, "nk": 9, "nd": 2},  # nk + nb - 1 = nd + 8: the last in named cells
        {"na": 1, "nb": 2, "nk": 10, "nd": 2},  # one more: the ring
        {"na": 3, "nb": 3, "nk": 0, "nd": 0},  # no filter, the current input, three of each
        {"na": 2, "nb": 1, "nk": 60, "nd": 6},  # the dead time's bound, a long filter
        {"na": 1, "nb": 1, "nk": 5, "nd": 60},  # the noise order's bound: a slow load's
    ],
    ids=["named-edge", "ring-edge", "nk0-nd0", "nk60-nd6", "nk5-nd60"],
)
def test_the_kernels_agree_at_the_layouts_edges(structure):
    train, u, y, tested = _record(35)
    mon = InnovationMonitor.fit(
        train.u, train.y, arl0=5_000, structure=structure, score=False, input_change=True
    )
    p = innovation_kernel._compiled_params(mon)
    nr = structure["nk"] + structure["nb"] - 1
    assert p["ring"] == (nr > structure["nd"] + innovation_kernel.NAMED_EXTRA)
    py, c = build(mon, compiled=False), build(mon, compiled=True)
    rows_py = [py(a, b, t) for a, b, t in zip(u, y, tested)]
    rows_c = [c(a, b, t) for a, b, t in zip(u, y, tested)]
    assert all(_same(p, q) for p, q in zip(rows_c, rows_py))
    assert export(c) == export(py)
