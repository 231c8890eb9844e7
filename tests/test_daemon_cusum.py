"""``test.method: cusum`` end to end: the daemon over real Zenoh on loopback, and ``analyze``."""

from __future__ import annotations

import csv
import time

import numpy as np
import pytest

from loopwatch import wire
from loopwatch.commands.analyze import analyze
from loopwatch.monitor.alarms import SEQUENTIAL_TESTS
from loopwatch.sim import plants
from loopwatch.testing import client_config, free_port, publish, query, wait_for, wait_routed
from loopwatch.web.plant_view import PlantView

pytestmark = pytest.mark.zenoh

TRAIN = 3000
N = TRAIN + 4000
FAULT_AT = TRAIN + 2000

ENTRY = """
  - id: {id}
    samples: plant/{id}/samples
    model: {{na: auto, nb: auto, nk: auto}}
    training: {{samples: {train}}}
    test: {{method: cusum}}
"""


def registry_text(*ids: str) -> str:
    return "loops:\n" + "".join(ENTRY.format(id=i, train=TRAIN) for i in ids)


def motor(seed: int, n: int = N, noise_at: int | None = None) -> plants.Trace:
    """The seeded DC motor loop (the paper's), with the noise x2 from ``noise_at`` if given."""
    loop = plants.dc_motor(seed=seed)
    if noise_at is not None:
        loop.schedule(plants.Fault("noise", at=noise_at, magnitude=2.0))
    return loop.run(n)


def status_of(session, loop: str) -> dict | None:
    found = query(session, wire.status_key(loop))
    return found[0] if found else None


def test_cusum_loops_train_and_only_the_noisy_one_raises(
    make_daemon, port, client_session, collect
):
    make_daemon(registry_text("cu/good", "cu/bad"), watch_interval=0.1)
    c = client_session(port)
    alarms = collect(c, wire.ALL_ALARMS)
    stats = collect(c, "loopwatch/loops/**/stats")
    probe = client_session(port)
    for key in (wire.alarms_key("cu/bad"), wire.stats_key("cu/good")):
        wait_routed(probe, key)
    view = PlantView(client_config(port), refresh=0.5)  # the web's view takes the new tests
    view.start()
    try:
        time.sleep(0.3)  # its subscriptions reach the router
        publish(c, "cu/good", motor(11))
        publish(c, "cu/bad", motor(12, noise_at=FAULT_AT))
        wait_for(lambda: alarms.messages(loop="cu/bad", kind="raised"), what="a raised alarm")
        test = alarms.messages(loop="cu/bad", kind="raised")[0]["test"]
        wait_for(
            lambda: (view.loop("cu/bad") or {}).get("alarms", {}).get(test),
            what="the alarm in the web's view",
        )
    finally:
        view.stop()
    wait_for(
        lambda: sum(len(m["t"]) for m in stats.messages(loop="cu/good")) == N,
        what="every stats of the good loop",
    )
    raised = alarms.messages(kind="raised")
    assert {a["loop"] for a in raised} == {"cu/bad"}
    a = raised[0]
    assert a["test"] in SEQUENTIAL_TESTS and a["test"].startswith("variance")
    assert FAULT_AT <= a["t"] < FAULT_AT + 200, "noise x2 is caught within 200 samples"
    assert a["statistic"] > a["upper"] == 1.0 and a["lower"] is None
    good = status_of(c, "cu/good")
    assert good["state"] == "monitoring" and good["counters"]["alarms_raised"] == 0
    p = good["params"]
    assert p["method"] == "cusum" and p["supported"] is True and p["arl0"] == 604_800.0
    assert set(p["thresholds"]) == set(SEQUENTIAL_TESTS)
    assert set(good["alarms"]) == set(SEQUENTIAL_TESTS) and not any(good["alarms"].values())
    last = stats.messages(loop="cu/good")[-1]
    assert last["upper"] == 1.0 and max(last["statistic"]) < 1.0
    assert all(isinstance(v, float) for v in last["residual"])
    assert status_of(c, "cu/bad")["state"] == "alarm"


def test_a_cusum_loop_survives_a_restart_without_retraining(
    make_daemon, port, client_session, collect
):
    trace = motor(13, TRAIN + 800)
    first = make_daemon(registry_text("cu/r1"))
    c = client_session(port)
    publish(c, "cu/r1", trace, stop=TRAIN + 600)
    wait_for(
        lambda: (status_of(c, "cu/r1") or {}).get("counters", {}).get("tested") == 600,
        what="all samples tested",
    )
    before = status_of(c, "cu/r1")
    first.stop()
    port2 = free_port()
    make_daemon(registry_text("cu/r1"), listen=port2)
    c2 = client_session(port2)
    after = status_of(c2, "cu/r1")
    assert after["state"] == "monitoring" and after["params"] == before["params"]
    assert after["statistic"] == before["statistic"]  # the CUSUMs' state came back with it
    stats = collect(c2, wire.stats_key("cu/r1"))
    wait_routed(client_session(port2), wire.stats_key("cu/r1"))
    publish(c2, "cu/r1", trace, start=TRAIN + 600, stop=TRAIN + 700)
    got = wait_for(lambda: stats.messages(), what="stats after restart")
    assert got[0]["state"] == "monitoring" and got[0]["statistic"][0] is not None


def test_analyze_honours_the_cusum_method(tmp_path):
    tr = motor(14, N, noise_at=FAULT_AT)
    rows = tmp_path / "in.csv"
    with open(rows, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", "u", "y"])
        w.writerows(zip(tr.t.tolist(), tr.u.tolist(), tr.y.tolist()))
    spec = tmp_path / "loop.yaml"
    spec.write_text(
        "model: {na: auto, nb: auto, nk: auto}\n"
        f"training: {{samples: {TRAIN}}}\n"
        "test: {method: cusum}\n"
    )
    out = tmp_path / "out.csv"
    report = analyze(spec, rows, out)
    assert "cusum" in report and "arl0 604800" in report
    with open(out) as fh:
        got = list(csv.DictReader(fh))
    assert len(got) == N - TRAIN
    alarm = np.array([r["alarm"] == "1" or r["mean_alarm"] == "1" for r in got])
    assert not alarm[: FAULT_AT - TRAIN].any() and alarm[FAULT_AT - TRAIN :].any()
    first = int(np.flatnonzero(alarm)[0]) + TRAIN
    assert first - FAULT_AT < 200
    assert {r["upper"] for r in got} == {"1.0"} and {r["lower"] for r in got} == {""}
    assert f"first alarm at t={float(tr.t[first])!r}" in report


def test_an_entry_of_orders_alone_is_a_cusum_loop_and_its_old_window_alarm_is_cleared(
    make_daemon, port, client_session, collect
):
    """The upgrade of session 12: an entry that gives only the orders ran the window test, the
    default of its time, and now gets the CUSUMs. Restarted on its saved state it trains again,
    and the alarm the window test left standing gets its ``cleared`` (the event after it)."""
    import io
    import json

    from loopwatch.daemon.logs import EventLog

    loop = "up/m1"
    entry = (
        f"loops:\n  - id: {loop}\n    samples: plant/{loop}/samples\n"
        f"    model: {{na: 1, nb: 1, nk: 1}}\n    training: {{samples: {TRAIN}}}\n"
    )
    first = make_daemon(entry + "    test: {method: window}\n")
    c = client_session(port)
    alarms = collect(c, wire.alarms_key(loop))
    wait_routed(client_session(port), wire.alarms_key(loop))
    publish(c, loop, motor(14, noise_at=FAULT_AT))
    (raised,) = wait_for(lambda: alarms.messages(kind="raised"), what="the window test's alarm")
    assert raised["test"] == "variance" and raised["event_id"] == f"{loop}#1"
    wait_for(lambda: status_of(c, loop)["state"] == "alarm", what="the loop in alarm")
    first.stop()
    log = io.StringIO()
    port2 = free_port()
    make_daemon(entry, listen=port2, log=EventLog("t1", stream=log))
    after = status_of(client_session(port2), loop)
    assert after["state"] == "training" and not any(after["alarms"].values())
    assert set(after["alarms"]) == set(SEQUENTIAL_TESTS)  # the default is cusum now
    assert after["counters"]["alarm_events"] == 2
    sent = [json.loads(line) for line in log.getvalue().splitlines()]
    cleared = [e for e in sent if e.get("event") == "alarm_cleared" and e.get("loop") == loop]
    assert [(e["test"], e["event_id"]) for e in cleared] == [("variance", f"{loop}#2")]


def test_a_loop_its_training_cannot_identify_trains_on_over_zenoh_and_loses_no_sample(
    make_daemon, port, client_session, collect
):
    """tests/test_runner_cusum.py's record (its first 5,000 samples do not identify the gain):
    published at full speed, so that samples arrive during each fit; the daemon collects on,
    fits again, and the stats of every sample come out, then the alarm of a fault."""
    from loopwatch.sim.regulation import regulating_fopdt

    loop, train = "cu/ext", 5000
    make_daemon(
        f"loops:\n  - id: {loop}\n    samples: plant/{loop}/samples\n"
        f"    model: {{na: auto, nb: auto, nk: auto}}\n    training: {{samples: {train}}}\n"
    )
    c = client_session(port)
    events = collect(c, wire.events_key(loop))
    stats = collect(c, wire.stats_key(loop))
    alarms = collect(c, wire.alarms_key(loop))
    for key in (wire.events_key(loop), wire.stats_key(loop), wire.alarms_key(loop)):
        wait_routed(client_session(port), key)
    fopdt = regulating_fopdt(seed=1005)
    fopdt.schedule(plants.Fault("noise", at=2 * train + 3000, magnitude=2.0))
    n = 2 * train + 6000
    publish(c, loop, fopdt.run(n), batch_size=250)
    wait_for(
        lambda: sum(len(m["t"]) for m in stats.messages()) == n,
        timeout=30,
        what="the stats of every sample",
    )
    got = [(m["event"], m["reason"]) for m in events.messages() if m["event"] != "registered"]
    assert [e for e, _ in got] == ["training_extended", "trained"], got
    assert got[0][1].startswith(f"training extended to {2 * train} samples: ")
    st = status_of(c, loop)
    assert st["params"]["supported"] and st["params"]["training"]["samples"] == 2 * train
    assert st["counters"]["training_restarts"] == 0
    t = np.concatenate([np.atleast_1d(m["t"]) for m in stats.messages()])
    assert np.array_equal(np.sort(t), np.arange(n, dtype=float))  # each sample once
    raised = wait_for(lambda: alarms.messages(kind="raised"), what="the fault's alarm")
    assert raised[0]["t"] >= 2 * train + 3000
