"""``test.method: cusum`` in the runner: the whitened-innovation CUSUMs through the alarm life
cycle, their state persisted exactly, and a training record that cannot support its ARL0."""

from __future__ import annotations

import dataclasses
import math

import msgpack
import numpy as np
import pytest
from pydantic import ValidationError

from loopwatch import wire
from loopwatch.core.innovation import InnovationMonitor
from loopwatch.monitor.alarms import SEQUENTIAL_TESTS
from loopwatch.monitor.commissioning import Commissioning
from loopwatch.monitor.runner import LoopRunner
from loopwatch.sim import plants
from loopwatch.sim.regulation import regulating_fopdt
from loopwatch.spec import LoopSpec
from loopwatch.spec.registry import parse_entry
from loopwatch.wire import SampleBlock

TRAIN = 5000


def entry(**extra) -> dict:
    return {
        "id": "a/c1",
        "samples": "plant/a/c1",
        "model": {"na": "auto", "nb": "auto", "nk": "auto"},
        "training": {"samples": TRAIN},
        "test": {"method": "cusum"},
        **extra,
    }


def block(tr, a, b) -> SampleBlock:
    return SampleBlock(tr.t[a:b].copy(), tr.u[a:b].copy(), tr.y[a:b].copy(), None, None, True)


def single(tr, k) -> SampleBlock:
    return SampleBlock([float(tr.t[k])], [float(tr.u[k])], [float(tr.y[k])], None, None, False)


def record(seed: int, n: int, fault_at: int | None = None):
    loop = regulating_fopdt(seed=seed)
    if fault_at is not None:
        loop.schedule(plants.Fault("noise", at=fault_at, magnitude=2.0))
    return loop.run(n)


def trained(tr, **extra) -> LoopRunner:
    r = LoopRunner(parse_entry(entry(**extra), "test"), "t")
    assert r.feed(block(tr, 0, TRAIN)).fit
    r.commission(r.train())
    assert r.state == "monitoring", r.reason
    return r


def feed_all(r: LoopRunner, tr, a: int, b: int):
    """Feed samples a..b in a mix of batches and single samples; the stats and alarm events."""
    rows, events, k = [], [], a
    while k < b:
        outs = [r.feed(single(tr, k))] if k % 7 == 0 else [r.feed(block(tr, k, min(b, k + 37)))]
        k = k + 1 if k % 7 == 0 else min(b, k + 37)
        for out in outs:
            s = out.stats
            n = np.size(s["t"])
            for f in ("residual", "variance", "statistic", "mean_statistic"):
                v = s[f]
                s[f] = np.array([np.nan if x is None else x for x in np.atleast_1d(v)], float)
            rows.append(
                np.column_stack(
                    [
                        np.atleast_1d(s["t"]),
                        s["residual"],
                        s["variance"],
                        s["statistic"],
                        s["mean_statistic"],
                        np.atleast_1d(s["alarm"]).astype(float),
                        np.atleast_1d(s["mean_alarm"]).astype(float),
                    ]
                ).reshape(n, 7)
            )
            events += [(e["kind"], e["test"], e["t"]) for e in out.alarms]
    return np.vstack(rows), events


def test_a_restored_cusum_runner_gives_the_numbers_of_one_that_never_stopped():
    tr = record(31, TRAIN + 9000, fault_at=TRAIN + 6000)
    mid = TRAIN + 4000
    a = trained(tr)
    b = trained(tr)
    first_a, _ = feed_all(a, tr, TRAIN, mid)
    feed_all(b, tr, TRAIN, mid)
    # as the daemon saves it: msgpack, and a new runner from the bytes
    saved = msgpack.unpackb(msgpack.packb(b.to_state()))
    assert saved["detector"]["method"] == "cusum"
    c = LoopRunner(b.spec, "t", saved)
    assert c.state == "monitoring" and c.cusum is not None and c.cusum.fitted
    rest_a, ev_a = feed_all(a, tr, mid, len(tr.t))
    rest_c, ev_c = feed_all(c, tr, mid, len(tr.t))
    np.testing.assert_allclose(rest_c, rest_a, rtol=1e-12, atol=0.0)
    assert ev_c == ev_a
    # the check has teeth: the noise x2 raised alarms after the restore
    assert any(kind == "raised" for kind, _, _ in ev_a), ev_a
    assert np.isfinite(first_a[:, 1]).all()  # tested from the first sample after training


def test_the_runner_gives_the_whole_record_numbers_and_crossings():
    tr = record(32, TRAIN + 6000, fault_at=TRAIN + 3000)
    r = trained(tr)
    rows, events = feed_all(r, tr, TRAIN, len(tr.t))
    mon = r.cusum.monitor
    # the whole-record monitor over training and test together: the same filters
    z_whole = mon.normalised(tr.u, tr.y)[TRAIN - mon.model.lag :]
    np.testing.assert_allclose(rows[:, 1] / np.sqrt(rows[:, 2]), z_whole, rtol=1e-9, atol=1e-12)
    # the CUSUMs start at 0 with the test record: each test's crossings on what it reads there
    # (z, or e / sigma_e on the noise floor, with the gain's allowance), held where the runner is
    read = mon.readings(tr.u, tr.y)
    held = mon.outside(tr.u)[TRAIN - mon.model.lag :]
    crossed = {
        t.name: t.alarms(read[t.name][TRAIN - mon.model.lag :], held=held)
        for t in mon.calibration.tests
    }
    variance = sorted(set(crossed["variance_up"]) | set(crossed["variance_down"]))
    mean = sorted(set(crossed["mean_up"]) | set(crossed["mean_down"]))
    assert np.flatnonzero(rows[:, 5]).tolist() == variance
    assert np.flatnonzero(rows[:, 6]).tolist() == mean
    assert variance and min(variance) >= 3000  # the fault is caught, not before it
    first = min(k for v in crossed.values() for k in v)
    raised = [t for kind, _, t in events if kind == "raised"]
    assert raised[0] == float(tr.t[TRAIN + first])  # on-delay 1: the first crossing
    assert r.status()["alarms"].keys() == set(SEQUENTIAL_TESTS)
    p = r.status()["params"]
    assert p["method"] == "cusum" and p["arl0"] == pytest.approx(
        604_800 / r.cusum.training["period"]
    )
    assert set(p["thresholds"]) == set(SEQUENTIAL_TESTS) and p["supported"] is True
    ack, reply = r.command("ack", {"test": "variance_up"})
    assert reply["result"] == "ok"
    with pytest.raises(ValueError, match="unknown test 'variance'"):
        r.command("ack", {"test": "variance"})


def test_untested_samples_carry_the_filters_on_and_leave_the_cusums_alone():
    tr = record(33, TRAIN + 800)
    r = trained(tr)
    k = TRAIN
    mode = ["manual"] * 40 + [None] * 160
    b = SampleBlock(tr.t[k : k + 200], tr.u[k : k + 200], tr.y[k : k + 200], None, mode, True)
    out = r.feed(b)
    s = out.stats
    assert np.isnan(s["statistic"][:40]).sum() == 0  # the statistics stand still, numbers kept
    assert np.ptp(s["statistic"][:40]) == 0.0 and np.ptp(s["mean_statistic"][:40]) == 0.0
    assert not s["alarm"][:40].any()
    assert r.counters["untested"]["manual"] == 40


def test_a_training_record_that_cannot_support_its_arl0_says_so_instead_of_alarming():
    # about the shortest record the structure search takes (dead times up to 60), and an ARL0 of
    # 10^7: a record the calibration refuses (most records are supported: docs/method.md)
    n = 400
    tr = record(34, n + 3000, fault_at=n + 500)
    spec = parse_entry(
        entry(training={"samples": n, "max_samples": n}, test={"method": "cusum", "arl0": 1e7}),
        "t",
    )
    r = LoopRunner(spec, "t")
    r.feed(block(tr, 0, n))
    out = r.commission(r.train())
    st = r.status()
    assert st["params"]["supported"] is False
    assert st["reason"].startswith("not alarming: ")
    assert "training samples cannot support arl0=1e+07" in st["reason"]
    assert out.events[-1]["event"] == "trained" and out.events[-1]["reason"] == st["reason"]
    rows, events = [], []
    for k in range(n, len(tr.t), 100):
        o = r.feed(block(tr, k, k + 100))
        events += o.alarms
        rows.append(o.stats["statistic"])
    assert events == [] and r.counters["alarms_raised"] == 0
    assert np.nanmax(np.concatenate(rows)) > 1.0  # the noise x2 is there: it would have alarmed
    saved = msgpack.unpackb(msgpack.packb(r.to_state()))
    assert LoopRunner(spec, "t", saved).status()["reason"] == st["reason"]


def test_a_cusum_loop_that_cannot_be_identified_fails_its_training_with_the_reason():
    tr = record(35, TRAIN)
    r = LoopRunner(parse_entry(entry(), "t"), "t")
    const = SampleBlock(tr.t.copy(), np.full(TRAIN, 0.3), tr.y.copy(), None, None, True)
    r.feed(const)
    out = r.commission(r.train())
    assert r.state == "failed" and "constant" in r.reason
    assert out.events[-1]["event"] == "training_failed"


# -- the spec ---------------------------------------------------------------------------------


def test_the_method_left_out_is_cusum_for_an_identified_model_and_window_for_the_papers_settings():
    def method(entry):
        s = LoopSpec.model_validate(entry)
        return s.test.method, s.alarm.on_delay

    orders = {"model": {"na": 1, "nb": 1}}
    assert method(orders) == ("cusum", 1)
    assert method({"model": {"na": "auto", "nb": "auto", "nk": "auto"}}) == ("cusum", 1)
    # the coefficients, or a setting only the window test reads: the paper's test, as before
    for window in (
        {"model": {"a": [-0.893], "b": [0.1067]}},
        {**orders, "noise_variance": 0.1},
        {**orders, "alarm": {"on_delay": 50}},
        {**orders, "alarm": {"mean": True}},
        {**orders, "test": {"level": 1e-3}},
        {**orders, "test": {"window": 200}},
        {**orders, "test": {"calibration": "scaled"}},
    ):
        assert method(window) == ("window", window.get("alarm", {}).get("on_delay", 100)), window
    assert method({**orders, "test": {"method": "window"}}) == ("window", 100)
    assert method({**orders, "alarm": {"on_delay": 1}}) == ("cusum", 1)
    # the dump names the method chosen: a spec read back from it is the same
    s = LoopSpec.model_validate(orders)
    assert s.dump()["test"]["method"] == "cusum" and s.describes(s.dump())
    # a state saved when window was every entry's default does not describe the entry now
    old = LoopSpec.model_validate({**orders, "test": {"method": "window"}}).dump()
    old["test"] = {
        k: v for k, v in old["test"].items() if k not in ("method", "arl0", "outside_training")
    }
    assert not s.describes(old)
    assert LoopSpec.model_validate({**orders, "test": {"method": "window"}}).describes(old)


@pytest.mark.parametrize(
    "bad, field",
    [
        ({"test": {"method": "cusum", "arl0": 0}}, "test.arl0"),
        ({"test": {"method": "cusum", "arl0": -5}}, "test.arl0"),
        ({"test": {"method": "cusum", "arl0": 1e9}}, "test.arl0"),
        ({"test": {"method": "sprt"}}, "test.method"),
        ({"test": {"method": "cusum"}, "alarm": {"on_delay": 100}}, "alarm.on_delay"),
        ({"test": {"method": "cusum"}, "noise_variance": 0.1}, "noise_variance"),
        (
            {"test": {"method": "window"}, "undermodelling": {"input": "change"}},
            "undermodelling.input",
        ),
        (
            {"test": {"method": "cusum"}, "undermodelling": {"input": "rate"}},
            "undermodelling.input",
        ),
    ],
)
def test_bad_method_settings_are_refused_naming_the_field(bad, field):
    with pytest.raises(ValidationError) as err:
        LoopSpec.model_validate({"model": {"na": 1, "nb": 1}, **bad})
    assert field in str(err.value)


def test_the_undermodelling_input_is_the_papers_level_for_the_window_test_and_kept_by_the_cusums():
    window = LoopSpec.model_validate({"model": {"na": 1, "nb": 1}, "test": {"method": "window"}})
    assert window.undermodelling.input == "level"
    cusum = LoopSpec.model_validate({"model": {"na": 1, "nb": 1}, "test": {"method": "cusum"}})
    assert cusum.undermodelling.input == "level"
    tr = record(37, TRAIN)
    for form in ("level", "change"):
        r = trained(tr, undermodelling={"input": form})
        assert r.status()["params"]["undermodelling_input"] == form
        assert r.cusum.monitor.input_change is (form == "change")
        saved = msgpack.unpackb(msgpack.packb(r.to_state()))
        back = LoopRunner(r.spec, "t", saved)
        assert back.cusum.monitor.input_change is (form == "change")
        more = record(38, 300)
        assert [back.cusum.step(a, b) for a, b in zip(more.u, more.y)] == [
            r.cusum.step(a, b) for a, b in zip(more.u, more.y)
        ]


def test_cusum_refuses_given_coefficients():
    with pytest.raises(ValidationError, match="test.method: cusum identifies its own model"):
        LoopSpec.model_validate({"model": {"a": [-0.9], "b": [0.1]}, "test": {"method": "cusum"}})


def test_the_fitted_monitor_is_the_whole_record_monitor_of_the_benchmark():
    # the runner's thresholds are those of detection_tests.py's 'cusum' column (same seed, same
    # share of the ARL0), so its figures can be compared
    tr = record(36, TRAIN)
    r = trained(tr)
    mon = r.cusum.monitor
    bench = InnovationMonitor.fit(
        tr.u, tr.y, arl0=mon.arl0 * 4 / 5, structure=mon.structure.as_dict()
    )
    assert [t.h for t in mon.calibration.tests] == [t.h for t in bench.calibration.tests]
    assert math.isclose(mon.noise.sigma_w2, bench.noise.sigma_w2)


def test_outside_the_training_range_the_cusums_hold_and_the_status_says_so():
    # a training record whose set point barely moved (docs/method.md: the regulating loop's
    # false alarms): at the test's far operating points the variance law extrapolates
    from dataclasses import replace

    from loopwatch.core.innovation_kernel import OUTSIDE_TRAINING, build

    tr = regulating_fopdt(seed=1000).run(TRAIN)
    test = regulating_fopdt(seed=2000).run(30_000)
    r = trained(tr)
    mon = r.cusum.monitor
    held = mon.outside(test.u)
    assert 0.05 < held.mean() < 0.95  # the case this is about
    # there the law's variance is too large: z's variance decrease test alarms, unless held
    down = next(t for t in mon.calibration.tests if t.name == "variance_down")
    z = mon.normalised(test.u, test.y)
    on_z = down.alarms(z)
    assert len(on_z) > 0 and len(down.alarms(z, held=held)) < len(on_z)
    # read against the noise floor (InnovationMonitor.on_noise_floor), it does not even unheld
    unheld = replace(mon, variance_max=math.inf, change_max=math.inf)
    assert mon.on_noise_floor(down) and unheld.alarms(test.u, test.y)["variance_down"] == []
    after = mon.alarms(test.u, test.y)
    # the streaming kernel holds exactly where the whole record does
    update = build(mon)
    out = [update(u, y) for u, y in zip(test.u.tolist(), test.y.tolist())]
    lag = mon.model.lag
    assert [bool(o[3] & OUTSIDE_TRAINING) for o in out[lag:]] == held.tolist()
    for i, t in enumerate(mon.calibration.tests):
        assert [k for k, o in enumerate(out) if o[3] >> i & 1] == after[t.name], t.name
    # the runner counts the held samples as untested and says where the last one was
    shifted = SampleBlock(TRAIN + test.t, test.u, test.y, None, None, True)
    r.feed(shifted)
    st = r.status()
    assert st["counters"]["untested"]["outside_training"] > 0
    assert st["quality"]["outside_training"] is bool(held[-1])
    assert st["counters"]["tested"] + st["counters"]["untested"]["outside_training"] == 30_000


def test_a_change_larger_than_any_in_training_holds_the_cusums_through_its_transient():
    # docs/method.md, "The input's change against its training": this training record's set
    # point moved by at most 0.18, and its dead time came out one sample short (nk 4 for 5);
    # after each larger step of the test's set point the innovation bursts, and variance_up
    # crosses there unless the CUSUMs hold
    from dataclasses import replace

    tr = regulating_fopdt(seed=1068).run(TRAIN)
    test = regulating_fopdt(seed=2068).run(60_000)
    r = trained(tr)
    mon = r.cusum.monitor
    assert mon.structure.nk == 4 and mon.gain.identified  # the case this is about
    assert 0.0 < mon.change_max < math.inf
    assert r.status()["params"]["change_max"] == mon.change_max
    unheld = replace(mon, change_max=math.inf)
    extra = mon.outside(test.u) & ~unheld.outside(test.u)
    assert 0.0 < extra.mean() < 0.02  # the transients only
    # each stretch held for the change starts within L samples of a set-point step
    k = np.flatnonzero(extra) + mon.model.lag
    starts = k[np.r_[True, np.diff(k) > 1]]
    steps = np.flatnonzero(np.diff(test.r) != 0) + 1
    assert all(0 <= s - steps[steps <= s][-1] < mon.lags for s in starts)
    before = unheld.alarms(test.u, test.y)["variance_up"]
    after = mon.alarms(test.u, test.y)["variance_up"]
    # 4 and 0 (7 and 0 before the calibration's inflation floor raised the thresholds)
    assert len(before) >= 3 and 3 * len(after) <= len(before), (before, after)


@pytest.mark.parametrize("name", ["variance_down", "mean_up", "mean_down", "variance_up"])
def test_the_floor_and_the_allowance_cross_no_more_often_than_the_tests_on_z(name):
    # docs/method.md, "The variance decrease against the noise floor" and "The mean tests'
    # allowance": what these tests read gives increments at or below those of z, so from each
    # restart of its own their CUSUM stays at or below the one on z, and each of its crossings
    # has a crossing on z since its previous one (checked at a low threshold, to have many)
    tr = regulating_fopdt(seed=1000).run(TRAIN)
    test = regulating_fopdt(seed=2000).run(30_000)
    r = trained(tr)
    mon = r.cusum.monitor
    assert mon.bias_factor > 0.0 and r.status()["params"]["bias_factor"] == mon.bias_factor
    t = next(t for t in mon.calibration.tests if t.name == name)
    uf, _, e = mon._filtered(test.u, test.y)
    z = mon.normalised(test.u, test.y)
    read = mon._read(t, z, e, mon._allowance(uf, e / z))  # sigma(k) as e / z
    assert np.all(t.increments(read) <= t.increments(z) + 1e-12)
    h = t.h / 8.0
    on_z, on_read = t.alarms(z, h=h), t.alarms(read, h=h)
    assert len(on_z) > 20 and len(on_read) < len(on_z)
    for before, k in zip([-1, *on_read], on_read):
        assert any(before < j <= k for j in on_z), k


def test_with_outside_training_test_the_cusums_test_there_and_the_samples_are_flagged():
    from dataclasses import replace

    tr = regulating_fopdt(seed=1000).run(TRAIN)
    loop = regulating_fopdt(seed=2000)
    # crossings to compare: the noise doubles for the record's second half
    loop.schedule(plants.Fault("noise", at=loop.k + 15_000, magnitude=2.0))
    test = loop.run(30_000)
    r = trained(tr, test={"method": "cusum", "outside_training": "test"})
    mon = r.cusum.monitor
    assert mon.hold_outside is False
    held = mon.outside(test.u)
    out = r.feed(SampleBlock(TRAIN + test.t, test.u, test.y, None, None, True))
    st = r.status()
    # the runner tests the record's first samples too (its filters come from training), and
    # its input's change sum sees the jump from the training's last sample for L samples
    flagged = st["counters"]["flagged"]["outside_training"]
    assert 0 < int(held.sum()) <= flagged <= int(held.sum()) + mon.model.lag + mon.lags
    assert "outside_training" not in st["counters"]["untested"]
    assert st["counters"]["tested"] == 30_000
    # the crossings are those of the whole record without the hold
    unheld = replace(mon, variance_max=math.inf, change_max=math.inf).alarms(test.u, test.y)
    whole = sorted({k for name, v in unheld.items() if name.startswith("variance") for k in v})
    # (past the first samples, where the runner sees the jump from the training record's end
    # to this other record's start)
    got = np.flatnonzero(out.stats["alarm"])
    assert got[got >= 100].tolist() == [k for k in whole if k >= 100] and whole


def test_single_samples_give_the_numbers_decisions_and_counters_of_batches():
    # a single sample takes the scalar path (no numpy): the same as the same samples in batches,
    # manual samples, samples outside the training range and alarms included
    tr = regulating_fopdt(seed=1000).run(TRAIN)
    loop = regulating_fopdt(seed=2000)
    loop.schedule(plants.Fault("noise", at=loop.k + 2500, magnitude=2.0))
    test = loop.run(4000)
    t = tr.t[-1] + 1.0 + np.arange(len(test.u))
    modes = ["manual" if 300 <= k < 340 else None for k in range(len(t))]
    one, many = trained(tr), trained(tr)
    singles, batches = [], []
    for k in range(len(t)):
        b = SampleBlock([float(t[k])], [float(test.u[k])], [float(test.y[k])], None, None, False)
        if modes[k]:
            b = SampleBlock(b.t, b.u, b.y, None, [modes[k]], False)
        singles.append(one.feed(b))
    for a in range(0, len(t), 50):
        mode = modes[a : a + 50]
        b = SampleBlock(t[a : a + 50], test.u[a : a + 50], test.y[a : a + 50], None, mode, True)
        batches.append(many.feed(b))
    fields = ("residual", "variance", "statistic", "mean_statistic", "alarm", "mean_alarm")
    for f in fields:
        got = [np.nan if o.stats[f] is None else float(o.stats[f]) for o in singles]
        want = np.concatenate([np.asarray(o.stats[f], float) for o in batches])
        np.testing.assert_array_equal(got, want, err_msg=f)
    # a batch gives its events test by test, single samples in time order
    assert sorted((e["t"], e["test"], e["kind"]) for o in singles for e in o.alarms) == sorted(
        (e["t"], e["test"], e["kind"]) for o in batches for e in o.alarms
    )
    assert any(o.alarms for o in singles)  # the noise change raised alarms
    assert one.counters == many.counters
    assert one.counters["untested"]["manual"] == 40
    assert one.counters["untested"]["outside_training"] > 0
    assert (one.outside_training, one.last_t, one.last_statistic, one.state) == (
        many.outside_training,
        many.last_t,
        many.last_statistic,
        many.state,
    )


def _hot_against_feed(tr, u, y, t):
    hot, slow = trained(tr), trained(tr)
    packed = outputs = 0
    for k in range(len(t)):
        a, b, c = float(t[k]), float(u[k]), float(y[k])
        got = hot.fast_single(wire.encode({"t": a, "u": b, "y": c}))
        want = slow.feed(SampleBlock([a], [b], [c], None, None, False))
        if got is None:
            got = hot.feed(SampleBlock([a], [b], [c], None, None, False))
        if isinstance(got, bytes):
            packed += 1
            assert msgpack.unpackb(got) == want.stats, k
            assert got == wire.encode(want.stats), k  # byte for byte (a take-over replays)
            assert want.alarms == [] and want.events == []
        else:
            outputs += 1
            assert got.stats == want.stats, k
            assert [(e["kind"], e["test"], e["t"]) for e in got.alarms] == [
                (e["kind"], e["test"], e["t"]) for e in want.alarms
            ]
    assert hot.counters == slow.counters
    assert (hot.outside_training, hot.last_t, hot.last_statistic, hot.state) == (
        slow.outside_training,
        slow.last_t,
        slow.last_statistic,
        slow.state,
    )
    return packed, outputs, hot.counters


def test_the_hot_path_gives_the_stats_events_and_counters_of_feed():
    # runner.fast_single (the daemon's hot path) against feed() on the same samples: the
    # encoded stats decode to feed's, and where an alarm changes it hands back feed's Output
    tr = record(31, TRAIN + 4000, fault_at=TRAIN + 2500)
    s = slice(TRAIN, None)
    packed, outputs, counters = _hot_against_feed(tr, tr.u[s], tr.y[s], tr.t[s])
    assert packed > 0.5 * 4000 and outputs > 0 and counters["alarms_raised"] > 0
    # a test record mostly outside the training's range: held samples and alarms
    tr = regulating_fopdt(seed=1000).run(TRAIN)
    test = regulating_fopdt(seed=2000).run(3000)
    t = tr.t[-1] + 1.0 + np.arange(len(test.u))
    packed, outputs, counters = _hot_against_feed(tr, test.u, test.y, t)
    assert outputs > 0 and counters["untested"]["outside_training"] > 1000


@pytest.mark.parametrize("seed", [0, 1])
def test_a_plain_loop_with_white_measurement_noise_holds_its_false_alarm_rate(seed):
    # loopwatch-plant's FOPDT under its square wave: the equation error A(q) w is a moving
    # average with a root near 1, which the noise model leaves anticorrelated; the mean CUSUMs
    # crossed 100-240 times in 200,000 samples before the calibration's inflation floor
    tr = plants.make_plant("fopdt", seed=seed).run(3000 + 100_000)
    spec = {"model": {"na": 1, "nb": 1, "nk": 6}, "training": {"samples": 3000}}
    r = LoopRunner(parse_entry(entry(**spec), "test"), "t")
    assert r.feed(block(tr, 0, 3000)).fit
    r.commission(r.train())
    assert r.state == "monitoring", r.reason
    raised = [
        e
        for a in range(3000, len(tr.y), 1000)
        for e in r.feed(block(tr, a, a + 1000)).alarms
        if e["kind"] == "raised"
    ]
    # ARL0 604,800 samples: 0.17 expected over 10^5
    assert len(raised) <= 2, raised


def test_spikes_of_the_measurement_raise_no_alarm():
    # 20 isolated one-sample spikes of ten noise standard deviations, as a flaky transmitter
    # gives: no increment is more than half its test's threshold, so none alarms alone. Without
    # that cap 19 of them raised variance_up. One still does here: a spike's echo in the next
    # innovations (through A(q) and D(q)) is a second large increment
    tr = record(4, TRAIN + 40_000)
    at = TRAIN + np.arange(1000, 40_000, 2000)
    y = tr.y.copy()
    y[at] += 10 * 0.02 * (-1.0) ** np.arange(len(at))
    spiked = dataclasses.replace(tr, y=y)
    r = trained(spiked)
    raised = [
        e
        for a in range(TRAIN, len(y), 1000)
        for e in r.feed(block(spiked, a, a + 1000)).alarms
        if e["kind"] == "raised"
    ]
    assert len(raised) <= 2, raised


# -- a training record that does not identify the loop trains on -----------------------------


def test_a_loop_its_training_cannot_identify_trains_on_and_then_alarms_on_what_it_learned():
    # tests/test_excitation.py's record (seed 1005: its set point moved by 0.019 in 5,000
    # samples), not identified; the loop collects on to 10,000 samples, which identify it
    spec = parse_entry(entry(), "t")
    assert spec.training.most() == 8 * TRAIN
    tr = record(1005, 2 * TRAIN + 500)
    r = LoopRunner(spec, "t")
    assert r.feed(block(tr, 0, TRAIN)).fit
    held = r.feed(block(tr, TRAIN, TRAIN + 300))  # arrives while the fit runs
    assert held.stats is None and r.state == "fitting"
    out = r.commission(r.train())
    assert [e["event"] for e in out.events] == ["training_extended"]
    assert r.state == "training" and out.persist
    assert r.reason == out.events[0]["reason"]
    assert r.reason.startswith(f"training extended to {2 * TRAIN} samples: the training record")
    # the samples held during the fit are training samples now, and their stats say so
    assert len(out.backlog) == 1 and out.backlog[0]["state"] == "training"
    counters = r.status()["counters"]
    assert (counters["training_collected"], counters["training_needed"]) == (TRAIN + 300, 2 * TRAIN)
    # a restart in the middle keeps the record, its target and the first fit's gain
    saved = msgpack.unpackb(msgpack.packb(r.to_state()))
    r = LoopRunner(spec, "t", saved)
    assert r.state == "training" and r.status()["counters"]["training_collected"] == TRAIN + 300
    # (an entry changed meanwhile bounds the saved target: here, no extension any more)
    narrow = parse_entry(entry(training={"samples": TRAIN, "max_samples": TRAIN}), "t")
    assert LoopRunner(narrow, "t", saved).status()["counters"]["training_needed"] == TRAIN
    assert r.feed(block(tr, TRAIN + 300, 2 * TRAIN)).fit
    out = r.commission(r.train())
    assert [e["event"] for e in out.events] == ["trained"] and out.events[0]["reason"] is None
    st = r.status()
    gain = st["params"]["gain"]
    assert st["params"]["supported"] and gain["identified"]
    assert st["params"]["training"]["samples"] == 2 * TRAIN
    first = saved["training"]["earlier"]
    assert (gain["earlier"], gain["earlier_standard_error"]) == (
        first["gain"],
        first["standard_error"],
    )
    assert gain["relative_se"] < first["relative_se"] / 2
    # it now alarms: on the noise x2 of another record, and not before it
    test = record(2005, 12_000, fault_at=6000)
    raised = []
    for k in range(0, len(test.t), 500):
        b = block(test, k, k + 500)
        o = r.feed(SampleBlock(b.t + 2 * TRAIN + 10, b.u, b.y, None, None, True))
        raised += [e["t"] - 2 * TRAIN - 10 for e in o.alarms if e["kind"] == "raised"]
    assert raised and min(raised) >= 6000


def test_a_training_at_its_longest_settles_for_not_alarming():
    spec = parse_entry(entry(training={"samples": TRAIN, "max_samples": TRAIN + 1000}), "t")
    tr = record(1005, TRAIN + 1000)
    r = LoopRunner(spec, "t")
    r.feed(block(tr, 0, TRAIN))
    r.commission(r.train())
    assert r.state == "training" and r.reason.startswith(f"training extended to {TRAIN + 1000} ")
    assert r.feed(block(tr, TRAIN, TRAIN + 1000)).fit
    out = r.commission(r.train())
    assert [e["event"] for e in out.events] == ["trained"]
    assert r.state == "monitoring"
    assert r.reason.startswith("not alarming: the training record does not identify")
    assert r.status()["params"]["training"]["samples"] == TRAIN + 1000


def test_max_samples_below_samples_is_refused_naming_the_field():
    with pytest.raises(ValidationError, match=r"max_samples \(3000\) must be at least samples"):
        LoopSpec.model_validate(
            {"model": {"na": 1, "nb": 1}, "training": {"samples": 4000, "max_samples": 3000}}
        )


def test_an_integrating_loop_trains_on_to_confirm_it_and_then_alarms():
    # a level (sim.plants.integrating): A(1) = 0, so no static gain; its rate is read once a
    # record twice as long confirms the integrator
    spec = parse_entry(entry(model={"na": 1, "nb": 1, "nk": 4}, training={"samples": 3000}), "t")
    loop = plants.integrating(seed=5)
    tr = loop.run(6000)
    r = LoopRunner(spec, "t")
    assert r.feed(block(tr, 0, 3000)).fit
    out = r.commission(r.train())
    assert [e["event"] for e in out.events] == ["training_extended"]
    assert "reads as an integrating process" in r.reason and "must confirm" in r.reason
    assert r.feed(block(tr, 3000, 6000)).fit
    r.commission(r.train())
    gain = r.status()["params"]["gain"]
    assert r.state == "monitoring" and r.reason is None
    assert gain["kind"] == gain["earlier_kind"] == "integrating" and gain["identified"]
    assert gain["gain"] == pytest.approx(0.05, rel=0.05)
    loop.schedule(plants.Fault("noise", at=6000 + 4000, magnitude=2.0))
    test = loop.run(8000)
    raised = []
    for k in range(0, len(test.t), 250):
        raised += [e["t"] for e in r.feed(block(test, k, k + 250)).alarms if e["kind"] == "raised"]
    assert raised and min(raised) >= test.t[4000]


def _cut(k: int):
    """Seed 1005, refused at 5,000 samples and extended to 10,000, with 20 samples in manual
    from ``k`` (then 80 in automatic): its runner and the output of the manual spell's message."""
    spec = parse_entry(entry(), "t")
    tr = record(1005, 3 * TRAIN)
    r = LoopRunner(spec, "t")
    r.feed(block(tr, 0, TRAIN))
    r.commission(r.train())
    assert r.state == "training" and r.status()["counters"]["training_needed"] == 2 * TRAIN
    r.feed(block(tr, TRAIN, k))
    mode = ["manual"] * 20 + [None] * 80
    return (
        spec,
        r,
        r.feed(SampleBlock(*(x[k : k + 100] for x in (tr.t, tr.u, tr.y)), None, mode, True)),
    )


def test_an_extended_training_cut_by_a_manual_spell_is_fitted_as_it_is_and_not_lost():
    # the manual spell at 7,000 ends the record: it is fitted as it is (longer than the
    # refused one), not thrown away
    spec, r, o = _cut(7000)
    assert o.fit and r.state == "fitting"
    # a restart here keeps the record cut where it was
    saved = msgpack.unpackb(msgpack.packb(r.to_state()))
    counters = LoopRunner(spec, "t", saved).status()["counters"]
    assert (counters["training_needed"], counters["training_collected"]) == (7000, 7000)
    out = r.commission(r.train())
    assert [e["event"] for e in out.events] == ["trained"]
    st = r.status()
    assert st["params"]["training"]["samples"] == 7000 and st["params"]["gain"]["identified"]
    assert st["counters"]["training_restarts"] == 0
    # the manual spell and what followed it were held during the fit, and tested after it
    assert r.counters["untested"]["manual"] == 20 and r.counters["tested"] == 80


def test_a_state_saved_before_the_cut_rule_is_cut_as_an_extension():
    # session 13's states had no `fitted`: an extended one (it has the refused fit's gain) takes
    # half its target, what the record had at least when it was refused
    tr = record(1005, TRAIN + 100)
    r = LoopRunner(parse_entry(entry(), "t"), "t")
    r.feed(block(tr, 0, TRAIN))
    r.commission(r.train())
    r.feed(block(tr, TRAIN, TRAIN + 100))
    old = msgpack.unpackb(msgpack.packb(r.to_state()))
    assert old["training"]["earlier"] is not None
    del old["training"]["fitted"], old["training"]["cut"]
    assert Commissioning(old["training"], need=TRAIN).fitted == TRAIN
    assert Commissioning({}, need=TRAIN).fitted == 0


def test_a_cut_record_that_is_refused_again_starts_anew_after_the_untestable_sample():
    _, r, o = _cut(TRAIN + 3)  # 3 samples more than the refused fit
    assert o.fit
    out = r.commission(r.train())
    assert [e["event"] for e in out.events] == ["training_extended"]
    c = r.status()["counters"]
    # the next record is twice the cut one, and holds the 80 samples after the manual spell
    assert (c["training_needed"], c["training_collected"]) == (2 * (TRAIN + 3), 80)
    assert c["training_restarts"] == 1


def test_a_record_completed_before_an_untestable_sample_in_its_last_message_is_kept():
    spec = parse_entry(entry(), "t")
    tr = record(33, TRAIN + 100)
    r = LoopRunner(spec, "t")
    r.feed(block(tr, 0, TRAIN - 10))
    k, mode = TRAIN - 10, [None] * 50 + ["manual"] * 10 + [None] * 40
    o = r.feed(
        SampleBlock(tr.t[k : k + 100], tr.u[k : k + 100], tr.y[k : k + 100], None, mode, True)
    )
    assert o.fit and r.counters["training_restarts"] == 0
    r.commission(r.train())
    assert r.state == "monitoring" and r.counters["untested"]["manual"] == 10
