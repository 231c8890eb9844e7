"""The online assessor: its ring, when it is due, and the events of changed verdicts."""

from __future__ import annotations

import numpy as np
import pytest

from loopwatch.monitor.assessor import Assessor, compute
from loopwatch.sim.assess_cases import simulate_case
from loopwatch.spec import AssessSpec, LoopSpec


def _feed(a: Assessor, name: str, seed: int = 0, start: float = 0.0) -> float:
    c = simulate_case(name, seed)
    t = start + np.arange(len(c.u)) * c.sample_time
    a.extend(t, c.u, c.y, c.r)
    return float(t[-1]) + c.sample_time


def _refresh(a: Assessor) -> list[str]:
    assert a.due
    return [e["event"] for e in a.apply(compute(a.snapshot()))]


def test_the_registry_section_has_the_issue_defaults_and_checks_its_values():
    spec = LoopSpec.model_validate({"model": {"a": [-0.9], "b": [0.1]}})
    assert (spec.assess.horizon, spec.assess.enabled) == (3600, True)
    assert "assess" in spec.dump()
    with pytest.raises(ValueError, match="horizon"):
        LoopSpec.model_validate({"model": {"a": [-0.9], "b": [0.1]}, "assess": {"horizon": 10}})
    with pytest.raises(ValueError, match="Extra inputs"):
        LoopSpec.model_validate({"model": {"a": [-0.9], "b": [0.1]}, "assess": {"horizn": 4000}})


def test_verdict_changes_are_events_and_repeats_are_not():
    a = Assessor(AssessSpec(), dead_time=2, u_limits=(0.0, 100.0))
    assert a.status() is None and a.score() == 0.0
    t = _feed(a, "healthy_coloured")
    assert _refresh(a) == []
    t = _feed(a, "external_60", start=t)
    assert _refresh(a) == ["oscillating"]
    assert a.status()["period_s"] == pytest.approx(60.0, rel=0.1)
    t = _feed(a, "external_60", seed=1, start=t)
    assert _refresh(a) == []                        # still oscillating: no news
    t = _feed(a, "stiction_S3_J1", start=t)
    assert _refresh(a) == ["stiction_suspected"]
    assert a.status()["stiction"] and a.score() > 1.0
    _feed(a, "healthy_white", start=t)
    assert _refresh(a) == ["oscillation_ended", "stiction_cleared"]
    assert a.status()["harris_index"] > 0.5


def test_due_needs_a_full_horizon_and_every_new_samples():
    a = Assessor(AssessSpec(horizon=1000, every=250))
    a.extend(np.arange(999.0), np.zeros(999), np.zeros(999))
    assert not a.due
    a.add(999.0, 0.0, 0.0)
    assert a.due
    a.snapshot()
    a.extend(np.arange(1000.0, 1249.0), np.zeros(249), np.zeros(249))
    assert not a.due
    a.add(1249.0, 0.0, 0.0)
    assert a.due
    assert not Assessor(AssessSpec(horizon=256, every=1, enabled=False)).due


def test_the_ring_keeps_the_last_horizon_in_time_order():
    a = Assessor(AssessSpec(horizon=300, every=1))
    a.extend(np.arange(250.0), np.arange(250.0), -np.arange(250.0), np.ones(250))
    for k in range(250, 400):
        a.add(float(k), float(k), -float(k), None if k == 390 else 1.0, manual=k > 395)
    a.extend(np.arange(400.0, 1400.0), np.arange(400.0, 1400.0), -np.arange(400.0, 1400.0))
    snap = a.snapshot()
    assert np.array_equal(snap.t, np.arange(1100.0, 1400.0))
    assert np.array_equal(snap.u, snap.t) and np.array_equal(snap.y, -snap.t)
    assert snap.r is None                            # a sample without r: no set point
    assert not snap.manual.any()


def test_a_null_assessment_keeps_the_verdict_and_bad_input_gives_none():
    a = Assessor(AssessSpec(horizon=3600, every=3600))
    _feed(a, "external_60")
    assert _refresh(a) == ["oscillating"]
    a.extend(np.arange(4000.0, 7600.0), np.full(3600, 5.0), np.full(3600, 5.0))
    assert _refresh(a) == []                         # constant: oscillation null, not "ended"
    assert a.status()["oscillating"] is True
    assert compute(Assessor(AssessSpec(horizon=256)).snapshot()) is None
