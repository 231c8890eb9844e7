"""The daemon end to end, over real Zenoh sessions on loopback."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import msgpack
import pytest
import zenoh

from loopwatch import wire
from loopwatch.testing import (
    client_config,
    fault_trace,
    free_port,
    publish,
    query,
    wait_for,
    wait_routed,
)

pytestmark = pytest.mark.zenoh

TRAIN, WINDOW = 3000, 500
N = TRAIN + 4000  # the samples of a trace, unless a test says otherwise

ENTRY = """
  - id: {id}
    samples: plant/{id}/samples
    model: {{a: [-0.8930], b: [0.1067], nk: 1}}
    undermodelling: {{lags: 20}}
    training: {{samples: {train}}}
    test: {{window: {window}, level: 0.001}}
"""


def registry_text(*ids: str) -> str:
    return "loops:\n" + "".join(ENTRY.format(id=i, train=TRAIN, window=WINDOW) for i in ids)


@pytest.fixture
def daemon(make_daemon):
    """A daemon embedding the router on the test's port, watching its registry file every 0.1 s."""
    return lambda text, **kw: make_daemon(text, watch_interval=0.1, **kw)


@pytest.fixture
def routed(client_session, port):
    """``routed(*keys)``: wait until the router knows a subscriber of each key (a second client's
    publisher matches), so that what the daemon publishes there from now on reaches the test."""
    probes: list[zenoh.Session] = []

    def wait(*keys: str) -> None:
        if not probes:  # opened at the first call, when the daemon's router runs
            probes.append(client_session(port))
        for key in keys:
            wait_routed(probes[0], key)

    return wait


@pytest.fixture
def in_alarm(daemon, port, client_session, collect, routed):
    """``in_alarm(loop, seed, key)``: ``loop`` alone on a daemon, a collector of ``key`` at the test,
    and a seeded DC motor with a poles fault published until the loop is in alarm; returns the
    client session and the collector."""

    def start(loop: str, seed: int, key: str):
        daemon(registry_text(loop))
        c = client_session(port)
        got = collect(c, key)
        routed(key)
        publish(c, loop, fault_trace(seed, TRAIN + 1500, at=TRAIN + 500))
        wait_for(lambda: state_of(c, loop) == "alarm", what="alarm")
        return c, got

    return start


def status(session, selector=wire.ALL_STATUS) -> list[dict]:
    return query(session, selector)


def state_of(session, loop):
    found = status(session, wire.status_key(loop))
    return found[0]["state"] if found else None


INGEST = pytest.mark.parametrize("ingest_workers", [0, 2], ids=["thread-per-loop", "two-workers"])


@INGEST
def test_samples_in_stats_and_alarms_out_only_the_faulty_loop_raises(
    daemon, port, client_session, collect, routed, ingest_workers
):
    daemon(registry_text("area1/good", "area1/bad"), ingest_workers=ingest_workers)
    c = client_session(port)
    alarms = collect(c, wire.ALL_ALARMS)
    stats = collect(c, "loopwatch/loops/**/stats")
    routed(wire.alarms_key("area1/bad"), wire.stats_key("area1/good"))
    publish(c, "area1/good", fault_trace(1, N))
    publish(c, "area1/bad", fault_trace(2, N, at=TRAIN + 2000))
    wait_for(lambda: alarms.messages(loop="area1/bad", kind="raised"), what="a raised alarm")
    wait_for(
        lambda: sum(len(m["t"]) for m in stats.messages(loop="area1/good")) == N,
        what="every stats of the good loop",
    )
    raised = alarms.messages(kind="raised")
    assert [a["loop"] for a in raised] == ["area1/bad"]
    a = raised[0]
    assert a["test"] == "variance" and a["event_id"] == "area1/bad#1" and a["daemon"] == "t1"
    assert TRAIN + 2000 <= a["t"] < TRAIN + 2300, "the alarm follows the fault promptly"
    assert a["statistic"] > a["upper"]
    # one stats message per input message, batch in gives arrays out
    good = stats.messages(loop="area1/good")
    assert len(good) == N // 100
    last = good[-1]
    assert last["state"] == "monitoring" and len(last["statistic"]) == 100
    assert last["lower"] < last["statistic"][-1] < last["upper"]
    assert all(isinstance(v, float) for v in last["residual"])


@INGEST
def test_single_sample_messages_get_scalar_stats(
    daemon, port, client_session, collect, routed, ingest_workers
):
    daemon(registry_text("u1"), ingest_workers=ingest_workers)
    c = client_session(port)
    stats = collect(c, wire.stats_key("u1"))
    routed(wire.stats_key("u1"))
    trace = fault_trace(3, N)
    publish(c, "u1", trace, stop=TRAIN)
    wait_for(lambda: state_of(c, "u1") == "monitoring", what="monitoring")
    pub = c.declare_publisher("plant/u1/samples", congestion_control=zenoh.CongestionControl.BLOCK)
    wait_for(lambda: pub.matching_status.matching, what="the daemon's sample subscriber")
    for k in range(TRAIN, TRAIN + 150):
        pub.put(
            wire.encode({"t": float(trace.t[k]), "u": float(trace.u[k]), "y": float(trace.y[k])})
        )
    pub.undeclare()
    wait_for(lambda: len(stats.messages()) >= TRAIN // 100 + 150, what="150 single stats")
    singles = [m for m in stats.messages() if not isinstance(m["t"], list)]
    assert len(singles) == 150
    assert all(m["statistic"] is None for m in singles[: WINDOW - 1])
    assert all(isinstance(m["statistic"], float) for m in singles[WINDOW - 1 :])
    assert [m["t"] for m in singles] == [float(v) for v in trace.t[TRAIN : TRAIN + 150]]


def test_hot_registration_through_the_file_and_through_zenoh(
    daemon, tmp_path, port, client_session, collect, routed
):
    d = daemon(registry_text("f1"))
    c = client_session(port)
    events = collect(c, wire.ALL_EVENTS)
    routed(wire.events_key("f2"))
    # through the file: add f2, the running f1 is not disturbed
    before = d.loops["f1"].runner
    (tmp_path / "registry.yaml").write_text(registry_text("f1", "f2"))
    wait_for(lambda: events.messages(loop="f2", event="registered"), what="f2 registered")
    assert d.loops["f1"].runner is before
    # through zenoh: YAML text, id taken from the key
    entry = ENTRY.format(id="z1", train=TRAIN, window=WINDOW).replace("  - id: z1\n", "")
    c.put(
        wire.registry_key("area9/z1"), textwrap.dedent(entry).replace("plant/z1", "plant/area9/z1")
    )
    wait_for(lambda: events.messages(loop="area9/z1", event="registered"), what="z1 registered")
    # it works: training data in, monitoring out
    publish(c, "area9/z1", fault_trace(4, TRAIN))
    wait_for(lambda: state_of(c, "area9/z1") == "monitoring", what="z1 monitoring")
    # listed by a registry query, with its source
    listed = {
        r.ok.key_expr.__str__(): json.loads(r.ok.payload.to_string())
        for r in c.get("loopwatch/registry/**", timeout=5.0)
    }
    assert set(listed) == {wire.registry_key(i) for i in ("f1", "f2", "area9/z1")}
    assert listed[wire.registry_key("area9/z1")]["source"] == "zenoh"
    assert listed[wire.registry_key("f1")]["source"] == "file"
    # a bad entry is rejected with a reason naming the field, and nothing changes
    c.put(
        wire.registry_key("area9/z1"),
        json.dumps(
            {"samples": "plant/x", "model": {"a": [-0.9], "b": [0.1]}, "test": {"window": 0}}
        ),
    )
    rejected = wait_for(
        lambda: events.messages(loop="area9/z1", event="rejected"), what="rejection"
    )
    assert "test.window" in rejected[0]["reason"]
    assert state_of(c, "area9/z1") == "monitoring"
    # a file-defined loop cannot be replaced over zenoh
    c.delete(wire.registry_key("f1"))
    rejected = wait_for(lambda: events.messages(loop="f1", event="rejected"), what="f1 rejection")
    assert "registry file" in rejected[0]["reason"]
    # delete unregisters
    c.delete(wire.registry_key("area9/z1"))
    wait_for(lambda: events.messages(loop="area9/z1", event="unregistered"), what="unregistered")
    assert state_of(c, "area9/z1") is None


def test_zenoh_registration_persists_across_a_restart(
    daemon, port, client_session, collect, routed
):
    entry = {
        "samples": "plant/p1/samples",
        "model": {"a": [-0.893], "b": [0.1067], "nk": 1},
        "training": {"samples": TRAIN},
        "test": {"window": WINDOW},
    }
    first = daemon(None)
    c = client_session(port)
    events = collect(c, wire.events_key("p1"))
    routed(wire.events_key("p1"))
    c.put(wire.registry_key("p1"), json.dumps(entry))
    wait_for(lambda: events.messages(event="registered"), what="registered")
    first.stop()
    again = daemon(None, listen=free_port())
    assert set(again.loops) == {"p1"}


def test_restart_keeps_the_trained_baseline_and_does_not_retrain(
    daemon, port, client_session, collect
):
    trace = fault_trace(5, TRAIN + 800)
    first = daemon(registry_text("r1"))
    c = client_session(port)
    publish(c, "r1", trace, stop=TRAIN + 600)
    wait_for(lambda: status(c)[0]["counters"]["tested"] == 600, what="all samples tested")
    before = status(c)[0]
    first.stop()
    port2 = free_port()
    daemon(registry_text("r1"), listen=port2)
    c2 = client_session(port2)
    after = status(c2)[0]
    assert after["state"] == "monitoring"
    assert after["params"] == before["params"]
    assert after["counters"]["samples"] == TRAIN + 600
    stats = collect(c2, wire.stats_key("r1"))
    wait_routed(client_session(port2), wire.stats_key("r1"))
    publish(c2, "r1", trace, start=TRAIN + 600, stop=TRAIN + 700)
    got = wait_for(lambda: stats.messages(), what="stats after restart")
    # the window kept its contents: the statistic exists at once
    assert got[0]["state"] == "monitoring" and got[0]["statistic"][0] is not None


def test_status_ranks_the_loop_furthest_outside_its_band_first(daemon, port, client_session):
    daemon(registry_text("s/a", "s/b", "s/c"))
    c = client_session(port)
    publish(c, "s/a", fault_trace(6, N))
    publish(c, "s/b", fault_trace(7, N, at=TRAIN + 1000, kind="noise"))
    publish(c, "s/c", fault_trace(8, N))
    wait_for(
        lambda: [s["counters"]["tested"] for s in status(c)] == [4000] * 3,
        what="all samples tested",
    )
    ranked = sorted(status(c), key=lambda s: s["rank"])
    assert [s["rank"] for s in ranked] == [1, 2, 3]
    assert (
        ranked[0]["loop"] == "s/b" and ranked[0]["severity"] > 0 and ranked[0]["state"] == "alarm"
    )
    assert all(s["severity"] < 0 for s in ranked[1:])
    p = ranked[0]["params"]
    assert {"model", "sigma_w2", "alpha", "lambda", "thresholds"} <= set(p)
    one = status(c, wire.status_key("s/a"))
    assert [s["loop"] for s in one] == ["s/a"]


def test_retrain_command_recommissions_and_clears_the_alarm(in_alarm):
    c, alarms = in_alarm("c1", 9, wire.alarms_key("c1"))
    replies = list(c.get(wire.command_key("c1", "retrain"), timeout=5.0))
    assert msgpack.unpackb(replies[0].ok.payload.to_bytes())["result"] == "ok"
    assert state_of(c, "c1") == "training"
    cleared = wait_for(lambda: alarms.messages(kind="cleared"), what="forced clear")
    assert cleared[0]["event_id"] == "c1#2"
    bad = list(c.get(wire.command_key("nope", "retrain"), timeout=5.0))
    assert bad[0].err is not None and "nope" in bad[0].err.payload.to_string()
    bad = list(c.get(wire.command_key("c1", "explode"), timeout=5.0))
    assert "unknown command" in bad[0].err.payload.to_string()


def test_a_bad_registry_file_at_hot_reload_keeps_the_running_loops(
    daemon, tmp_path, port, client_session
):
    d = daemon(registry_text("h1"))
    c = client_session(port)
    runner = d.loops["h1"].runner
    (tmp_path / "registry.yaml").write_text(
        registry_text("h1", "h2").replace("window: 500", "window: -5", 1)
    )
    reply = wait_for(
        lambda: [
            msgpack.unpackb(r.ok.payload.to_bytes())
            for r in c.get("loopwatch/daemons/t1/status", timeout=5.0)
            if msgpack.unpackb(r.ok.payload.to_bytes())["registry_error"]
        ],
        what="registry error reported",
    )
    assert "loops[0] (h1): test.window" in reply[0]["registry_error"]
    assert set(d.loops) == {"h1"} and d.loops["h1"].runner is runner


def test_a_bad_message_is_rejected_alone_and_counted(daemon, port, client_session, collect, routed):
    daemon(registry_text("b1"))
    c = client_session(port)
    health = collect(c, "loopwatch/loops/b1/health")
    routed(wire.health_key("b1"))
    c.put("plant/b1/samples", b"\xc1not msgpack")
    c.put("plant/b1/samples", wire.encode({"t": 1.0, "u": "x", "y": 1.0}))
    c.put("plant/b1/samples", wire.encode({"t": [1.0, 2.0], "u": [1.0], "y": [1.0, 2.0]}))
    c.put("plant/b1/samples", wire.encode({"t": 1.0, "u": 1.0}))
    c.put("plant/b1/samples", wire.encode({"t": 1.0, "u": float("nan"), "y": 1.0}))
    publish(c, "b1", fault_trace(10, 300))
    got = wait_for(
        lambda: status(c)[0]["counters"]["samples"] == 300 and status(c)[0], what="counts"
    )
    assert got["counters"]["rejected"] == {
        "undecodable": 1,
        "wrong_type": 1,
        "unequal_length": 1,
        "missing_field": 1,
        "non_finite": 1,
    }
    reasons = wait_for(
        lambda: {m["reason"] for m in health.messages()} if len(health.messages()) == 5 else None,
        what="health reports",
    )
    assert reasons == {"undecodable", "wrong_type", "unequal_length", "missing_field", "non_finite"}


def run_serve(tmp_path, registry, port, *extra):
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "loopwatch.commands.cli",
            "serve",
            "--registry",
            str(registry),
            "--state-dir",
            str(tmp_path / "state"),
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--daemon-id",
            "proc",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


@pytest.mark.slow
def test_serve_exits_2_on_an_invalid_registry_naming_entry_and_field(tmp_path, port):
    reg = tmp_path / "bad.yaml"
    reg.write_text(registry_text("ok1", "area1/broken").replace("level: 0.001", "level: 7", 2))
    proc = run_serve(tmp_path, reg, port)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 2
    assert "loops[0] (ok1): test.level" in err and "less than 1" in err


@pytest.mark.slow
def test_serve_stops_cleanly_on_sigterm_within_5_s(tmp_path, port):
    reg = tmp_path / "r.yaml"
    reg.write_text(registry_text("sig1"))
    proc = run_serve(tmp_path, reg, port)
    try:
        wait_for(
            lambda: "daemon_started" in (proc.stderr.readline() or "exited"),
            timeout=20,
            what="daemon start",
        )
        with zenoh.open(client_config(port)) as s:
            wait_for(
                lambda: list(s.liveliness().get("loopwatch/daemons/*", timeout=1.0)),
                what="daemon token",
            )
        started = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
        assert time.monotonic() - started < 5.0
        assert proc.returncode == 0
        lines = [json.loads(line) for line in err.splitlines() if line.startswith("{")]
        assert lines[-1]["event"] == "daemon_stopped"
        assert os.path.exists(tmp_path / "state" / "loops" / "sig1.msgpack")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


def test_acknowledge_and_shelve_over_zenoh(in_alarm):
    c, events = in_alarm("k1", 11, wire.events_key("k1"))

    def command(name, params=""):
        (reply,) = list(c.get(wire.command_key("k1", name) + params, timeout=5.0))
        return reply

    detail = status(c)[0]["alarm_detail"]["variance"]
    assert detail == {"active": True, "acknowledged": False, "shelved_until": None}
    ok = msgpack.unpackb(command("ack").ok.payload.to_bytes())
    assert ok["acknowledged"] == ["variance"]
    ok = msgpack.unpackb(command("shelve", "?minutes=15;test=variance").ok.payload.to_bytes())
    assert ok["shelved"] == ["variance"] and ok["until"] > time.time() + 14 * 60
    detail = status(c)[0]["alarm_detail"]["variance"]
    assert detail["acknowledged"] and detail["shelved_until"] == ok["until"]
    bad = command("shelve", "?minutes=forever")
    assert bad.err is not None and "not a number" in bad.err.payload.to_string()
    assert msgpack.unpackb(command("unshelve").ok.payload.to_bytes())["unshelved"] == [
        "variance",
        "mean",
    ]
    assert status(c)[0]["alarm_detail"]["variance"]["shelved_until"] is None
    kinds = wait_for(
        lambda: (
            [
                e["event"]
                for e in events.messages()
                if e["event"] in ("acknowledged", "shelved", "unshelved")
            ]
            or None
        ),
        what="command events",
    )
    wait_for(
        lambda: (
            len(
                [
                    e
                    for e in events.messages()
                    if e["event"] in ("acknowledged", "shelved", "unshelved")
                ]
            )
            == 3
        ),
        what="three command events",
    )
    assert kinds[0] == "acknowledged"
