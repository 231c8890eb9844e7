"""A loop's runner gives the same stats and events whatever the batches its samples come in."""

from __future__ import annotations

import numpy as np
import pytest

from loopwatch.monitor.runner import LoopRunner
from loopwatch.sim import plants
from loopwatch.sim.regulation import regulating_fopdt
from loopwatch.spec.registry import parse_entry
from loopwatch.wire import SampleBlock

FIELDS = ("residual", "statistic", "mean_statistic", "alarm", "mean_alarm")


@pytest.mark.parametrize("method", ["cusum", "window"])
def test_long_and_short_batches_give_the_same_stats_and_the_events_in_time_order(method):
    # a seed whose 5,000 samples train the loop (seed 9's set-point moves fix its gain to 391 %
    # only, and it trains on: docs/method.md, "Closed-loop excitation")
    loop = regulating_fopdt(seed=10)
    t = np.arange(25_000, dtype=float)
    loop.schedule(plants.Fault("gain", at=5000 + 6000, magnitude=1.3))
    loop.schedule(plants.Fault("noise", at=5000 + 12_000, magnitude=3.0))
    tr = loop.run(25_000)
    entry = {
        "id": "a/c1",
        "samples": "plant/a/c1",
        "model": {"na": "auto", "nb": "auto", "nk": "auto"},
        "training": {"samples": 5000},
        "test": {"method": method},
        "alarm": {"mean": True},
    }
    out = {}
    for size in (20_000, 2000, 1):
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
            stats.append(np.column_stack([np.atleast_1d(o.stats[f]) for f in FIELDS]))
            events += [(e["t"], e["test"], e["kind"], e["event_id"]) for e in o.alarms]
        out[size] = (np.vstack(stats).astype(float), events)
    for size in (2000, 1):
        if method == "cusum":  # its kernel runs a batch in C: the same numbers
            assert np.array_equal(out[size][0], out[20_000][0], equal_nan=True), size
        else:  # the window test's batch is numpy's: to rounding
            np.testing.assert_allclose(out[size][0], out[20_000][0], rtol=1e-9, atol=1e-12)
        assert out[size][1] == out[20_000][1], size
    events = out[20_000][1]
    assert len({test for _, test, _, _ in events}) > 1  # several tests' events interleave
    assert [e[0] for e in events] == sorted(e[0] for e in events)
    numbers = [int(e[3].split("#")[1]) for e in events]
    assert numbers == sorted(numbers)
