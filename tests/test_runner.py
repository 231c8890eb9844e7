"""The per-loop rules without Zenoh: exact in-memory tests of the runner, the quality gate,
the alarm life cycle and the fast stats encoder."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from loopwatch import wire
from loopwatch.monitor.alarms import AlarmTracker
from loopwatch.monitor.quality import QualityGate
from loopwatch.monitor.runner import LoopRunner
from loopwatch.sim import plants
from loopwatch.spec import QualitySpec
from loopwatch.spec.registry import parse_entry
from loopwatch.wire import SampleBlock

TRAIN, WINDOW = 3000, 500


class Clock:
    """A clock the test moves by hand."""

    def __init__(self, now: float = 1_000_000.0):
        self.now = now

    def __call__(self) -> float:
        return self.now


def entry(**extra) -> dict:
    return {
        "id": "a/l1",
        "samples": "plant/a/l1",
        "model": {"a": [-0.893], "b": [0.1067], "nk": 1},
        "training": {"samples": TRAIN},
        "test": {"window": WINDOW, "level": 0.001},
        **extra,
    }


def trained(trace, clock=None, **extra) -> LoopRunner:
    """A runner trained on the first TRAIN samples (and as many more as its reorder buffer holds)."""
    clock = clock or Clock()
    r = LoopRunner(parse_entry(entry(**extra), "test"), "t", wall=clock, mono=clock)
    out = r.feed(block(trace, 0, TRAIN + r.spec.quality.reorder))
    assert out.fit
    r.commission(r.train())
    assert r.state == "monitoring"
    return r


def block(trace, a, b, **kw) -> SampleBlock:
    return SampleBlock(
        trace.t[a:b].tolist(),
        trace.u[a:b].tolist(),
        trace.y[a:b].tolist(),
        kw.get("seq"),
        kw.get("mode"),
        True,
    )


def motor(seed=1, n=TRAIN + 6000, fault=None, at=None):
    loop = plants.dc_motor(seed=seed)
    if fault:
        loop.schedule(plants.Fault(fault, at=at))
    return loop.run(n)


# -- fast path -------------------------------------------------------------------------------


def test_stats_encoder_bytes_decode_to_the_same_map_as_msgpack():
    enc = wire.StatsEncoder("site/a/fic-1", "d_1", 402.5, 610.25, -73.5, 73.5)
    for state, alarm in (("monitoring", False), ("alarm", True)):
        got = msgpack.unpackb(
            enc.single(state, 12.5, -0.01, 2.5e-4, 650.0, alarm, -12.0, not alarm)
        )
        want = {
            "loop": "site/a/fic-1",
            "daemon": "d_1",
            "state": state,
            "t": 12.5,
            "residual": -0.01,
            "variance": 2.5e-4,
            "statistic": 650.0,
            "lower": 402.5,
            "upper": 610.25,
            "alarm": alarm,
            "mean_statistic": -12.0,
            "mean_lower": -73.5,
            "mean_upper": 73.5,
            "mean_alarm": not alarm,
        }
        assert got == want and list(got) == list(want)
        assert wire.Stats.model_validate(got)


def test_fast_path_gives_the_numbers_of_the_general_path():
    tr = motor()
    fast, slow = trained(tr), trained(tr)
    for k in range(TRAIN, TRAIN + 1500):
        args = float(tr.t[k]), float(tr.u[k]), float(tr.y[k])
        a = fast.fast_single(wire.encode(dict(zip("tuy", args))))
        b = slow.feed(SampleBlock([args[0]], [args[1]], [args[2]], None, None, False))
        a_stats = msgpack.unpackb(a) if isinstance(a, bytes) else a.stats
        assert a_stats == b.stats
    assert fast.counters == slow.counters


def test_fast_path_declines_samples_it_cannot_take_without_changing_anything():
    tr = motor()
    r = trained(tr)
    before = r.to_state()
    back = wire.encode({"t": float(tr.t[TRAIN - 1]), "u": 0.5, "y": 0.5})
    assert r.fast_single(back) is None  # time goes back
    assert r.to_state() == before


# -- data quality ------------------------------------------------------------------------------


def test_manual_saturated_and_gap_samples_are_not_tested_and_the_window_restarts():
    tr = motor()
    r = trained(tr, quality={"u_max": 1.6})
    n = 2500
    mode = ["auto"] * n
    mode[100:200] = ["manual"] * 100
    t = tr.t[TRAIN : TRAIN + n].copy()
    t[1500:] += 50.0  # a gap of 50 s: 10 times the tolerance
    u = tr.u[TRAIN : TRAIN + n].copy()
    u[800:820] = 1.7  # saturated
    b = SampleBlock(t.tolist(), u.tolist(), tr.y[TRAIN : TRAIN + n].tolist(), None, mode, True)
    out = r.feed(b)
    stats = msgpack.unpackb(wire.encode(out.stats))  # as it goes out: nil where nothing was decided
    stat = stats["statistic"]
    events = [h["event"] for h in out.health]
    assert events == ["manual", "manual_end", "saturated", "saturated_end", "gap"]
    untested = r.counters["untested"]
    warm = r.gate.warmup
    assert untested == {"manual": 100, "saturated": 20, "warmup": warm}
    # nothing is decided on an untested sample, and the window refills after each stretch
    assert (
        all(s is None for s in stat[100 : 200 + WINDOW - 1]) and stat[200 + WINDOW - 1] is not None
    )
    assert (
        all(s is None for s in stat[800 : 820 + WINDOW - 1]) and stat[820 + WINDOW - 1] is not None
    )
    assert (
        all(s is None for s in stat[1500 : 1500 + warm + WINDOW - 1])
        and stat[1500 + warm + WINDOW - 1] is not None
    )
    assert r.counters["tested"] == n - 100 - 20 - warm
    assert stats["residual"][150] is None and stats["residual"][250] is not None


def test_frozen_sensor_is_neither_tested_nor_evidence():
    tr = motor()
    r = trained(tr, quality={"frozen": 20})
    y = tr.y[TRAIN : TRAIN + 1000].copy()
    y[300:400] = y[300]
    b = SampleBlock(
        tr.t[TRAIN : TRAIN + 1000].tolist(),
        tr.u[TRAIN : TRAIN + 1000].tolist(),
        y.tolist(),
        None,
        None,
        True,
    )
    out = r.feed(b)
    assert [h["event"] for h in out.health] == ["frozen", "frozen_end"]
    assert r.counters["untested"]["frozen"] == 100 - 19
    assert r.alarms.active == {"variance": False, "mean": False}


def test_duplicates_backwards_times_and_seq_losses_are_counted_and_refused():
    tr = motor()
    r = trained(tr)
    k = TRAIN
    seq = list(range(10))
    b = SampleBlock(
        tr.t[k : k + 10].tolist(),
        tr.u[k : k + 10].tolist(),
        tr.y[k : k + 10].tolist(),
        seq,
        None,
        True,
    )
    r.feed(b)
    # a repeat of sample 9, a sample from the past, then a jump in seq (3 missing)
    r.feed(SampleBlock([float(tr.t[k + 9])], [0.5], [0.5], [9], None, False))
    r.feed(SampleBlock([float(tr.t[k + 5]) + 0.5], [0.5], [0.5], [10], None, False))
    out = r.feed(
        SampleBlock(
            [float(tr.t[k + 10])], [float(tr.u[k + 10])], [float(tr.y[k + 10])], [14], None, False
        )
    )
    assert r.counters["rejected"] == {"duplicate_t": 1, "t_backwards": 1}
    # seq 10 came with a refused sample, so 10 to 13 are missing
    assert r.counters["lost"] == 4 and out.health[0]["event"] == "sample_loss"
    assert r.counters["tested"] == 11


def test_the_transports_misses_count_only_where_no_seq_does():
    tr = motor()
    plain, numbered = trained(tr), trained(tr)
    k = TRAIN
    plain.feed(block(tr, k, k + 5))
    out = plain.missed(3)
    assert plain.counters["lost"] == 3 and out.health[0]["event"] == "sample_loss"
    numbered.feed(block(tr, k, k + 5, seq=[0, 1, 2, 3, 4]))
    assert not numbered.missed(3).health  # the gate counts what the next message's seq skips
    numbered.feed(block(tr, k + 8, k + 10, seq=[8, 9]))
    assert numbered.counters["lost"] == 3


def test_stale_keeps_an_active_alarm_and_resumes():
    clock = Clock()
    tr = motor(fault="poles", at=TRAIN + 1000)
    r = trained(tr, clock, quality={"stale": 10.0})
    r.feed(block(tr, TRAIN, TRAIN + 2000))
    assert r.alarms.active["variance"]
    r.tick()
    clock.now += 11.0
    out = r.tick()
    assert [h["event"] for h in out.health] == ["stale"] and r.stale
    assert r.alarms.active["variance"] and not out.alarms  # missing data clears nothing
    out = r.feed(block(tr, TRAIN + 2000, TRAIN + 2100))
    assert out.health[0]["event"] == "stale_end" and not r.stale
    gone = r.publisher_gone()
    assert gone.health[0]["event"] == "stale" and r.alarms.active["variance"]


@pytest.mark.parametrize("reorder", [3, 8])
def test_reorder_puts_samples_back_in_order(reorder):
    tr = motor()
    clean, shuffled = (
        trained(tr, quality={"reorder": reorder}),
        trained(tr, quality={"reorder": reorder}),
    )
    rng = np.random.default_rng(reorder)
    idx = np.arange(TRAIN, TRAIN + 800)
    # swap neighbours within the tolerance
    perm = idx.copy()
    for i in range(0, 800 - reorder, reorder + 1):
        j = i + int(rng.integers(1, reorder + 1))
        perm[i], perm[j] = perm[j], perm[i]
    a = clean.feed(block(tr, TRAIN + reorder, TRAIN + 800))
    b_stats = []
    for k in perm[perm >= TRAIN + reorder]:
        out = shuffled.feed(
            SampleBlock([float(tr.t[k])], [float(tr.u[k])], [float(tr.y[k])], None, None, False)
        )
        if out.stats is not None:
            released = out.stats["residual"]
            b_stats.extend(released if isinstance(released, list) else [released])
    assert b_stats == a.stats["residual"][: len(b_stats)].tolist()
    assert shuffled.counters["rejected"] == {}


# -- alarm life cycle -------------------------------------------------------------------------


def test_a_statistic_hovering_at_the_threshold_raises_fewer_than_3_times_a_minute():
    # 10 samples/s, the statistic crossing the upper threshold every 2 s for 10 minutes
    t = np.arange(6000) / 10.0
    rejected = np.sin(2 * np.pi * t / 4.0) > 0
    with_hysteresis = AlarmTracker("x", on_delay=1, off_delay=WINDOW)
    without = AlarmTracker("x", on_delay=1, off_delay=1)
    raises = {}
    for name, tracker in (("with", with_hysteresis), ("without", without)):
        events = [
            tracker.observe("variance", bool(r), t=float(tt), statistic=0.0, lower=0.0, upper=1.0)
            for tt, r in zip(t, rejected)
        ]
        raises[name] = sum(1 for e in events if e and e["kind"] == "raised") / 10.0  # per minute
    assert raises["with"] < 3
    assert raises["without"] > 3  # the test would fail without the off-delay


def test_on_delay_needs_consecutive_rejections():
    a = AlarmTracker("x", on_delay=3, off_delay=2)
    seq = [True, True, False, True, True, True, False, True, False, False]
    kinds = [
        (e or {}).get("kind")
        for e in (
            a.observe("variance", s, t=float(i), statistic=1.0, lower=0.0, upper=1.0)
            for i, s in enumerate(seq)
        )
    ]
    assert kinds == [None, None, None, None, None, "raised", None, None, None, "cleared"]


def test_acknowledge_and_shelve_with_its_time_limit():
    clock = Clock()
    tr = motor(fault="poles", at=TRAIN + 1000, n=TRAIN + 8000)
    r = trained(tr, clock)
    out = r.feed(block(tr, TRAIN, TRAIN + 1500))
    assert [a["kind"] for a in out.alarms] == ["raised"]
    out, reply = r.command("ack", {})
    assert (
        reply["acknowledged"] == ["variance"]
        and r.status()["alarm_detail"]["variance"]["acknowledged"]
    )
    out, reply = r.command("shelve", {"minutes": "10", "test": "variance"})
    assert reply["until"] == clock.now + 600
    with pytest.raises(ValueError, match="outside"):
        r.command("shelve", {"minutes": "100000"})
    with pytest.raises(ValueError, match="unknown test"):
        r.command("ack", {"test": "vibration"})
    # the fault goes on: nothing new to annunciate while shelved
    assert r.feed(block(tr, TRAIN + 1500, TRAIN + 3000)).alarms == []
    clock.now += 601
    out = r.tick()
    assert [e["event"] for e in out.events] == [
        "unshelved"
    ] and out.alarms == []  # still raised, as annunciated


def test_a_clear_hidden_by_shelving_is_annunciated_when_the_shelving_ends():
    clock = Clock()
    tr = motor(fault="poles", at=TRAIN + 1000, n=TRAIN + 3000)
    r = trained(tr, clock)
    r.feed(block(tr, TRAIN, TRAIN + 1500))
    assert r.alarms.active["variance"]
    r.command("shelve", {"minutes": "5"})
    # the fault goes away (a retrained baseline would do; here: the fault-free record)
    healthy = motor(seed=7, n=TRAIN + 3000)
    hidden = r.feed(
        SampleBlock(
            (healthy.t[TRAIN : TRAIN + 2000] + 10_000).tolist(),
            healthy.u[TRAIN : TRAIN + 2000].tolist(),
            healthy.y[TRAIN : TRAIN + 2000].tolist(),
            None,
            None,
            True,
        )
    )
    assert not r.alarms.active["variance"] and hidden.alarms == []
    clock.now += 301
    out = r.tick()
    assert [a["kind"] for a in out.alarms] == ["cleared"]
    ids = [a["event_id"] for a in out.alarms]
    assert ids[0].startswith("a/l1#") and int(ids[0].split("#")[1]) > 1


def test_alarm_state_outbox_and_event_ids_survive_a_restart():
    tr = motor(fault="poles", at=TRAIN + 1000)
    r = trained(tr)
    out = r.feed(block(tr, TRAIN, TRAIN + 1500))
    (raised,) = out.alarms
    saved = msgpack.unpackb(msgpack.packb(r.to_state()))
    # the daemon crashed before publishing: the event is in the outbox
    again = LoopRunner(r.spec, "t", saved)
    assert (
        list(again.outbox) == [raised]
        and again.alarms.active["variance"]
        and again.state == "alarm"
    )
    again.published([raised["event_id"]])
    # the standing alarm is not raised again, and the next event id follows on
    out = again.feed(block(tr, TRAIN + 1500, TRAIN + 3000))
    assert out.alarms == []
    assert again.alarms.events == 1
    assert again.close().alarms[0]["event_id"] == "a/l1#2"


@pytest.mark.parametrize("published", [False, True])
def test_a_state_whose_entry_changed_clears_its_alarms_and_keeps_its_outbox(published):
    # the registry changed while the daemon was down, or an upgrade changed a default (an entry
    # of orders alone became a cusum loop): the old baseline goes, its alarms do not vanish
    tr = motor(fault="poles", at=TRAIN + 1000)
    r = trained(tr)
    (raised,) = r.feed(block(tr, TRAIN, TRAIN + 1500)).alarms
    if published:
        r.published([raised["event_id"]])
    saved = msgpack.unpackb(msgpack.packb(r.to_state()))
    orders = {"model": {"na": 1, "nb": 1, "nk": 1}, "test": {"method": "cusum"}}
    for changed in (entry(test={"window": WINDOW, "level": 0.01}), {**entry(), **orders}):
        again = LoopRunner(parse_entry(changed, "test"), "t", saved)
        cleared = again.outbox[-1]
        assert list(again.outbox) == ([] if published else [raised]) + [cleared]
        assert (cleared["kind"], cleared["test"], cleared["event_id"]) == (
            "cleared",
            "variance",
            "a/l1#2",
        )
        assert again.state == "training" and not any(again.alarms.active.values())
        assert again.alarms.events == 2  # the next event id follows on


def test_quality_gate_state_round_trips():
    g = QualityGate(QualitySpec(reorder=2, frozen=5), warmup=3)
    g.admit([1.0, 3.0, 2.0, 4.0], [0.1] * 4, [0.2] * 4)
    g2 = QualityGate(
        QualitySpec(reorder=2, frozen=5),
        warmup=3,
        state=msgpack.unpackb(msgpack.packb(g.to_state())),
    )
    assert g2.to_state() == g.to_state()
    a, b = g.admit([5.0, 6.0], [0.1] * 2, [0.3] * 2), g2.admit([5.0, 6.0], [0.1] * 2, [0.3] * 2)
    assert (a.t, a.tested) == (b.t, b.tested)
    assert math.isinf(QualityGate(QualitySpec(), warmup=1)._gap)


def test_a_state_saved_before_a_spec_section_was_added_is_restored_not_retrained():
    # an upgrade adds a section to the spec (assess:, say): the states saved by the older
    # version must go on, not be thrown away with their baselines and alarm states
    from loopwatch.monitor.runner import LoopRunner
    from loopwatch.sim import plants
    from loopwatch.spec import LoopSpec

    spec = LoopSpec.model_validate(
        {
            "id": "a/b",
            "samples": "plant/a/b",
            "model": plants.PAPER_MODEL,
            "training": {"samples": 600},
            "test": {"window": 50},
        }
    )
    runner = LoopRunner(spec, "d1")
    trace = plants.dc_motor(seed=3).run(700)
    from loopwatch import wire

    runner.feed(
        wire.decode_samples(
            wire.encode({"t": trace.t.tolist(), "u": trace.u.tolist(), "y": trace.y.tolist()})
        )
    )
    runner.commission(runner.train())
    assert runner.state == "monitoring"
    state = runner.to_state()
    for dumped in (state["spec"], state["detector"]["spec"]):
        del dumped["assess"]  # as a version without that section saved it
    again = LoopRunner(spec, "d1", state)
    assert again.state == "monitoring" and again.detector.fitted
    assert again.detector.thresholds == runner.detector.thresholds
    other = LoopSpec.model_validate({**spec.dump(), "test": {"window": 60}})
    assert LoopRunner(other, "d1", state).state == "training"  # a different spec still retrains


@pytest.mark.parametrize("fast", [False, True])
def test_a_take_over_replays_from_the_copy_to_the_same_stats_and_event_ids(fast):
    # the dead owner's last copy, then the samples it had tested after it: the new owner tests
    # them again and must publish the same stats and the same alarm events (consumers dedupe)
    tr = motor(fault="poles", at=TRAIN + 1200)
    first = trained(tr)
    copy_at, end = TRAIN + 700, TRAIN + 3000

    def run(r, a, b):
        if not fast:
            out = r.feed(block(tr, a, b))
            return [wire.encode(out.stats)], out.alarms
        stats, alarms = [], []
        for k in range(a, b):
            out = r.fast_single(
                wire.encode({"t": float(tr.t[k]), "u": float(tr.u[k]), "y": float(tr.y[k])})
            )
            if out is None:  # not for the fast path: the daemon's general way
                out = r.feed(block(tr, k, k + 1))
            if out.__class__ is bytes:
                stats.append(out)
            else:
                stats.append(wire.encode(out.stats))
                alarms += out.alarms
        return stats, alarms

    run(first, TRAIN, copy_at)
    saved = msgpack.unpackb(msgpack.packb(first.to_state()), strict_map_key=False)
    once = run(first, copy_at, end)
    taker = LoopRunner(first.spec, "t", saved)
    taker.resumed(float(tr.t[copy_at]))  # the kept samples follow on from the copy
    again = run(taker, copy_at, end)
    assert once[1] and [a["event_id"] for a in once[1]] == [a["event_id"] for a in again[1]]
    assert once[1] == again[1]
    assert once[0] == again[0]  # byte for byte
    # a hole after the copy (nothing kept): a gap, the window kept across it
    holed = LoopRunner(first.spec, "t", saved)
    holed.resumed(float(tr.t[copy_at + 50]))
    assert holed.gate.bridge and not holed.gate.was_tested


def test_a_training_state_is_worth_saving_once_its_record_grew_by_a_hundredth():
    # the state of a loop in training carries its record: saving it every flush would cost
    # the square of the record's length
    from loopwatch.monitor.runner import TRAINING_SAVE_SHARE

    def runner(samples: int) -> LoopRunner:
        entry = {"model": {"a": [-0.9], "b": [0.1]}, "training": {"samples": samples}}
        return LoopRunner(parse_entry({"id": "a/s", "samples": "p/a/s", **entry}, "t"), "t")

    n, tr = 10_000, plants.dc_motor(seed=3).run(10_000)
    block = SampleBlock(tr.t.copy(), tr.u.copy(), tr.y.copy(), None, None, True)
    r = runner(2 * n)
    assert r.worth_saving(-1) and TRAINING_SAVE_SHARE == 0.01
    r.feed(block)
    assert r.state == "training" and r.status()["counters"]["training_collected"] == n
    assert not r.worth_saving(n - 99) and r.worth_saving(n - 100)
    done = runner(n)
    done.feed(block)
    done.commission(done.train())
    assert done.state == "monitoring" and done.worth_saving(n - 1)
