"""Several daemons in this process, sharing the loops over one Zenoh router on loopback.

Each test has its own port: a router session opened by the test, and daemons in client mode
connected to it, each with its own state directory, ``settle=0.2`` and a JSON log kept in
memory (checked at the end for conflicts and callback errors). Every wait is bounded, and every
daemon and session is closed in ``finally``. ``tests/test_scaleout.py`` is the same story with
real processes and a SIGKILL; here the handovers are planned (a daemon joins, or stops).
"""

from __future__ import annotations

import contextlib
import io
import json
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zenoh

from loopwatch import wire
from loopwatch.daemon import Daemon
from loopwatch.daemon.logs import EventLog
from loopwatch.daemon.ownership import assign
from loopwatch.testing import (
    Collector,
    client_config,
    entry,
    fault_trace,
    free_port,
    holds,
    put_batches,
    router_config,
    wait_for,
    wait_routed,
    write_registry,
)
from loopwatch.testing import StatsLog as Stats
from loopwatch.testing.secure import SECURE_LOOP, SECURE_REGISTRY
from loopwatch.testing.waits import WAIT

pytestmark = pytest.mark.zenoh

TRAIN, WINDOW = 300, 50  # the DC motor trains in a moment with these
BLOCK = zenoh.CongestionControl.BLOCK
QUIET = 0.5  # seconds a "nothing more comes" check waits, after the positive one
BAD_LOG_EVENTS = (
    "loop_held_twice",
    "callback_failed",
    "sample_callback_failed",
    "reconcile_failed",
    "state_write_failed",
    "fit_failed",
    "tick_failed",
)


class Cluster:
    """A router session on a free port, and daemons (clients of it) started on demand."""

    def __init__(self, tmp_path: Path):
        self.tmp = tmp_path
        self.port = free_port()
        self.daemons: dict[str, Daemon] = {}
        self.logs: dict[str, io.StringIO] = {}
        self.sessions: list[zenoh.Session] = []
        self.closers: list = []
        self.router = zenoh.open(router_config(self.port))

    def daemon(self, name: str, registry: Path | None = None, **kw) -> Daemon:
        kw.setdefault("settle", 0.2)
        kw.setdefault("watch_interval", 0.1)
        self.logs[name] = io.StringIO()
        d = Daemon(
            client_config(self.port),
            registry=registry,
            state_dir=self.tmp / f"state-{name}",
            daemon_id=name,
            log=EventLog(name, stream=self.logs[name]),
            **kw,
        )
        self.daemons[name] = d
        d.start()
        return d

    def client(self) -> zenoh.Session:
        s = zenoh.open(client_config(self.port))
        self.sessions.append(s)
        return s

    def log(self, name: str) -> list[dict]:
        return [
            json.loads(line)
            for line in self.logs[name].getvalue().splitlines()
            if line.startswith("{")
        ]

    def no_trouble_logged(self) -> None:
        for name in self.logs:
            bad = [e for e in self.log(name) if e["event"] in BAD_LOG_EVENTS]
            assert not bad, f"{name}: {bad}"

    def close(self) -> None:
        for closer in reversed(self.closers):
            with contextlib.suppress(Exception):
                closer()
        for d in reversed(list(self.daemons.values())):
            with contextlib.suppress(Exception):
                d.stop()
        for s in reversed(self.sessions):
            with contextlib.suppress(Exception):
                s.close()
        self.router.close()


@pytest.fixture
def cluster(tmp_path: Path):
    """A router on a free port; daemons and clients started by the test, all closed at teardown."""
    c = Cluster(tmp_path)
    try:
        yield c
    finally:
        c.close()


def running(daemons) -> dict[str, list[str]]:
    """Which daemons run each loop (by their ``loops``)."""
    out: dict[str, list[str]] = {}
    for d in daemons:
        for loop in list(d.loops):
            out.setdefault(loop, []).append(d.daemon_id)
    return out


def placed_as(daemons, expected: dict[str, str]) -> bool:
    """Every loop runs on exactly the daemon ``expected`` names, and nothing else runs."""
    return running(daemons) == {loop: [d] for loop, d in expected.items()}


def registry_of(tmp_path: Path, loops) -> Path:
    return write_registry(
        tmp_path / "registry.yaml", *(entry(loop, train=TRAIN, window=WINDOW) for loop in loops)
    )


def train(session, loops, traces, stop: int = TRAIN + 100) -> None:
    """Training data and a little more, in batches of 100, to every loop."""
    for loop in loops:
        pub = session.declare_publisher(f"plant/{loop}/samples", congestion_control=BLOCK)
        try:
            wait_for(
                lambda pub=pub: pub.matching_status.matching,
                timeout=WAIT,
                what=f"a subscriber of {loop}",
            )
            put_batches(pub, traces[loop], 0, stop)
        finally:
            pub.undeclare()


def _counters(runner) -> dict:
    """A runner's counters as one message left them: under its lock, which a message's whole
    feed holds (``samples`` is counted before the samples are tested)."""
    with runner.lock:
        return dict(runner.counters)


def runner_of(daemons, loop: str):
    for d in daemons:
        h = d.loops.get(loop)
        if h is not None:
            return h.runner
    return None


# -- 1. shards pin areas to daemons ---------------------------------------------------------------------

AREA1 = [f"area1/m{i}" for i in range(6)]
AREA2 = [f"area2/m{i}" for i in range(6)]


def test_a_shard_pins_its_area_and_its_loops_fall_back_when_its_daemon_stops(tmp_path, cluster):
    split = assign(AREA2, ["B", "C"])
    fallback = assign(AREA1, ["B", "C"])
    assert set(split.values()) == {"B", "C"} and set(fallback.values()) == {"B", "C"}, (
        "names that split"
    )
    reg = registry_of(tmp_path, AREA1 + AREA2)
    cl = cluster
    a = cl.daemon("A", reg, shard="area1/**")
    b = cl.daemon("B", reg)
    c = cl.daemon("C", reg)
    ds = (a, b, c)
    expected = {**{loop: "A" for loop in AREA1}, **split}
    wait_for(
        lambda: placed_as(ds, expected), timeout=WAIT, what="A runs area1, B and C split area2"
    )
    assert set(a.loops) == set(AREA1)
    assert set(b.loops) | set(c.loops) == set(AREA2) and set(b.loops) and set(c.loops)
    # every daemon knows every loop and every daemon's shard
    assert all(set(d.applied) == set(AREA1 + AREA2) for d in ds)
    assert all(d.members.shards == {"A": "area1/**", "B": None, "C": None} for d in ds)
    # steady: no loop on two daemons, none dropped
    holds(lambda: placed_as(ds, expected), QUIET, "the placement", explain=lambda: running(ds))

    taken = b.counters["taken_over"] + c.counters["taken_over"]
    stopped = time.monotonic()
    a.stop()
    after = {**fallback, **split}
    wait_for(lambda: placed_as((b, c), after), timeout=WAIT, what="area1 falls back to B and C")
    fell_back = time.monotonic() - stopped
    assert all(d.members.shards == {"B": None, "C": None} for d in (b, c))
    # from A's final (released) states, not from scratch (the counter moves just after the
    # loop is in ``loops``: waited for, not read at once)
    wait_for(
        lambda: b.counters["taken_over"] + c.counters["taken_over"] - taken == len(AREA1),
        timeout=WAIT,
        what="area1 taken over from A's copies",
    )
    holds(
        lambda: placed_as((b, c), after),
        QUIET,
        "the fallback placement",
        explain=lambda: running((b, c)),
    )
    cl.no_trouble_logged()
    print({"fell_back_s": round(fell_back, 3)})


# -- 2. registrations over Zenoh with two daemons ---------------------------------------------------------


def registration(loop: str, **test) -> str:
    e = entry(loop, train=TRAIN, window=WINDOW)
    del e["id"]  # taken from the key
    e["test"].update(test)
    return json.dumps(e)


def registry_replies(session) -> list[tuple[str, dict]]:
    # consolidation NONE: a loop listed by two daemons must show up twice, not be merged
    return [
        (str(r.ok.key_expr), json.loads(r.ok.payload.to_string()))
        for r in session.get(
            wire.ALL_REGISTRY, timeout=5.0, consolidation=zenoh.ConsolidationMode.NONE
        )
        if r.ok is not None
    ]


def test_a_registration_is_applied_by_every_daemon_run_by_its_owner_and_announced_once(
    tmp_path, cluster
):
    loops = [f"area{i % 3}/z{i}" for i in range(6)]
    owners = assign(loops, ["A", "B"])
    assert set(owners.values()) == {"A", "B"}
    bad = "area9/bad"
    cl = cluster
    a = cl.daemon("A")
    b = cl.daemon("B")
    ds = (a, b)
    wait_for(
        lambda: all(set(d.members.shards) == {"A", "B"} for d in ds),
        timeout=WAIT,
        what="each sees the other",
    )
    tool = cl.client()
    events = Collector(tool, wire.ALL_EVENTS)
    cl.closers.append(events.close)
    wait_routed(cl.router, wire.events_key(loops[0]))
    for loop in loops:
        tool.put(wire.registry_key(loop), registration(loop))
    wait_for(
        lambda: all(set(d.applied) == set(loops) for d in ds), timeout=WAIT, what="applied by both"
    )
    wait_for(lambda: placed_as(ds, owners), timeout=WAIT, what="each loop run by its owner only")
    wait_for(
        lambda: len(events.messages(event="registered")) >= len(loops),
        timeout=WAIT,
        what="registered events",
    )
    holds(
        lambda: len(events.messages(event="registered")) == len(loops),
        QUIET,
        "one registered event per loop",
    )
    registered = events.messages(event="registered")
    assert sorted(e["loop"] for e in registered) == sorted(loops), "one registered event per loop"
    assert all(e["daemon"] == owners[e["loop"]] for e in registered), "announced by the owner"
    assert all(d.applied[loop][1] == "zenoh" for d in ds for loop in loops)

    listed = registry_replies(tool)
    assert sorted(k for k, _ in listed) == sorted(wire.registry_key(loop) for loop in loops), (
        "each entry once"
    )
    assert all(v["source"] == "zenoh" and v["test"]["window"] == WINDOW for _, v in listed)

    # an invalid entry: rejected by both, announced once, applied by neither
    tool.put(wire.registry_key(bad), registration(bad, window=0))
    wait_for(
        lambda: events.messages(loop=bad, event="rejected"), timeout=WAIT, what="the rejection"
    )
    wait_for(
        lambda: all(d.counters["registrations_rejected"] == 1 for d in ds),
        timeout=WAIT,
        what="both daemons refused it",
    )
    holds(lambda: len(events.messages(loop=bad)) == 1, QUIET, "one event of the bad entry")
    rejected = events.messages(loop=bad)
    assert len(rejected) == 1 and rejected[0]["event"] == "rejected", rejected
    assert (
        rejected[0]["daemon"] == assign([bad], ["A", "B"])[bad]
        and "test.window" in rejected[0]["reason"]
    )
    assert all(bad not in d.applied and bad not in d.loops for d in ds)

    # delete: unregistered on both, announced once
    gone = loops[:2]
    for loop in gone:
        tool.delete(wire.registry_key(loop))
    wait_for(
        lambda: all(not set(gone) & set(d.applied) for d in ds),
        timeout=WAIT,
        what="unregistered on both",
    )
    wait_for(
        lambda: len(events.messages(event="unregistered")) >= len(gone),
        timeout=WAIT,
        what="unregistered events",
    )
    holds(
        lambda: len(events.messages(event="unregistered")) == len(gone),
        QUIET,
        "one unregistered event per loop",
    )
    unregistered = events.messages(event="unregistered")
    assert sorted(e["loop"] for e in unregistered) == sorted(gone)
    assert all(e["daemon"] == owners[e["loop"]] for e in unregistered)
    assert placed_as(ds, {loop: owners[loop] for loop in loops[2:]}), running(ds)
    assert sorted(k for k, _ in registry_replies(tool)) == sorted(
        wire.registry_key(loop) for loop in loops[2:]
    )
    cl.no_trouble_logged()


def test_a_daemon_joining_after_a_zenoh_registration_leaves_no_loop_unrun(tmp_path, cluster):
    """Zenoh registrations persist in each daemon's own state directory, and a starting daemon asks
    the others for theirs (``loopwatch/registry/**?zenoh``). So B, joining after a registration,
    has the loops, takes those that hash to it, and every loop runs on exactly one daemon and is
    listed once. (Without the query, the loops that hash to B ran nowhere: the bug this pins.)"""
    loops = [f"area{i % 3}/z{i}" for i in range(6)]
    owners = assign(loops, ["A", "B"])
    assert set(owners.values()) == {"A", "B"}
    cl = cluster
    a = cl.daemon("A")
    tool = cl.client()
    for loop in loops:
        tool.put(wire.registry_key(loop), registration(loop))
    wait_for(lambda: set(a.loops) == set(loops), timeout=WAIT, what="A runs every registered loop")
    b = cl.daemon("B")
    wait_for(
        lambda: "B" in a.members.shards and "A" in b.members.shards,
        timeout=WAIT,
        what="A and B see each other",
    )
    # A acts upon B's arrival: B takes the loops that hash to it
    wait_for(lambda: placed_as((a, b), owners), timeout=WAIT, what="each loop on its owner")
    # whoever runs them: each registered loop on exactly one daemon, and listed once
    wait_for(
        lambda: set(running((a, b))) == set(loops),
        timeout=WAIT,
        what="every registered loop running",
    )
    assert all(len(ds) == 1 for ds in running((a, b)).values()), running((a, b))
    assert sorted(k for k, _ in registry_replies(tool)) == sorted(
        wire.registry_key(loop) for loop in loops
    )


# -- 3. a late joiner learns the states, then takes everything over at a graceful stop ----------------------


def test_a_late_joiner_learns_the_states_and_takes_over_without_retraining(tmp_path, cluster):
    loops = [f"lj/m{i}" for i in range(4)]
    owners = assign(loops, ["A", "B"])
    moved = sorted(loop for loop in loops if owners[loop] == "B")
    kept = sorted(loop for loop in loops if owners[loop] == "A")
    assert moved and kept
    traces = {loop: fault_trace(40 + i, TRAIN + 300) for i, loop in enumerate(loops)}
    reg = registry_of(tmp_path, loops)
    cl = cluster
    tool = cl.client()
    stats = Stats(tool)
    cl.closers.append(stats.close)
    # flush intervals far beyond the test: the only state publications are the ones the
    # daemon makes at events (training done, claims, releases) and the answer to a query
    a = cl.daemon("A", reg, flush_interval=60.0)
    assert set(a.loops) == set(loops)
    wait_routed(cl.router, wire.stats_key(loops[0]))
    train(tool, loops, traces)
    wait_for(
        lambda: all(
            a.loops[loop].runner.state == "monitoring"
            and a.loops[loop].runner.counters["samples"] == TRAIN + 100
            for loop in loops
        ),
        timeout=WAIT,
        what="every loop monitoring on A",
    )
    thresholds = {loop: a.loops[loop].runner.detector.thresholds for loop in loops}

    b = cl.daemon("B", reg, flush_interval=60.0)
    # right after its start: copies of the loops A still runs, from B's start-up query
    learned = [e for e in cl.log("B") if e["event"] == "states_learned"]
    assert learned and learned[0]["copies"] == len(loops), learned
    for loop in kept:
        assert loop in b.replicas, f"B has no copy of {loop}"
        meta, data = b.replicas[loop]
        assert meta["daemon"] == "A" and meta["held"] is True
        state = msgpack.unpackb(data, raw=False, strict_map_key=False)
        assert state["state"] == "monitoring" and state["counters"]["samples"] == TRAIN + 100
        assert state["detector"] is not None
    wait_for(lambda: placed_as((a, b), owners), timeout=WAIT, what="B takes its share")
    wait_for(
        lambda: b.counters["taken_over"] == len(moved) and a.counters["handed_over"] == len(moved),
        timeout=WAIT,
        what="handed over by A, taken over by B",
    )
    assert all(loop in b.replicas for loop in kept), "the copies of A's loops stay"

    # more samples while both run: each loop on its owner
    for loop in loops:
        tool.put(
            f"plant/{loop}/samples",
            wire.encode(
                {
                    "t": traces[loop].t[400:450].tolist(),
                    "u": traces[loop].u[400:450].tolist(),
                    "y": traces[loop].y[400:450].tolist(),
                }
            ),
        )
    wait_for(
        lambda: all(
            runner_of((a, b), loop) and runner_of((a, b), loop).counters["samples"] == 450
            for loop in loops
        ),
        timeout=WAIT,
        what="450 samples counted on every loop",
    )
    counted = {loop: _counters(runner_of((a, b), loop)) for loop in loops}

    a.stop()  # graceful: the final states, released, then the token goes
    wait_for(
        lambda: placed_as((b,), {loop: "B" for loop in loops}),
        timeout=WAIT,
        what="B runs every loop",
    )
    for loop in loops:
        r = b.loops[loop].runner
        assert r.state == "monitoring" and r.detector.fitted, (loop, r.state)
        assert r.detector.thresholds == thresholds[loop], f"{loop} was retrained"
        assert r.counters["samples"] == counted[loop]["samples"] == 450
        assert r.counters["tested"] == counted[loop]["tested"]
        assert r.counters["training_restarts"] == 0

    for loop in loops:
        tool.put(
            f"plant/{loop}/samples",
            wire.encode(
                {
                    "t": traces[loop].t[450:500].tolist(),
                    "u": traces[loop].u[450:500].tolist(),
                    "y": traces[loop].y[450:500].tolist(),
                }
            ),
        )
    wait_for(
        lambda: all(b.loops[loop].runner.counters["samples"] == 500 for loop in loops),
        timeout=WAIT,
        what="B counts on from A's 450",
    )
    wait_for(
        lambda: all(450.0 in [t for r in stats.of(loop, "B") for t in r[3]] for loop in loops),
        timeout=WAIT,
        what="B's stats of the last batch",
    )
    for loop in loops:
        mine = stats.of(loop, "B")
        assert {r[4] for r in mine} == {"monitoring"}, (
            f"{loop}: B's stats states { ({r[4] for r in mine}) }"
        )
        theirs = stats.of(loop, "A")
        assert {r[4] for r in theirs} <= {"training", "monitoring"} and theirs
        # each sample once, from whichever daemon ran the loop when it came
        times = stats.times(loop)
        assert sorted(times) == [float(k) for k in range(500)] == sorted(set(times))
    cl.no_trouble_logged()


# -- 4. no sample processed twice, none lost, when a daemon joins while data flows -----------------------

RATE = 200.0  # single samples per second, per loop


class Streamer(threading.Thread):
    """Single-sample messages to each loop, at RATE per loop, from sample START on."""

    START = TRAIN + 100

    def __init__(self, session: zenoh.Session, traces: dict):
        super().__init__(name="streamer", daemon=True)
        self.traces = traces
        self.pubs = {
            loop: session.declare_publisher(f"plant/{loop}/samples", congestion_control=BLOCK)
            for loop in traces
        }
        self.halt = threading.Event()
        self.sent: list[tuple[float, int]] = []  # (when, k): sample k sent to every loop
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            k, began = self.START, time.monotonic()
            while not self.halt.is_set() and k < len(next(iter(self.traces.values())).t):
                for loop, tr in self.traces.items():
                    self.pubs[loop].put(
                        wire.encode({"t": float(tr.t[k]), "u": float(tr.u[k]), "y": float(tr.y[k])})
                    )
                self.sent.append((time.monotonic(), k))
                k += 1
                delay = began + (k - self.START) / RATE - time.monotonic()
                if delay > 0:
                    time.sleep(delay)  # paced: RATE samples a second
        except Exception as exc:  # reported by the test
            self.error = exc

    def close(self) -> None:
        self.halt.set()
        self.join(timeout=5)
        for pub in self.pubs.values():
            pub.undeclare()


@pytest.mark.slow
def test_a_daemon_joining_while_data_flows_makes_no_sample_processed_twice_nor_lost(
    tmp_path, cluster
):
    loops = [f"flow/m{i}" for i in range(9)]
    two = assign(loops, ["A", "B"])
    three = assign(loops, ["A", "B", "C"])
    to_c = sorted(loop for loop in loops if three[loop] == "C")
    assert len(to_c) == 3 and {two[loop] for loop in to_c} == {"A", "B"}, "a third moves, from both"
    traces = {loop: fault_trace(60 + i, TRAIN + 100 + 1200) for i, loop in enumerate(loops)}
    reg = registry_of(tmp_path, loops)
    cl = cluster
    a = cl.daemon("A", reg, flush_interval=1.0)
    b = cl.daemon("B", reg, flush_interval=1.0)
    wait_for(lambda: placed_as((a, b), two), timeout=WAIT, what="A and B share the loops")
    tool = cl.client()
    stats = Stats(tool)
    cl.closers.append(stats.close)
    wait_routed(cl.router, wire.stats_key(loops[0]))
    train(tool, loops, traces)
    wait_for(
        lambda: all(runner_of((a, b), loop).state == "monitoring" for loop in loops),
        timeout=WAIT,
        what="every loop monitoring",
    )
    streamer = Streamer(tool, traces)
    cl.closers.append(streamer.close)
    streamer.start()
    wait_for(lambda: len(streamer.sent) >= RATE, timeout=WAIT, what="a second's samples streamed")
    handed = a.counters["handed_over"] + b.counters["handed_over"]  # B's share, when B started
    joined = time.monotonic()
    c = cl.daemon("C", reg, flush_interval=1.0)
    wait_for(lambda: placed_as((a, b, c), three), timeout=WAIT, what="C takes its share")
    placed = time.monotonic()
    moved_by = placed - joined
    wait_for(
        lambda: sum(when >= placed for when, _ in streamer.sent) >= 1.5 * RATE,
        timeout=WAIT,
        what="1.5 s of samples streamed after the handover",
    )
    streamer.close()
    assert streamer.error is None, repr(streamer.error)
    sent = [k for _, k in streamer.sent]
    after_join = [k for when, k in streamer.sent if when >= joined]
    assert len(after_join) > RATE, "samples kept flowing across the handover"
    expected = [float(k) for k in range(TRAIN + 100)] + [float(k) for k in sent]

    def complete():
        return all(len(stats.times(loop)) >= len(expected) for loop in loops)

    with contextlib.suppress(AssertionError):
        wait_for(complete, timeout=WAIT, what="every sample's stats")
    holds(lambda: not stats.twice(), 0.3, "each sample's stats once", explain=stats.twice)

    report = {
        "sent_per_loop": len(sent),
        "after_join": len(after_join),
        "moved": to_c,
        "handover_s": round(moved_by, 3),
    }
    twice, missing = {}, {}
    for loop in loops:
        times = stats.times(loop)
        seen: dict[float, int] = {}
        for t in times:
            seen[t] = seen.get(t, 0) + 1
        twice[loop] = sorted(t for t, n in seen.items() if n > 1)
        missing[loop] = sorted(set(expected) - set(seen))
    print(report, {"missing": {k: len(v) for k, v in missing.items()}})
    # nothing processed twice, on any loop (across the three daemons)
    assert not any(twice.values()), {loop: ts[:10] for loop, ts in twice.items() if ts}
    # nothing lost on the loops that moved to C, after C's start (the planned handover)
    lost_after = {loop: [t for t in missing[loop] if t >= float(after_join[0])] for loop in to_c}
    assert not any(lost_after.values()), {
        loop: (len(ts), ts[:10]) for loop, ts in lost_after.items() if ts
    } | report
    # nor anywhere else: the loops that stayed lose nothing either
    assert not any(missing.values()), {
        loop: (len(ts), ts[:10]) for loop, ts in missing.items() if ts
    }
    # and they did move: C's stats for its loops, none from C for the others
    for loop in loops:
        by = {r[2] for r in stats.of(loop) if r[3][0] >= float(after_join[-1]) - 50}
        assert by == {three[loop]}, (loop, by)
    assert c.counters["taken_over"] == len(to_c)
    assert a.counters["handed_over"] + b.counters["handed_over"] - handed == len(to_c)
    cl.no_trouble_logged()


# -- 5. the secured site: only a daemon may publish a loop's state ----------------------------------------

# deploy/security/router.json5's daemon policy has the scale-out rules (daemon-watch-daemons,
# daemon-see-daemons, daemon-share-state, daemon-ask-daemons, daemon-hear-daemons); no other role may
# put on loopwatch/state/**.


def secured_daemon(site, tmp_path: Path, name: str) -> Daemon:
    registry = tmp_path / "registry.yaml"
    registry.write_text(SECURE_REGISTRY)
    return Daemon(
        site.config("daemon"),
        registry=registry,
        state_dir=tmp_path / f"state-{name}",
        daemon_id=name,
        watch_interval=0.1,
        settle=0.2,
        log=EventLog(name, stream=io.StringIO()),
    )


def test_only_a_daemon_identity_may_publish_a_loops_state(site, tmp_path):
    """The HMI and the plant publisher cannot put on ``loopwatch/state/<loop>``: a daemon does not
    receive it. The positive control is a second session with the daemon's identity."""
    d = secured_daemon(site, tmp_path, "sec1")
    d.start()
    try:
        hmi = site.open("hmi")
        plant = site.open("plant-publisher")
        probe = site.open("daemon")

        def forge(session, who: str) -> None:
            loop = f"area1/{who}"
            meta = {"loop": loop, "daemon": who, "generation": 99, "seq": 1, "held": False}
            session.put(
                wire.state_key(loop),
                msgpack.packb({"state": "monitoring"}),
                attachment=msgpack.packb(meta),
            )

        forge(hmi, "hmi")
        forge(plant, "plant")
        forge(probe, "probe")
        wait_for(
            lambda: "area1/probe" in d.replicas,
            timeout=WAIT,
            what="the daemon identity's state at the daemon",
        )
        holds(
            lambda: not {"area1/hmi", "area1/plant"} & set(d.replicas),
            QUIET,
            "no state put by the HMI or the plant at the daemon",
        )
        assert set(d.replicas) == {"area1/probe"} and set(d.loops) == {SECURE_LOOP}
    finally:
        d.stop()


def test_two_daemons_on_the_secured_site_share_the_loop(site, tmp_path):
    """What the missing rules cost: each daemon alone thinks it is the only one and runs the loop."""
    ds = [secured_daemon(site, tmp_path, name) for name in ("sec1", "sec2")]
    try:
        for d in ds:
            d.start()
        wait_for(
            lambda: all(set(d.members.shards) == {"sec1", "sec2"} for d in ds),
            timeout=WAIT,
            what="each daemon sees the other",
        )
        owner = assign([SECURE_LOOP], ["sec1", "sec2"])[SECURE_LOOP]
        wait_for(
            lambda: placed_as(ds, {SECURE_LOOP: owner}),
            timeout=WAIT,
            what="the loop on its owner only",
        )
    finally:
        for d in reversed(ds):
            d.stop()
