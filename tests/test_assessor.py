"""The online assessor: its ring, when it is due, and the events of changed verdicts."""

from __future__ import annotations

import numpy as np
import pytest

from loopwatch import wire
from loopwatch.assess import assess
from loopwatch.monitor.assessor import Assessor, compute
from loopwatch.monitor.runner import LoopRunner
from loopwatch.sim.assess_cases import simulate_case
from loopwatch.spec import AssessSpec, LoopSpec
from loopwatch.wire import SampleBlock


def _feed(a: Assessor, name: str, seed: int = 0, start: float = 0.0) -> float:
    c = simulate_case(name, seed)
    t = start + np.arange(len(c.u)) * c.sample_time
    a.extend(t, c.u, c.y)
    return float(t[-1]) + c.sample_time


def _refresh(a: Assessor) -> list[str]:
    assert a.due
    return [e["event"] for e in a.apply(compute(a.snapshot()))]


def test_the_registry_section_has_the_issue_defaults_and_checks_its_values():
    spec = LoopSpec.model_validate({"model": {"a": [-0.9], "b": [0.1]}})
    assert (spec.assess.horizon, spec.assess.every, spec.assess.enabled) == (3600, 300, False)
    assert "assess" in spec.dump()
    with pytest.raises(ValueError, match="horizon"):
        LoopSpec.model_validate({"model": {"a": [-0.9], "b": [0.1]}, "assess": {"horizon": 10}})
    with pytest.raises(ValueError, match="Extra inputs"):
        LoopSpec.model_validate({"model": {"a": [-0.9], "b": [0.1]}, "assess": {"horizn": 4000}})


def test_verdict_changes_are_events_and_repeats_are_not():
    a = Assessor(AssessSpec(enabled=True), dead_time=2, u_limits=(0.0, 100.0))
    assert a.status() is None and a.score() == 0.0
    t = _feed(a, "healthy_coloured")
    assert _refresh(a) == []
    t = _feed(a, "external_60", start=t)
    assert _refresh(a) == ["oscillating"]
    assert a.status()["period_s"] == pytest.approx(60.0, rel=0.1)
    t = _feed(a, "external_60", seed=1, start=t)
    assert _refresh(a) == []  # still oscillating: no news
    t = _feed(a, "stiction_S3_J1", start=t)
    assert _refresh(a) == ["stiction_suspected"]
    assert a.status()["stiction"] and a.score() > 1.0
    _feed(a, "healthy_white", start=t)
    assert _refresh(a) == ["oscillation_ended", "stiction_cleared"]
    assert a.status()["harris_index"] > 0.5


def test_due_needs_a_full_horizon_and_every_new_samples():
    a = Assessor(AssessSpec(enabled=True, horizon=1000, every=250))
    a.extend(np.arange(999.0), np.zeros(999), np.zeros(999))
    assert not a.due
    a.add(999.0, 0.0, 0.0)
    assert a.due
    a.snapshot()
    a.extend(np.arange(1000.0, 1249.0), np.zeros(249), np.zeros(249))
    assert not a.due
    a.add(1249.0, 0.0, 0.0)
    assert a.due
    assert not Assessor(AssessSpec(horizon=256, every=1)).due  # not enabled


def test_the_ring_keeps_the_last_horizon_in_time_order():
    a = Assessor(AssessSpec(enabled=True, horizon=300, every=1))
    a.extend(np.arange(250.0), np.arange(250.0), -np.arange(250.0))
    for k in range(250, 400):
        a.add(2.0 * k, float(k), -float(k), manual=k > 395)
    snap = a.snapshot()
    assert np.array_equal(snap.u, np.arange(100.0, 400.0)) and np.array_equal(snap.y, -snap.u)
    assert np.flatnonzero(snap.manual).tolist() == [296, 297, 298, 299]
    assert snap.t == 798.0 and snap.sample_time == pytest.approx((798.0 - 0.0) / 399)
    a.extend(np.arange(1000.0, 2000.0), np.arange(1000.0), -np.arange(1000.0))
    snap = a.snapshot()
    assert np.array_equal(snap.u, np.arange(700.0, 1000.0)) and not snap.manual.any()
    assert snap.sample_time == 1.0 and snap.u.dtype == np.float64


def test_the_runner_feeds_its_assessor_and_turns_changes_into_loop_events():
    spec = LoopSpec.model_validate(
        {
            "id": "a/b",
            "samples": "plant/a/b",
            "model": {"na": 1, "nb": 1, "nk": 2},
            "assess": {"enabled": True, "horizon": 1200, "every": 600},
        }
    )
    runner = LoopRunner(spec, "d1")
    assert runner.assessment_due() is None and runner.status()["assessments"] is None
    c = simulate_case("external_60", 0)
    t = np.arange(len(c.u), dtype=float)
    runner.feed(SampleBlock(t[:1200], c.u[:1200], c.y[:1200], None, None, True))
    snap = runner.assessment_due()
    assert snap is not None and len(snap.u) == 1200 and snap.dead_time == 2
    out = runner.assessed(compute(snap))
    assert [(e["loop"], e["event"]) for e in out.events] == [("a/b", "oscillating")]
    assert runner.status()["assessments"]["period_s"] == pytest.approx(60.0, rel=0.1)
    assert runner.assessment_due() is None  # counted from the snapshot on
    off = LoopRunner(
        LoopSpec.model_validate({"id": "a/c", "samples": "plant/a/c", "model": {"na": 1, "nb": 1}}),
        "d1",
    )
    assert off.assessor is None and off.status()["assessments"] is None


def test_a_null_assessment_keeps_the_verdict_and_bad_input_gives_none():
    a = Assessor(AssessSpec(enabled=True, horizon=3600, every=3600))
    _feed(a, "external_60")
    assert _refresh(a) == ["oscillating"]
    a.extend(np.arange(4000.0, 7600.0), np.full(3600, 5.0), np.full(3600, 5.0))
    assert _refresh(a) == []  # constant: oscillation null, not "ended"
    assert a.status()["oscillating"] is True
    assert compute(Assessor(AssessSpec(enabled=True, horizon=256)).snapshot()) is None


def test_the_set_point_ring_starts_with_the_first_r_and_is_used_only_when_complete():
    a = Assessor(AssessSpec(enabled=True, horizon=300, every=1))
    a.extend(np.arange(200.0), np.zeros(200), np.zeros(200))
    assert a.snapshot().r is None  # no r yet: no ring
    for k in range(200, 300):
        a.add(float(k), 0.0, 0.1 * k, r=float(k))
    assert a.snapshot().r is None  # the first 200 samples had none
    a.extend(np.arange(300.0, 500.0), np.zeros(200), np.zeros(200), r=np.arange(300.0, 500.0))
    snap = a.snapshot()
    assert snap.r is not None and np.array_equal(snap.r, np.arange(200.0, 500.0))
    a.add(500.0, 0.0, 0.0)  # a sample without r: the horizon is no longer complete
    assert a.snapshot().r is None


def test_the_online_variability_is_that_of_r_minus_y():
    c = simulate_case("healthy_steps", 0)
    a = Assessor(AssessSpec(enabled=True, horizon=3600, every=3600), dead_time=2)
    t = np.arange(len(c.u), dtype=float)
    a.extend(t, c.u, c.y, r=c.r)
    assert _refresh(a) == []
    st = a.status()
    u, y, r = (x.astype(np.float32).astype(float) for x in (c.u, c.y, c.r))
    offline = assess(u, y, r, sample_time=1.0, dead_time=2)
    assert st["variability"] == pytest.approx(offline["variability"], rel=1e-12)
    assert st["setpoint_changes"] == offline["setpoint_changes"] > 0
    plain = Assessor(AssessSpec(enabled=True, horizon=3600, every=3600), dead_time=2)
    plain.extend(t, c.u, c.y)
    _refresh(plain)
    assert plain.status()["variability"] is None and plain.status()["setpoint_changes"] is None


def message(t, u, y) -> bytes:
    """A single sample as the daemon's hot path gets it (``wire.SINGLE``)."""
    return wire.encode({"t": float(t), "u": float(u), "y": float(y)})


def _snapshots_equal(a: Assessor, b: Assessor) -> None:
    assert a.due == b.due
    sa, sb = a.snapshot(), b.snapshot()
    for name in ("u", "y", "manual"):
        x, z = getattr(sa, name), getattr(sb, name)
        assert x.dtype == z.dtype and np.array_equal(x, z), name
    assert (sa.r is None) == (sb.r is None)
    if sa.r is not None:
        assert np.array_equal(sa.r, sb.r, equal_nan=True)
    assert (sa.sample_time, sa.t, sa.dead_time, sa.u_limits) == (
        sb.sample_time,
        sb.t,
        sb.dead_time,
        sb.u_limits,
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_add_and_extend_give_the_same_snapshot_exactly(seed):
    # irregular sample times, values that float32 rounds, manual samples, a set point that
    # starts midway: sample by sample, in blocks, and mixed, across several ring wraps
    rng = np.random.default_rng(seed)
    n, spec = 2300, AssessSpec(enabled=True, horizon=300, every=97)
    t = np.cumsum(rng.uniform(0.5, 1.5, n))
    u, y = rng.standard_normal(n) * 1e3, rng.standard_normal(n) / 3.0
    manual = rng.random(n) < 0.1
    r = np.where(np.arange(n) >= 700, rng.standard_normal(n), np.nan)
    one, block, mixed = (Assessor(spec, dead_time=3, u_limits=(-1.0, 1.0)) for _ in range(3))
    cuts = np.sort(rng.choice(np.arange(1, n), 40, replace=False)).tolist()
    for lo, hi in zip([0, *cuts], [*cuts, n]):
        for k in range(lo, hi):
            one.add(float(t[k]), float(u[k]), float(y[k]), bool(manual[k]), float(r[k]))
        with_r = not np.isnan(r[lo:hi]).any()
        block.extend(t[lo:hi], u[lo:hi], y[lo:hi], manual[lo:hi], r[lo:hi] if with_r else None)
        if with_r and hi - lo > 1 and lo % 2:
            mixed.extend(t[lo:hi], u[lo:hi], y[lo:hi], manual[lo:hi], r[lo:hi])
        else:
            for k in range(lo, hi):
                mixed.add(float(t[k]), float(u[k]), float(y[k]), bool(manual[k]), float(r[k]))
        if hi in cuts[::7]:  # a refresh now and then, as the daemon's thread takes them
            _snapshots_equal(one, mixed)
            block.snapshot()
    # a block with r None stores NaN as add() does without r: every snapshot equal
    _snapshots_equal(one, mixed)


def _trained_runners(count, t, u, y, horizon, every):
    """``count`` runners of one loop with the assessments on, trained on the first 400 samples."""
    spec = LoopSpec.model_validate(
        {
            "id": "a/b",
            "samples": "plant/a/b",
            "model": {"na": 1, "nb": 1, "nk": 1},
            "test": {"window": 50},
            "training": {"samples": 400},
            "assess": {"enabled": True, "horizon": horizon, "every": every},
        }
    )
    runners = [LoopRunner(spec, "d") for _ in range(count)]
    for runner in runners:
        runner.feed(SampleBlock(t[:400], u[:400], y[:400], None, None, True))
        runner.commission(runner.train())
        assert runner.state == "monitoring" and runner.assessor is not None
    return runners


def test_the_runners_fast_path_and_feed_give_the_same_snapshot_exactly():
    rng = np.random.default_rng(7)
    n = 1500
    u = rng.standard_normal(n)
    y = np.zeros(n)
    for k in range(1, n):
        y[k] = 0.7 * y[k - 1] + 0.5 * u[k - 1] + 0.1 * rng.standard_normal()
    t = np.arange(n) * 0.25
    fast, general = _trained_runners(2, t, u, y, horizon=256, every=100)
    took = 0
    for k in range(400, n):
        took += fast.fast_single(message(t[k], u[k], y[k])) is not None
        general.feed(SampleBlock(t[k : k + 1], u[k : k + 1], y[k : k + 1], None, None, False))
        if k % 333 == 0:
            a, b = fast.assessment_due(), general.assessment_due()
            assert (a is None) == (b is None)
    assert took == n - 400  # every sample took the fast path
    assert fast.assessor is not None and general.assessor is not None
    _snapshots_equal(fast.assessor, general.assessor)


@pytest.mark.parametrize("horizon", [256, 300, 1000])
def test_plain_single_samples_wait_in_a_list_and_reach_the_ring_exactly(horizon):
    # the hot path's messages go through the pending list, in blocks that wrap
    # round the ring; due counts them, and a snapshot, a block or a manual sample takes them first
    rng = np.random.default_rng(horizon)
    n, spec = 5000, AssessSpec(enabled=True, horizon=horizon, every=123)
    t = np.cumsum(rng.uniform(0.5, 1.5, n))
    u, y = rng.standard_normal(n) * 7.0, rng.standard_normal(n) / 3.0
    one, block = Assessor(spec), Assessor(spec)
    k = 0
    for step in rng.integers(1, 700, 40).tolist():
        hi = min(n, k + step)
        for j in range(k, hi):
            one.add_single(message(t[j], u[j], y[j]))
        block.extend(t[k:hi], u[k:hi], y[k:hi])
        k = hi
        assert one.due == block.due
        if step % 3 == 0:
            _snapshots_equal(one, block)
        if k >= n:
            break
    one.add(float(t[-1]) + 1.0, 0.5, 0.5, manual=True)
    block.extend([float(t[-1]) + 1.0], [0.5], [0.5], [True])
    _snapshots_equal(one, block)


def test_a_check_that_finds_no_refresh_due_still_empties_the_single_samples_list():
    # the daemon checks every loop once a second: a slow loop's waiting samples go into the
    # ring then, instead of piling up as messages until the list's limit
    rng = np.random.default_rng(8)
    u = rng.standard_normal(500)
    y = np.convolve(u, [0.0, 0.5, 0.35])[:500] + 0.1 * rng.standard_normal(500)
    t = np.arange(500.0)
    (runner,) = _trained_runners(1, t, u, y, horizon=3600, every=300)
    for k in range(400, 410):
        assert runner.fast_single(message(t[k], u[k], y[k])) is not None
    assert runner.assessor.pending  # the fast path's samples wait in the list
    assert runner.assessment_due() is None  # no full horizon yet
    assert not runner.assessor.pending
