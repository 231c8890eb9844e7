"""The streaming innovation kernel reproduces the monitor's whole-record results."""

import math

import numpy as np
import pytest

from loopwatch.core.innovation import InnovationMonitor
from loopwatch.core.innovation_kernel import build
from loopwatch.sim import plants
from loopwatch.sim.regulation import regulating_fopdt


def _stream(update, u, y):
    out = [update(a, b) for a, b in zip(u.tolist(), y.tolist())]
    return np.array([o[2] for o in out]), [o[3] for o in out]


@pytest.mark.parametrize("change", [False, True], ids=["level", "change"])
@pytest.mark.parametrize(
    "structure", [None, {"na": 1, "nb": 2, "nk": 23, "nd": 2}, {"na": 2, "nb": 1, "nk": 1, "nd": 0}]
)
def test_stream_equals_record(structure, change):
    loop = regulating_fopdt(seed=21)
    tr = loop.run(5000)
    mon = InnovationMonitor.fit(tr.u, tr.y, arl0=20_000, structure=structure, input_change=change)
    # the change of u_f is there to be compared (the level's term is 0 on two of these)
    assert mon.noise.alpha > 0.0 or not change
    loop.schedule(plants.Fault("noise", at=loop.k + 1500, magnitude=2.0))
    test = loop.run(4000)
    z, bits = _stream(build(mon), test.u, test.y)
    lag = mon.model.lag
    assert np.all(np.isnan(z[:lag]))
    np.testing.assert_allclose(z[lag:], mon.normalised(test.u, test.y), rtol=1e-9, atol=1e-12)
    batch = mon.alarms(test.u, test.y)
    for i, t in enumerate(mon.calibration.tests):
        assert [k for k, b in enumerate(bits) if b >> i & 1] == batch[t.name], t.name
    assert any(bits)  # the noise change is caught, so the check has teeth


def test_non_finite_sample_is_refused():
    tr = plants.dc_motor(seed=3).run(5000)
    update = build(InnovationMonitor.fit(tr.u, tr.y, arl0=1e5))
    with pytest.raises(ValueError, match="non-finite sample"):
        update(math.nan, 1.0)


def test_a_ring_state_of_an_older_kernel_goes_on_in_named_cells():
    # kernels made before named cells reached a dead time of nd + 8 kept the past inputs in a
    # ring (uring, pr): such a saved state must restore into the named cells exactly
    from loopwatch.core.innovation_kernel import NAMED_EXTRA, export

    loop = regulating_fopdt(seed=22)
    tr = loop.run(5000)
    mon = InnovationMonitor.fit(
        tr.u, tr.y, arl0=20_000, structure={"na": 1, "nb": 2, "nk": 5, "nd": 2}, score=False
    )
    nr = 5 + 2 - 1
    assert 2 < nr <= 2 + NAMED_EXTRA
    first, rest = loop.run(777), loop.run(2000)
    update = build(mon)
    for a, b in zip(first.u.tolist(), first.y.tolist()):
        update(a, b)
    state = export(update)
    assert "uring" not in state and f"u_{nr}" in state
    pr = 3  # any ring position: the input of lag j sits at (pr - j) mod nr
    ring = [0.0] * nr
    for j in range(1, nr + 1):
        ring[(pr - j) % nr] = state[f"u_{j}"]
    old = {k: v for k, v in state.items() if not (k.startswith("u_") and int(k[2:]) > 2)}
    old.update(uring=ring, pr=pr)
    restored = build(mon, old)
    go_on = [update(a, b) for a, b in zip(rest.u.tolist(), rest.y.tolist())]
    assert [restored(a, b) for a, b in zip(rest.u.tolist(), rest.y.tolist())] == go_on
    assert any(o[3] for o in go_on) or max(o[4] for o in go_on) > 0.1  # the CUSUMs moved


@pytest.mark.parametrize("change", [False, True], ids=["level", "change"])
@pytest.mark.parametrize(
    "structure",
    [None, {"na": 1, "nb": 2, "nk": 40, "nd": 4}, {"na": 2, "nb": 1, "nk": 1, "nd": 0}],
)
def test_a_kernel_restored_while_filling_goes_on_as_the_uninterrupted_one(structure, change):
    # from a state saved while the histories fill, the filling and then the testing go on
    from loopwatch.core.innovation_kernel import export

    loop = regulating_fopdt(seed=23)
    tr = loop.run(5000)
    mon = InnovationMonitor.fit(
        tr.u, tr.y, arl0=5_000, structure=structure, score=False, input_change=change
    )
    loop.schedule(plants.Fault("noise", at=loop.k + 300, magnitude=2.5))
    test = loop.run(3000)
    u, y = test.u.tolist(), test.y.tolist()
    lag = mon.model.lag
    whole = build(mon)
    out = [whole(a, b) for a, b in zip(u, y)]
    assert all(math.isnan(o[2]) for o in out[:lag]) and not math.isnan(out[lag][2])
    for cut in {1, lag // 2, lag - 1}:
        first = build(mon)
        for a, b in zip(u[:cut], y[:cut]):
            first(a, b)
        state = export(first)
        assert int(state["filled"]) == cut
        restored = build(mon, state)
        assert [restored(a, b) for a, b in zip(u[cut:], y[cut:])] == out[cut:]
    assert any(o[3] for o in out)  # the CUSUMs crossed, so the comparison covers restarts
