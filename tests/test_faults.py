"""Fault tolerance over real Zenoh sessions on loopback: processes killed with SIGKILL (the daemon,
the router, a publisher), and a callback that raises.

Every test uses its own free ports and state directory, bounds every wait, and ends what it
started in ``finally`` (terminate, then kill). Processes write their logs to files in the test's
temporary directory, never to a pipe that nobody reads.
"""

from __future__ import annotations

import io
import json
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
import zenoh

from loopwatch import wire
from loopwatch.daemon.logs import EventLog
from loopwatch.daemon.store import StateStore
from loopwatch.monitor.runner import LoopRunner
from loopwatch.testing import (
    entry,
    fault_trace,
    free_port,
    holds,
    loop_status,
    put_batches,
    query,
    wait_for,
    write_registry,
)
from loopwatch.testing.events import alarm_sequence_is_consistent, distinct_events
from loopwatch.testing.processes import (
    Lines,
    log_events,
    serve,
    spawn_router,
    stop_process,
    wait_log,
)
from loopwatch.testing.waits import WAIT

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

TRAIN, WINDOW = 3000, 500
LEASE_S = 10.0  # zenoh's default transport/link/tx/lease
BLOCK = zenoh.CongestionControl.BLOCK


# -- helpers ---------------------------------------------------------------------------------------


def serve_router(
    log: Path, reg: Path, state_dir: Path, port: int, daemon_id: str
) -> subprocess.Popen:
    """``loopwatch serve`` embedding a router on ``port``, flushing every second."""
    return serve(
        log,
        "--registry",
        reg,
        "--state-dir",
        state_dir,
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--daemon-id",
        daemon_id,
        "--flush-interval",
        "1",
    )


def alarms_logged(*logs: Path) -> list[dict]:
    """The alarm events that the daemon published, from its log (``alarm_raised``/``alarm_cleared``)."""
    return [
        {
            "event_id": e["event_id"],
            "kind": e["event"][len("alarm_") :],
            "test": e["test"],
            "t": e["t"],
        }
        for log in logs
        for e in log_events(log)
        if e["event"] in ("alarm_raised", "alarm_cleared")
    ]


# -- 1. the daemon SIGKILLed mid-stream, then restarted ----------------------------------------------


def test_daemon_sigkill_mid_stream_then_restart_keeps_baseline_and_alarm(
    tmp_path, client_session, collect
):
    """``loopwatch serve`` (embedding a router, flushing every second) is SIGKILLed while a DC
    motor with a poles fault streams in and its alarm stands. Restarted on the same state
    directory it is at once in ``alarm`` with the same trained parameters (no retraining), raises
    no second alarm for the standing one, and tests what is published next.

    What the daemon processed after its last flush is forgotten (expected): the restored counters
    are those of the state file, and the next samples follow a hole in time, so the quality gate
    reports a ``gap`` and warms up before testing again. The alarms of both lives are collected
    twice: on Zenoh, and from the daemon's own log, which also shows what a restarted daemon sends
    before any client can connect (an outbox re-published at start)."""
    loop = "k1/m1"
    reg = write_registry(tmp_path / "registry.yaml", entry(loop))
    state_dir = tmp_path / "state"
    store = StateStore(state_dir)
    fault_at, first = TRAIN + 500, TRAIN + 1500
    mid, total = first + 1000, first + 2000
    trace = fault_trace(31, total, at=fault_at)
    logs = [tmp_path / "life1.log", tmp_path / "life2.log"]
    d1 = d2 = streamer = None
    stop_streaming = threading.Event()
    try:
        # -- life 1: train, raise the alarm, persist; SIGKILL while samples keep coming
        port1 = free_port()
        d1 = serve_router(logs[0], reg, state_dir, port1, "k1")
        wait_log(logs[0], "daemon_started", d1)
        c1 = client_session(port1)
        alarms1 = collect(c1, wire.alarms_key(loop))
        pub1 = c1.declare_publisher(f"plant/{loop}/samples", congestion_control=BLOCK)
        wait_for(lambda: pub1.matching_status.matching, what="the daemon's sample subscriber")
        put_batches(pub1, trace, 0, first)
        raised = wait_for(
            lambda: alarms1.messages(kind="raised"), timeout=20, what="the alarm raised"
        )
        assert (
            raised[0]["event_id"] == f"{loop}#1" and fault_at <= raised[0]["t"] < fault_at + WINDOW
        )
        before = wait_for(
            lambda: (s := loop_status(c1, loop)) and s["counters"]["tested"] == first - TRAIN and s,
            timeout=20,
            what="every sample tested",
        )
        assert before["state"] == "alarm" and before["alarms"]["variance"] and before["params"]
        # the periodic flush writes what came after the alarm's own save
        wait_for(
            lambda: (s := store.load_loop(loop)) and s["counters"]["samples"] == first,
            timeout=WAIT,
            what="the state flushed",
        )

        progress = {"next": first}

        def stream():  # 1000 samples/s, in batches of 100, until told to stop
            for k in range(first, mid, 100):
                if stop_streaming.is_set():
                    return
                put_batches(pub1, trace, k, k + 100)
                progress["next"] = k + 100
                time.sleep(0.1)  # paced at 1000 samples/s, so that the SIGKILL lands mid-stream

        streamer = threading.Thread(target=stream, daemon=True)
        streamer.start()
        wait_for(
            lambda: loop_status(c1, loop)["counters"]["tested"] >= first - TRAIN + 200,
            timeout=WAIT,
            what="the stream under way",
        )
        d1.send_signal(signal.SIGKILL)
        assert d1.wait(timeout=5) == -signal.SIGKILL
        assert progress["next"] < mid - 100, "killed mid-stream"
        stop_streaming.set()
        streamer.join(timeout=5)
        first_life_alarms = alarms1.messages()
        alarms1.close()
        saved = store.load_loop(loop)
        kept = saved["counters"]["samples"]
        assert saved["state"] == "alarm" and first <= kept < mid - 100

        # -- life 2: same state directory, a new port
        port2 = free_port()
        d2 = serve_router(logs[1], reg, state_dir, port2, "k1")
        started = wait_log(logs[1], "loop_started", d2)
        assert started["state"] == "alarm", "restored as it was, not training"
        wait_log(logs[1], "daemon_started", d2)
        c2 = client_session(port2)
        after = wait_for(lambda: loop_status(c2, loop), what="the status after the restart")
        assert after["state"] == "alarm" and after["alarms"]["variance"]
        assert after["params"] == before["params"], "the trained baseline is kept, not retrained"
        assert after["counters"]["samples"] == kept and after["counters"]["training_collected"] == 0
        assert after["counters"]["alarm_events"] == 1
        alarms2 = collect(c2, wire.alarms_key(loop))
        events2 = collect(c2, wire.events_key(loop))
        stats2 = collect(c2, wire.stats_key(loop))
        health2 = collect(c2, wire.health_key(loop))
        pub2 = c2.declare_publisher(f"plant/{loop}/samples", congestion_control=BLOCK)
        wait_for(
            lambda: pub2.matching_status.matching, what="the restarted daemon's sample subscriber"
        )
        sent = put_batches(pub2, trace, mid, total)
        wait_for(
            lambda: len(stats2.messages()) == sent,
            timeout=20,
            what="stats of every message after the restart",
        )
        final = wait_for(
            lambda: (
                (s := loop_status(c2, loop))
                and s["counters"]["samples"] == kept + total - mid
                and s
            ),
            timeout=20,
            what="the new samples counted",
        )
        grown = final["counters"]["tested"] - after["counters"]["tested"]
        assert total - mid - 100 <= grown < total - mid, "tested again after a short warm-up"
        assert wait_for(lambda: health2.messages(event="gap"), what="the hole in time reported")[0][
            "t"
        ] == float(mid)
        assert final["state"] == "alarm" and final["params"] == before["params"]
        assert {m["state"] for m in stats2.messages()} == {"alarm"}
        assert not [
            e
            for e in events2.messages()
            if e["event"] in ("trained", "retraining", "training_failed")
        ]

        # -- alarms across both lives: one event, never a second 'raised' with a new id for the
        # standing alarm. The restarted daemon may re-send the persisted outbox (same event id,
        # same content: at-least-once, see the xfail test below); it is counted once.
        on_zenoh = distinct_events(first_life_alarms + alarms2.messages())
        in_logs = distinct_events(alarms_logged(*logs))
        for events in (on_zenoh, in_logs):
            alarm_sequence_is_consistent(events)
            assert [(a["event_id"], a["kind"], a["test"]) for a in events] == [
                (f"{loop}#1", "raised", "variance")
            ]
        assert final["counters"]["alarm_events"] == 1 and final["counters"]["alarms_raised"] == 1
        print(
            f"\ndaemon SIGKILL: {kept - first} streamed samples were in the last flush, the rest forgotten; "
            f"after the restart {grown} of {total - mid} tested (warm-up)"
        )
    finally:
        stop_streaming.set()
        if streamer is not None:
            streamer.join(timeout=5)
        stop_process(d1)
        stop_process(d2)


def test_an_alarm_published_before_a_crash_is_not_published_again_on_restart(
    tmp_path, client_session, collect
):
    """The alarm is raised by the last message before a quiet spell longer than the flush
    interval; the daemon is then SIGKILLed and restarted. The event was published seconds before
    the crash, so the restarted daemon has nothing to re-send. (It does re-send it: the outbox
    persisted with the alarm's own save is emptied in memory once published, and only a save for
    new samples writes that down.)"""
    loop = "k1/o1"
    reg = write_registry(tmp_path / "registry.yaml", entry(loop))
    state_dir = tmp_path / "state"
    trace = fault_trace(36, TRAIN + 1500, at=TRAIN + 500)
    logs = [tmp_path / "life1.log", tmp_path / "life2.log"]
    d1 = d2 = None
    try:
        port = free_port()
        d1 = serve_router(logs[0], reg, state_dir, port, "k1")
        wait_log(logs[0], "daemon_started", d1)
        c1 = client_session(port)
        alarms = collect(c1, wire.alarms_key(loop))
        stats = collect(c1, wire.stats_key(loop))
        pub = c1.declare_publisher(f"plant/{loop}/samples", congestion_control=BLOCK)
        wait_for(lambda: pub.matching_status.matching, what="the daemon's sample subscriber")
        sent = put_batches(pub, trace, 0, TRAIN)
        wait_for(
            lambda: (s := loop_status(c1, loop)) and s["state"] == "monitoring",
            timeout=20,
            what="trained",
        )
        k = TRAIN
        while not alarms.messages(kind="raised"):  # one message at a time, up to the alarm
            assert k < len(trace), "the fault raised no alarm"
            sent += put_batches(pub, trace, k, k + 100)
            k += 100
            wait_for(lambda: len(stats.messages()) == sent, what="the stats of that message")
        time.sleep(2.2)  # more than two flush intervals, with nothing new
        d1.send_signal(signal.SIGKILL)
        d1.wait(timeout=5)
        d2 = serve_router(logs[1], reg, state_dir, free_port(), "k1")
        wait_log(logs[1], "daemon_started", d2)
        assert alarms_logged(logs[1]) == [], (
            "the restarted daemon re-sent an event published before the crash"
        )
    finally:
        stop_process(d1)
        stop_process(d2)


# -- 2. the router SIGKILLed and restarted ------------------------------------------------------------


def test_daemon_as_client_reconnects_after_a_router_restart(
    tmp_path, port, client_session, collect
):
    """A router process, ``loopwatch serve --mode client`` connected to it, a publisher client
    (this test's session); the router is SIGKILLed and restarted on the same port. The daemon
    reconnects by itself: its liveliness token is visible through the new router (to the old
    client session, which reconnected too, and to a new one), and samples published after the
    restart produce stats. Zenoh's client retries every ``connect/retry`` period (1 s, doubling
    to 4 s by default), so this needs no configuration."""
    loop = "k2/m1"
    reg = write_registry(tmp_path / "registry.yaml", entry(loop, train=300, window=100))
    trace = fault_trace(32, 600)
    log = tmp_path / "daemon.log"
    router = daemon = None
    try:
        router = spawn_router(port)
        daemon = serve(
            log,
            "--connect",
            f"tcp/127.0.0.1:{port}",
            "--mode",
            "client",
            "--registry",
            reg,
            "--state-dir",
            tmp_path / "state",
            "--daemon-id",
            "k2",
        )
        wait_log(log, "daemon_started", daemon)
        c = client_session(port)
        tokens: list[tuple[str, str]] = []
        token_sub = c.liveliness().declare_subscriber(
            wire.daemon_key("k2"),
            lambda s: tokens.append((str(s.kind).rpartition(".")[2], str(s.key_expr))),
            history=True,
        )
        stats = collect(c, wire.stats_key(loop))
        pub = c.declare_publisher(f"plant/{loop}/samples", congestion_control=BLOCK)
        wait_for(lambda: ("PUT", wire.daemon_key("k2")) in tokens, what="the daemon's token")
        wait_for(lambda: pub.matching_status.matching, what="the daemon's sample subscriber")
        sent = put_batches(pub, trace, 0, 400)
        wait_for(lambda: len(stats.messages()) == sent, what="stats before the router crash")
        assert loop_status(c, loop)["state"] == "monitoring"

        router.send_signal(signal.SIGKILL)
        assert router.wait(timeout=5) == -signal.SIGKILL
        stop_process(router)
        killed = time.monotonic()
        wait_for(lambda: tokens[-1][0] == "DELETE", what="the token gone with the router")
        router = spawn_router(port)
        restarted = time.monotonic()
        wait_for(
            lambda: tokens[-1][0] == "PUT",
            timeout=15,
            what="the daemon's token through the new router",
        )
        reconnected = time.monotonic()
        assert daemon.poll() is None, "the daemon kept running"

        c2 = client_session(port)  # a newcomer sees it too
        seen: list[str] = []
        newcomer = c2.liveliness().declare_subscriber(
            wire.daemon_key("k2"),
            lambda s: seen.append(str(s.kind).rpartition(".")[2]),
            history=True,
        )
        wait_for(lambda: "PUT" in seen, what="the token seen by a new session")
        newcomer.undeclare()

        wait_for(
            lambda: pub.matching_status.matching, timeout=WAIT, what="the daemon's subscriber again"
        )
        sent += put_batches(pub, trace, 400, 600)
        wait_for(
            lambda: len(stats.messages()) == sent,
            timeout=WAIT,
            what="stats after the router restart",
        )
        st = wait_for(
            lambda: (s := loop_status(c2, loop)) and s["counters"]["samples"] == 600 and s,
            what="every sample counted",
        )
        assert st["state"] == "monitoring" and st["counters"]["tested"] == 300
        token_sub.undeclare()
        print(
            f"\nrouter restart: killed -> restarted {restarted - killed:.2f} s, "
            f"restarted -> daemon token back {reconnected - restarted:.2f} s"
        )
    finally:
        stop_process(daemon)
        if router is not None:
            stop_process(router)


# -- 3. a publisher killed without a clean close ------------------------------------------------------

PUBLISHER = textwrap.dedent("""
    import json, sys, time
    import zenoh
    from loopwatch.sim import plants
    from loopwatch import wire

    port, loop, n, fault_at, seed = int(sys.argv[1]), sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    token = session.liveliness().declare_token(f"plant/{loop}/alive")
    pub = session.declare_publisher(f"plant/{loop}/samples", congestion_control=zenoh.CongestionControl.BLOCK)
    for _ in range(1000):                      # at most 10 s for the daemon's subscriber
        if pub.matching_status.matching:
            break
        time.sleep(0.01)
    plant = plants.dc_motor(seed=seed)
    plant.schedule(plants.Fault("poles", at=fault_at))
    trace = plant.run(n)
    for k in range(0, n, 100):
        e = min(k + 100, n)
        pub.put(wire.encode({"t": trace.t[k:e].tolist(), "u": trace.u[k:e].tolist(), "y": trace.y[k:e].tolist(),
                             "seq": list(range(k, e))}))
    print("published", n, flush=True)
    time.sleep(120)                            # holding the token until killed
""")


def test_publisher_sigkilled_makes_the_loop_stale_at_once_and_the_alarm_stays(
    tmp_path, port, make_daemon, client_session, collect
):
    """The entry names the publisher's liveliness token (``quality.liveliness``); the publisher,
    a process of its own, declares it and streams a faulty DC motor until an alarm stands. Its
    SIGKILL makes the loop ``stale`` (health message and status) well within the lease (the TCP
    reset on loopback gives milliseconds), and the active alarm stays active: missing data is no
    evidence of recovery.

    clients/plant.py declares no liveliness token, so the publisher is a script of this test."""
    loop = "k3/m1"
    reg = write_registry(
        tmp_path / "registry.yaml",
        entry(loop, quality={"liveliness": f"plant/{loop}/alive", "stale": 30}),
    )
    n, fault_at = TRAIN + 1500, TRAIN + 500
    publisher = None
    try:
        make_daemon(registry=reg, daemon_id="k3", watch_interval=0.1)
        c = client_session(port)
        alarms = collect(c, wire.alarms_key(loop))
        health = collect(c, wire.health_key(loop))
        script = tmp_path / "publisher.py"
        script.write_text(PUBLISHER)
        publisher = subprocess.Popen(
            [sys.executable, str(script), str(port), loop, str(n), str(fault_at), "33"],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        out = Lines(publisher)
        wait_for(lambda: out.find("published"), timeout=30, what="the publisher's samples sent")
        wait_for(lambda: alarms.messages(kind="raised"), timeout=20, what="the alarm raised")
        wait_for(
            lambda: (s := loop_status(c, loop)) and s["counters"]["tested"] == n - TRAIN,
            timeout=20,
            what="every sample tested",
        )
        assert not health.messages(event="stale")

        killed = time.monotonic()
        publisher.send_signal(signal.SIGKILL)
        stale = wait_for(
            lambda: health.messages(event="stale"),
            timeout=LEASE_S + 1.0,
            interval=0.002,
            what="the loop stale",
        )
        elapsed = time.monotonic() - killed
        assert "liveliness" in stale[0]["detail"] and stale[0]["t"] == float(n - 1)
        st = loop_status(c, loop)
        assert st["quality"]["stale"] is True
        assert st["state"] == "alarm" and st["alarms"]["variance"] is True
        holds(
            lambda: alarms.messages(kind="cleared") == [],
            0.3,
            "no clear after the publisher's death",
        )
        assert [a["kind"] for a in alarms.messages()] == ["raised"]
        assert loop_status(c, loop)["alarms"]["variance"] is True
        print(f"\npublisher SIGKILL -> stale health message in {elapsed * 1000:.0f} ms")
        assert elapsed < LEASE_S + 1.0
    finally:
        stop_process(publisher)


def test_a_silent_loop_without_liveliness_goes_stale_after_quality_stale(
    tmp_path, port, make_daemon, client_session, collect
):
    """The timer path: no liveliness token, ``quality.stale: 1.0``. One second of silence after
    the last sample makes the loop stale (the daemon checks once a second, so within about two);
    the next sample ends it."""
    loop = "k3/t1"
    reg = write_registry(tmp_path / "registry.yaml", entry(loop, quality={"stale": 1.0}))
    trace = fault_trace(34, 500)
    make_daemon(registry=reg, daemon_id="k3t", watch_interval=0.1, health_interval=0.1)
    c = client_session(port)
    health = collect(c, wire.health_key(loop))
    stats = collect(c, wire.stats_key(loop))
    pub = c.declare_publisher(f"plant/{loop}/samples", congestion_control=BLOCK)
    wait_for(lambda: pub.matching_status.matching, what="the daemon's sample subscriber")
    sent = put_batches(pub, trace, 0, 400)
    last_put = time.monotonic()
    wait_for(lambda: len(stats.messages()) == sent, what="the stats")
    # an earlier 'stale' (silence before the first sample) has t None: look for this one
    stale = wait_for(
        lambda: [m for m in health.messages(event="stale") if m["t"] == 399.0],
        timeout=WAIT,
        interval=0.01,
        what="the loop stale",
    )
    elapsed = time.monotonic() - last_put
    assert 1.0 <= elapsed < 4.0, elapsed
    assert "no sample for 1 s" in stale[0]["detail"]
    assert loop_status(c, loop)["quality"]["stale"] is True
    put_batches(pub, trace, 400, 401)
    wait_for(lambda: health.messages(event="stale_end"), what="stale_end")
    assert loop_status(c, loop)["quality"]["stale"] is False


# -- 4. a subscriber callback that raises ------------------------------------------------------------


def test_a_raising_sample_callback_is_counted_and_logged_and_the_next_messages_are_processed(
    tmp_path, monkeypatch, port, make_daemon, client_session, collect
):
    """Fault injection: ``LoopRunner.feed`` is wrapped, for this loop only, so that it raises
    RuntimeError for the third message and then behaves as before. The wrapper is installed on
    the class before the daemon starts, because the daemon binds ``runner.feed`` once, when it
    declares the loop's subscriber: replacing it on the runner afterwards would not be seen.
    Batches are published, since single-sample maps of three floats take the daemon's hot path
    (``runner.fast_single``) and do not call ``feed``.

    The daemon counts the failure in ``counters.callback_errors`` of its status, writes a JSON
    log line ``sample_callback_failed`` with the reason, and processes the messages that follow.
    """
    loop = "k4/m1"
    reg = write_registry(tmp_path / "registry.yaml", entry(loop))
    original = LoopRunner.feed
    calls = {"n": 0}

    def feed(self, block):
        if self.loop == loop:
            calls["n"] += 1
            if calls["n"] == 3:
                raise RuntimeError("injected fault in feed")
        return original(self, block)

    monkeypatch.setattr(LoopRunner, "feed", feed)
    trace = fault_trace(35, 1000)
    stream = io.StringIO()
    make_daemon(registry=reg, daemon_id="k4", watch_interval=0.1, log=EventLog("k4", stream=stream))
    c = client_session(port)
    stats = collect(c, wire.stats_key(loop))
    pub = c.declare_publisher(f"plant/{loop}/samples", congestion_control=BLOCK)
    wait_for(lambda: pub.matching_status.matching, what="the daemon's sample subscriber")
    sent = put_batches(pub, trace, 0, 1000)  # 10 messages; the third raises
    wait_for(lambda: len(stats.messages()) == sent - 1, what="stats of the other nine")
    assert calls["n"] == sent
    got = [m["t"][0] for m in stats.messages()]
    assert got == [float(k) for k in range(0, 1000, 100) if k != 200], (
        "the messages after it are processed"
    )
    st = loop_status(c, loop)
    assert st["counters"]["samples"] == 900
    daemon = query(c, f"{wire.daemon_key('k4')}/status")
    assert daemon[0]["counters"]["callback_errors"] == 1
    lines = [json.loads(line) for line in stream.getvalue().splitlines()]
    failed = [e for e in lines if e["event"] == "sample_callback_failed"]
    assert len(failed) == 1
    assert failed[0]["level"] == "error" and failed[0]["loop"] == loop
    assert failed[0]["reason"] == "RuntimeError: injected fault in feed"
    # the seq gap that the lost message leaves is reported as such, not hidden
    assert st["counters"]["lost"] == 100
