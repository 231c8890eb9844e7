"""The streaming kernel over a batch in numpy (``core.innovation_batch``) against the kernel
sample by sample: the same rows to rounding, the same alarms, and a kernel that goes on alike."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from loopwatch.core import innovation_batch, innovation_kernel
from loopwatch.core.innovation import InnovationMonitor
from loopwatch.monitor.runner import LoopRunner
from loopwatch.sim import plants
from loopwatch.sim.regulation import regulating_fopdt
from loopwatch.spec.registry import parse_entry
from loopwatch.wire import SampleBlock


def primed(mon, tr):
    step = innovation_kernel.build(mon)
    for a, b in zip(tr.u.tolist(), tr.y.tolist()):
        step(a, b, False)
    return step


def agree(mon, tr, te, tested, sizes):
    """Rows of the kernel and of batches of ``sizes`` (cycled); the masks' alarms counted."""
    one = primed(mon, tr)
    ref = np.array([one(a, b, t) for a, b, t in zip(te.u.tolist(), te.y.tolist(), tested)], float)
    step, rows, i, j = primed(mon, tr), [], 0, 0
    while i < len(te.u):
        k = i + sizes[j % len(sizes)]
        got, state = innovation_batch.run(
            mon, innovation_kernel.export(step), te.u[i:k], te.y[i:k], tested[i:k]
        )
        rows.append(np.column_stack(got).astype(float))
        step, i, j = innovation_kernel.build(mon, state), k, j + 1
    got = np.vstack(rows)
    for c in (0, 1, 2, 4, 5):  # innovation, variance, z and the two statistics
        np.testing.assert_allclose(got[:, c], ref[:, c], rtol=1e-9, atol=1e-12)
    assert np.array_equal(got[:, 3], ref[:, 3])  # the alarm masks, crossing by crossing
    more = regulating_fopdt(seed=99).run(500)
    a = [one(p, q) for p, q in zip(more.u.tolist(), more.y.tolist())]
    b = [step(p, q) for p, q in zip(more.u.tolist(), more.y.tolist())]
    np.testing.assert_allclose(np.array(a, float), np.array(b, float), rtol=1e-9, atol=1e-12)
    mask = ref[:, 3].astype(int)
    return int(((mask & 15) != 0).sum()), int(
        ((mask & innovation_kernel.OUTSIDE_TRAINING) != 0).sum()
    )


@pytest.mark.parametrize(
    ("seed", "structure", "change"),
    [(3, None, False), (4, None, True), (5, {"na": 1, "nb": 2, "nk": 40, "nd": 4}, False)],
)
def test_batches_give_the_kernels_rows_and_leave_its_state(seed, structure, change):
    loop = regulating_fopdt(seed=seed)
    tr = loop.run(5000)
    mon = InnovationMonitor.fit(tr.u, tr.y, arl0=604_800, structure=structure, input_change=change)
    loop.schedule(plants.Fault("noise", at=5000 + 8000, magnitude=2.0))
    te = loop.run(20_000)
    tested = np.ones(len(te.u), bool)
    tested[3000:3400] = False  # manual: the filters go on, the CUSUMs stand
    for m in (mon, replace(mon, hold_outside=False)):
        crossings, outside = agree(m, tr, te, tested, [1000, 1, 7, 333, 5000])
        assert crossings > 20 and outside > 0  # the fault is caught; some samples held or flagged


def test_batches_without_undermodelling_and_on_the_papers_loop():
    loop = regulating_fopdt(seed=7)
    tr = loop.run(5000)
    mon = InnovationMonitor.fit(tr.u, tr.y, arl0=604_800, lags=0)
    te = loop.run(8000)
    agree(mon, tr, te, np.ones(len(te.u), bool), [1000, 3])
    loop = plants.dc_motor(seed=2)
    tr = loop.run(5000)
    mon = InnovationMonitor.fit(tr.u, tr.y, arl0=604_800)
    loop.schedule(plants.Fault("poles", at=5000 + 2000))
    te = loop.run(6000)
    assert agree(mon, tr, te, np.ones(len(te.u), bool), [1000, 2, 50])[0] > 0


def test_a_kernel_still_filling_is_left_to_the_samples_and_a_bad_sample_is_named():
    tr = regulating_fopdt(seed=8).run(5000)
    mon = InnovationMonitor.fit(tr.u, tr.y, arl0=604_800)
    fresh = innovation_kernel.export(innovation_kernel.build(mon))
    ones = np.ones(300, bool)
    assert innovation_batch.run(mon, fresh, tr.u[:300], tr.y[:300], ones) is None
    state = innovation_kernel.export(primed(mon, tr))
    y = tr.y[:300].copy()
    y[17] = np.nan
    with pytest.raises(ValueError, match="non-finite sample"):
        innovation_batch.run(mon, state, tr.u[:300], y, ones)


def test_the_runner_gives_the_same_stats_and_events_for_long_and_short_batches():
    loop = regulating_fopdt(seed=9)
    t = np.arange(25_000, dtype=float)
    loop.schedule(plants.Fault("gain", at=5000 + 6000, magnitude=1.3))
    tr = loop.run(25_000)
    entry = {
        "id": "a/c1",
        "samples": "plant/a/c1",
        "model": {"na": "auto", "nb": "auto", "nk": "auto"},
        "training": {"samples": 5000},
        "test": {"method": "cusum"},
    }
    out = {}
    for size in (2000, 50):  # numpy batches, and the kernel sample by sample
        r = LoopRunner(parse_entry(entry, "test"), "t")
        r.feed(SampleBlock(t[:5000], tr.u[:5000], tr.y[:5000], None, None, True))
        r.commission(r.train())
        stats, events = [], []
        for a in range(5000, len(t), size):
            o = r.feed(
                SampleBlock(
                    t[a : a + size], tr.u[a : a + size], tr.y[a : a + size], None, None, True
                )
            )
            stats.append(
                np.column_stack(
                    [
                        o.stats[f]
                        for f in ("residual", "statistic", "mean_statistic", "alarm", "mean_alarm")
                    ]
                ).astype(float)
            )
            events += [(e["kind"], e["test"], e["t"]) for e in o.alarms]
        out[size] = (np.vstack(stats), events)
    (s1, e1), (s2, e2) = out[2000], out[50]
    np.testing.assert_allclose(s1, s2, rtol=1e-9, atol=1e-12)
    # within a batch the runner gives each test's events in turn: the same events, in time
    assert sorted(e1, key=lambda e: (e[2], e[1], e[0])) == sorted(
        e2, key=lambda e: (e[2], e[1], e[0])
    )
    assert any(kind == "raised" for kind, _, _ in e1)
