"""Whether a training record identifies the process gain: its standard error, and a cusum loop
that says it cannot tell a change of gain from its own model's error instead of alarming."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.signal import lfilter

from loopwatch.core.excitation import MAX_GAIN_SE, Gain, external_excitation, gain_of
from loopwatch.core.innovation import InnovationMonitor
from loopwatch.core.noise import identify_ararx
from loopwatch.monitor.runner import LoopRunner
from loopwatch.sim.regulation import regulating_fopdt
from loopwatch.spec.registry import parse_entry
from loopwatch.wire import SampleBlock


def _first_order(n, seed, step_std=1.0, a=0.9, b=0.2, d=(-0.7,)):
    """Open loop, a piecewise constant input, an AR(1) equation-error noise."""
    rng = np.random.default_rng(seed)
    u = step_std * np.repeat(rng.normal(size=n // 50 + 1), 50)[:n]
    v = lfilter([1.0], np.r_[1.0, d], 0.05 * rng.normal(size=n))
    y = lfilter([0.0, b], [1.0, -a], u) + lfilter([1.0], [1.0, -a], v)
    return u, y


def _no_instruments(model, u, y, psi):
    """The gain check as it was before the closed-loop instruments (a zero covariance)."""
    return np.zeros((len(psi[0]),) * 2)


def test_the_gains_standard_error_is_the_spread_of_its_estimates():
    gains, errors = [], []
    for seed in range(120):
        u, y = _first_order(1500, seed)
        g = gain_of(identify_ararx(u, y, na=1, nb=1, nk=1, nd=1), u, y)
        assert g.kind == "static"
        gains.append(g.gain)
        errors.append(g.standard_error)
    assert np.mean(gains) == pytest.approx(2.0, rel=0.02)
    # 120 estimates: the spread's own sampling error is about 7 %
    assert np.std(gains) / np.median(errors) == pytest.approx(1.0, abs=0.2)


def test_a_gain_resting_on_a_wrong_structure_is_not_identified_by_its_jackknife(monkeypatch):
    # docs/method.md, "The gain's jackknife": a new user's entry (dead time one sample short,
    # na 1) on a record whose set point moved by 0.08: the delta method's covariance, which
    # assumes the structure, gives 9 %; the gain is 0.72 for a true 2.0
    from loopwatch.core import excitation
    from loopwatch.core.structure import select

    tr = regulating_fopdt(seed=1037).run(3000)
    s = select(tr.u, tr.y, na=1, nb=1, nk=5)
    # BIC's noise order: the structure raises it to 28 here (a gain of 1.07, refused too)
    m = identify_ararx(tr.u, tr.y, na=1, nb=1, nk=5, nd=s.bic_noise_order)
    g = gain_of(m, tr.u, tr.y)
    assert g.gain == pytest.approx(0.72, abs=0.05) and not g.identified
    raised = identify_ararx(tr.u, tr.y, na=1, nb=1, nk=5, nd=s.nd)
    assert s.nd > s.bic_noise_order and not gain_of(raised, tr.u, tr.y).identified
    assert g.relative_se > 2 * MAX_GAIN_SE
    with monkeypatch.context() as mp:  # the delta method alone
        mp.setattr(excitation, "_jackknife", lambda *args: 0.0)
        mp.setattr(excitation, "_instrumental_covariance", _no_instruments)
        alone = gain_of(m, tr.u, tr.y)
    assert alone.identified and alone.relative_se < MAX_GAIN_SE
    with monkeypatch.context() as mp:  # the jackknife alone
        mp.setattr(excitation, "_instrumental_covariance", _no_instruments)
        assert not gain_of(m, tr.u, tr.y).identified
    # and on a well-excited record the jackknife agrees with the delta method
    u, y = _first_order(5000, 2)
    m = identify_ararx(u, y, na=1, nb=1, nk=1, nd=1)
    psi = excitation.score_directions(m, u, y)
    jack = excitation._jackknife(m, psi, m.innovations(u, y), psi.T @ psi, 1.0, np.ones(1))
    assert jack == pytest.approx(gain_of(m, u, y).standard_error, rel=0.5)


def test_a_record_whose_input_hardly_moves_does_not_identify_the_gain():
    u, y = _first_order(5000, 1, step_std=0.002)
    g = gain_of(identify_ararx(u, y, na=1, nb=1, nk=1, nd=1), u, y)
    assert g.relative_se > MAX_GAIN_SE and not g.identified
    assert "does not identify the process static gain" in g.reason()
    moved = _first_order(5000, 1)
    assert gain_of(identify_ararx(*moved, na=1, nb=1, nk=1, nd=1), *moved).identified


def _integrating(step_std: float, seed: int = 3, n: int = 5000):
    """``y(k) = y(k-1) + 0.05 u(k-1)`` (A(1) = 0), open loop, a piecewise constant input."""
    rng = np.random.default_rng(seed)
    u = step_std * np.repeat(rng.normal(size=n // 50 + 1), 50)[:n]
    u -= u.mean()
    y = lfilter([0.0, 0.05], [1.0, -1.0], u) + 0.02 * rng.normal(size=n)
    return u, y


def test_an_integrating_process_is_given_its_rate_once_a_longer_record_confirms_it():
    u, y = _integrating(1.0)
    half = gain_of(identify_ararx(u[:2500], y[:2500], na=1, nb=1, nk=1, nd=1), u[:2500], y[:2500])
    assert half.kind == "integrating" and not half.identified
    assert "reads as an integrating process" in half.reason()
    assert "a longer record must confirm" in half.reason()
    g = gain_of(identify_ararx(u, y, na=1, nb=1, nk=1, nd=1), u, y).after(half)
    assert abs(g.a1) <= 2 * g.a1_standard_error < 0.01
    assert g.kind == "integrating" and g.identified and g.reason() == ""
    assert g.gain == pytest.approx(0.05, rel=0.05) and g.relative_se < MAX_GAIN_SE
    assert Gain.from_dict(g.as_dict()) == g
    # a record that read as integrating and, grown, as self-regulating is not to be trusted
    turned = replace(g, kind="static")
    assert not turned.identified and "read as an integrating process" in turned.reason()
    # where its input hardly moves, no form is told
    u, y = _integrating(0.002)
    assert not gain_of(identify_ararx(u, y, na=1, nb=1, nk=1, nd=1), u, y).identified
    vague = Gain("integrating", 0.05, 0.02, 0.001, 0.01)
    assert not vague.identified
    assert "cannot tell a self-regulating process from an integrating one" in vague.reason()
    assert "its rate as an integrating one, 0.05 +- 40 %" in vague.reason()


def test_a_rates_standard_error_is_the_spread_of_its_estimates():
    rates, errors = [], []
    for seed in range(120):
        u, y = _integrating(1.0, seed, 1500)
        g = gain_of(identify_ararx(u, y, na=1, nb=1, nk=1, nd=1), u, y)
        assert g.kind == "integrating"
        rates.append(g.gain)
        errors.append(g.standard_error)
    assert np.mean(rates) == pytest.approx(0.05, rel=0.02)
    # conservative: the measurement noise leaves the equation error a moving average with a
    # unit root, which the delta method's white-innovation covariance overstates (about 6
    # times here; the jackknife alone is near the spread), and the larger of the two is kept
    assert 0.1 < np.std(rates) / np.median(errors) <= 1.0


def test_a_gain_survives_the_monitors_state_and_an_old_state_has_none():
    tr = regulating_fopdt(seed=4).run(5000)
    mon = InnovationMonitor.fit(tr.u, tr.y, arl0=604_800, score=False)
    back = InnovationMonitor.from_state(mon.to_state())
    assert back.gain == mon.gain and back.supported == mon.supported
    assert mon.params()["gain"]["identified"] is True
    old = mon.to_state()
    del old["gain"]
    assert InnovationMonitor.from_state(old).gain is None
    assert Gain.from_dict(mon.gain.as_dict()) == mon.gain


def _block(t0, u, y):
    return SampleBlock(t0 + np.arange(len(u), dtype=float), u.copy(), y.copy(), None, None, True)


def test_a_cusum_loop_trained_where_the_set_point_hardly_moved_does_not_alarm_and_says_why():
    # benchmarks/detection_tests.py's regulating loop, training seed 1005: its set point moved
    # by 0.019 (a typical step is 0.1-0.8), and the CUSUMs raised 40 alarms in 200,000
    # fault-free samples of test seed 2005 before the gain was checked
    spec = parse_entry(
        {
            "id": "a/c1",
            "samples": "plant/a/c1",
            "model": {"na": "auto", "nb": "auto", "nk": "auto"},
            "training": {"samples": 5000, "max_samples": 5000},  # not extended
            "test": {"method": "cusum"},
        },
        "test",
    )
    tr = regulating_fopdt(seed=1005).run(5000)
    assert np.ptp(tr.r) < 0.02
    r = LoopRunner(spec, "t")
    r.feed(_block(0.0, tr.u, tr.y))
    out = r.commission(r.train())
    st = r.status()
    assert r.state == "monitoring"
    assert st["params"]["supported"] is False and st["params"]["gain"]["identified"] is False
    assert st["reason"].startswith("not alarming: the training record does not identify")
    assert out.events[-1]["event"] == "trained" and out.events[-1]["reason"] == st["reason"]
    test = regulating_fopdt(seed=2005).run(40_000)
    events = []
    for k in range(0, len(test.u), 1000):
        o = r.feed(_block(5010.0 + k, test.u[k : k + 1000], test.y[k : k + 1000]))
        events += o.alarms
    assert events == [] and r.counters["alarms_raised"] == 0
    # the model's error is there: without the allowance for the gain's error (which its large
    # standard error makes wide, docs/method.md), the tests cross on this record
    bare = replace(r.cusum.monitor, gain=None)
    assert bare.bias_factor == 0.0 and sum(map(len, bare.alarms(test.u, test.y).values())) > 0


def test_a_gain_that_holds_agrees_with_its_records_first_half():
    # the process's own structure: the first half's estimate and the whole record's
    apart = 0
    for seed in range(120):
        u, y = _first_order(3000, seed)
        half = gain_of(
            identify_ararx(u[:1500], y[:1500], na=1, nb=1, nk=1, nd=1), u[:1500], y[:1500]
        )
        whole = gain_of(identify_ararx(u, y, na=1, nb=1, nk=1, nd=1), u, y).after(half)
        assert whole.earlier == half.gain and half.identified
        apart += not whole.settled
    # three standard errors of independent estimates: the nested pair is closer still
    assert apart <= 1


def test_a_new_users_loop_trains_on_until_its_gain_stops_moving():
    # the new user's entry (dead time one sample short, docs/method.md): on seed 1023 the
    # first 3,000 samples give 0.45 for a true 2.0, and 6,000 give 1.39 +- 5.5 % by the delta
    # method and the jackknife, which passed (69 false alarms in 200,000 samples) until the
    # training's second fit had to agree with its first; the set-point moves alone fix the
    # 6,000's gain to 16 % only (the closed-loop instruments), so the loop trains on, and the
    # 12,000's gain is the process's
    spec = parse_entry(
        {"id": "a/u", "samples": "p/a/u", "model": {"na": 1, "nb": 1, "nk": 5}}, "test"
    )
    assert spec.test.method == "cusum" and spec.training.most() == 24_000
    tr = regulating_fopdt(seed=1023).run(24_000)
    r = LoopRunner(spec, "t")
    k, reasons = 0, []
    while r.state == "training":
        need = r.status()["counters"]["training_needed"]
        assert r.feed(_block(float(k), tr.u[k:need], tr.y[k:need])).fit
        k = need
        out = r.commission(r.train())
        reasons.append((k, out.events[-1]["event"], r.reason))
    assert [(n, e) for n, e, _ in reasons] == [
        (3000, "training_extended"),
        (6000, "training_extended"),
        (12_000, "trained"),
    ]
    assert "does not identify the process static gain" in reasons[0][2]
    assert "the loop's feedback does not explain" in reasons[1][2]
    assert "fixes it to 1.3" in reasons[1][2]
    gain = r.status()["params"]["gain"]
    assert gain["identified"] and gain["gain"] == pytest.approx(2.0, rel=0.02)


def test_in_open_loop_the_instruments_standard_error_is_the_delta_methods():
    # the input is all external: the closed-loop instruments are the noise-free regressors
    u, y = _first_order(5000, 2)
    g = gain_of(identify_ararx(u, y, na=1, nb=1, nk=1, nd=1), u, y)
    x, *_ = external_excitation(u, y)
    assert np.std(x) > 0.1 * np.std(u)
    assert g.identified and g.standard_error == pytest.approx(g.external_se, rel=0.3)


def test_a_loop_held_at_one_set_point_does_not_take_its_feedback_for_its_gain(monkeypatch):
    # docs/method.md, "Closed-loop excitation": the benchmark's regulating loop, its set point
    # never moved in training; the runner trained it on 10,000 samples before the instruments,
    # with a gain read off the feedback through the noise model far from the process's 2.0,
    # and the CUSUMs raised 53 alarms in 200,000 samples once the set point moved
    from loopwatch.core import excitation

    spec = parse_entry(
        {
            "id": "a/q",
            "samples": "plant/a/q",
            "model": {"na": "auto", "nb": "auto", "nk": "auto"},
            "training": {"samples": 5000, "max_samples": 40_000},
            "test": {"method": "cusum"},
        },
        "test",
    )
    tr = regulating_fopdt(seed=1000, mean_hold=10**8).run(40_000)
    test = regulating_fopdt(seed=2000).run(40_000)
    assert np.ptp(tr.r) == 0 and np.ptp(test.r) > 0.3

    def run() -> tuple[LoopRunner, list]:
        r = LoopRunner(spec, "t")
        k = 0
        while r.state == "training":
            need = r.status()["counters"]["training_needed"]
            r.feed(_block(float(k), tr.u[k:need], tr.y[k:need]))
            k = need
            r.commission(r.train())
        events = []
        for j in range(0, len(test.u), 1000):
            o = r.feed(_block(k + 10.0 + j, test.u[j : j + 1000], test.y[j : j + 1000]))
            events += o.alarms
        return r, events

    r, events = run()
    gain = r.status()["params"]["gain"]
    assert gain["identified"] is False and gain["external_standard_error"] == float("inf")
    assert "the loop's feedback explains all of its input" in r.status()["reason"]
    assert events == []
    with monkeypatch.context() as mp:  # without the instruments
        mp.setattr(excitation, "_instrumental_covariance", _no_instruments)
        r, events = run()
    gain = r.status()["params"]["gain"]
    assert gain["identified"] is True and not 1.0 < gain["gain"] < 3.0
    assert len(events) > 3


def test_a_model_without_dead_time_has_its_gain_checked_too():
    # nk = 0 (the registry allows it): the closed loop's response to x then starts at its own
    # sample, and the instruments are the open loop's regressors
    rng = np.random.default_rng(5)
    u = np.repeat(rng.normal(size=101), 50)[:5000]
    y = lfilter([0.2], [1.0, -0.9], u) + 0.05 * rng.normal(size=5000)
    g = gain_of(identify_ararx(u, y, na=1, nb=1, nk=0, nd=0), u, y)
    assert g.identified and g.gain == pytest.approx(2.0, rel=0.05)
    assert math.isfinite(g.external_se) and g.external_se <= g.standard_error
