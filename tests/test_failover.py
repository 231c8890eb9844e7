"""No sample lost at a take-over, with real processes on loopback: a router, three daemons and a
plant publishing continuously with zenoh's advanced publisher (a cache of the last seconds).

A SIGKILL of the daemon with the most loops, and a burst of 500 samples per loop right after it:
every sample time of every loop is in the stats at least once, a sample in the stats twice
(tested by the dead daemon after its last copy, then again by its successor) has the same
numbers both times and lies in the replay interval, and no alarm is raised twice under two ids.
Across a router restart, with the daemons' and the plant's sessions its clients: every sample
time of every loop is in the stats once, the ones put while the route was broken recovered from
the publishers' caches (none counted lost), and no daemon cut off from its router takes the
others' loops, so no sample is tested twice.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zenoh

from loopwatch import wire
from loopwatch.commands.args import apply_link_timing
from loopwatch.daemon.logs import EventLog
from loopwatch.daemon.ownership import assign
from loopwatch.sim.catalog import registry_entries, registry_yaml
from loopwatch.testing import StatsLog, client_config, free_port, loop_status, query, wait_for
from loopwatch.testing.events import alarm_sequence_is_consistent, distinct_events
from loopwatch.testing.processes import (
    client_daemon,
    log_events,
    spawn_router,
    stop_process,
    wait_log,
)

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

DAEMONS = ("d1", "d2", "d3")
LOOPS = [f"area{a}/m{i}" for a in (1, 2) for i in range(4)]
RATE = 50.0  # samples a second per loop
LEASE_S = 10.0  # zenoh's default transport/link/tx/lease
TRAIN = 500
BURST = 500  # samples per loop put at once right after the kill
FAULTY = "area1/m0"
DEFS = [f"{loop}=dc_motor" for loop in LOOPS]


class Plant:
    """The plant process (``tests/burst_plant.py``): the loops at RATE in real time, a burst on
    demand; sample k of every loop is at ``k / RATE``."""

    def __init__(self, port: int):
        args = [f"{loop}=dc_motor" for loop in LOOPS]
        args[LOOPS.index(FAULTY)] += f"@{TRAIN + 100}:poles"
        self.proc = subprocess.Popen(
            [
                sys.executable,
                str(Path(__file__).with_name("burst_plant.py")),
                str(port),
                str(RATE),
                *args,
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        self.sent = 0
        self.answer(60.0)

    def answer(self, timeout: float = 10.0) -> int:
        got: list[str] = []
        reader = threading.Thread(target=lambda: got.append(self.proc.stdout.readline()))
        reader.start()
        reader.join(timeout)
        assert got and got[0].startswith("sent"), f"the plant did not answer: {got}"
        self.sent = int(got[0].split()[1])
        return self.sent

    def command(self, text: str) -> int:
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()
        return self.answer()

    @property
    def put(self) -> dict[str, list[float]]:
        return {loop: [k / RATE for k in range(self.sent)] for loop in LOOPS}

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.command("stop")
            except (AssertionError, OSError):
                pass
        stop_process(self.proc)


def daemon(tmp_path: Path, name: str, port: int, registry: Path) -> object:
    return client_daemon(
        tmp_path / f"{name}.log",
        port,
        name,
        registry,
        tmp_path / f"state-{name}",
        *("--flush-interval", "1", "--flush-samples", "100"),
    )


@pytest.fixture
def cluster(tmp_path, monkeypatch):
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "1")
    port = free_port()
    registry = tmp_path / "registry.yaml"
    registry.write_text(
        registry_yaml(registry_entries(DEFS, training_samples=TRAIN, window=100, level=1e-4))
    )
    procs: dict[str, object] = {"router": spawn_router(port)}
    session = zenoh.open(client_config(port))
    stats = StatsLog(session)
    alarms: list[dict] = []
    alarm_sub = session.declare_subscriber(
        wire.ALL_ALARMS, lambda s: alarms.append(msgpack.unpackb(s.payload.to_bytes()))
    )
    the_plant = None
    try:
        for name in DAEMONS:
            procs[name] = daemon(tmp_path, name, port, registry)
        the_plant = Plant(port)
        wait_for(lambda: stats.monitoring(0.0) >= set(LOOPS), 120, "every loop monitoring")
        since = the_plant.command("burst 0") / RATE
        yield {
            "since": since,
            "port": port,
            "session": session,
            "procs": procs,
            "stats": stats,
            "alarms": alarms,
            "plant": the_plant,
            "tmp": tmp_path,
            "registry": registry,
        }
    finally:
        if the_plant is not None:
            the_plant.close()
        alarm_sub.undeclare()
        stats.sub.undeclare()
        session.close()
        for proc in procs.values():
            stop_process(proc)


def every_sample_once_at_least(
    stats: StatsLog, put: dict[str, list[float]], since: float = 0.0
) -> dict:
    """The times put from ``since`` on and not in the stats, by loop (empty: none lost)."""
    seen = stats.values()
    return {
        loop: missing
        for loop, ts in put.items()
        if (missing := [t for t in ts if t >= since and t not in seen.get(loop, {})])
    }


def repeats_are_identical(stats: StatsLog) -> dict[str, list[float]]:
    """The times of each loop in the stats more than once; asserts they said the same."""
    out: dict[str, list[float]] = {}
    for loop, by_t in stats.values().items():
        for t, rows in by_t.items():
            if len(rows) > 1:
                assert all(r == rows[0] for r in rows), (loop, t, rows)
                out.setdefault(loop, []).append(t)
    return out


def settle_all(c: dict, timeout: float = 30.0) -> None:
    """Wait until every time put has its stats; fail naming what is missing."""
    deadline = time.monotonic() + timeout
    # from the moment every loop was monitoring: the daemons' start is not what is tested (a
    # sample put while its loop moves between settling daemons can miss them all)
    while missing := every_sample_once_at_least(c["stats"], c["plant"].put, c["since"]):
        if time.monotonic() > deadline:
            alive = c["plant"].proc.poll() is None
            raise AssertionError((alive, {k: (len(v), v[:3], v[-1]) for k, v in missing.items()}))
        time.sleep(0.2)


def test_a_sigkill_and_a_burst_right_after_it_lose_no_sample(cluster):
    c = cluster
    stats, the_plant, procs = c["stats"], c["plant"], c["procs"]
    time.sleep(2.0)
    now = time.monotonic()
    owners = stats.owners(now - 1.0)
    counts = {d: sum(d in ds for ds in owners.values()) for d in DAEMONS}
    victim = max(counts, key=counts.get)
    moved = sorted(loop for loop, ds in owners.items() if ds == {victim})
    assert moved, owners
    procs[victim].send_signal(signal.SIGKILL)
    killed = time.monotonic()
    the_plant.command(f"burst {BURST}")  # right after the kill: before anyone knows it
    after = {loop: the_plant.put[loop][-1] for loop in moved}
    wait_for(
        lambda: {r[1] for r in stats.since(killed) if r[2] != victim} >= set(moved),
        10,
        "the victim's loops on the survivors",
    )
    first_stats = min(r[0] for r in stats.since(killed) if r[1] in moved and r[2] != victim)
    # the target is 1 s; measured 2.1 s on the loaded machine (docs/guarantees.md): the
    # bound asserted is the lease's, as for the other take-overs
    print(f"first stats from a survivor {first_stats - killed:.2f} s after the SIGKILL")
    assert first_stats - killed <= LEASE_S + 1
    time.sleep(2.0)
    c["plant"].command("burst 0")
    settle_all(c)
    # repeats: only the victim's loops, only samples the victim had tested (so at or before its
    # last stats), and identical
    repeats = repeats_are_identical(stats)
    last_of_victim = {loop: max(stats.times_of(loop, victim)) for loop in moved}
    assert set(repeats) <= set(moved), repeats
    for loop, ts in repeats.items():
        assert max(ts) <= last_of_victim[loop] <= after[loop], (loop, ts[-3:])
    survivors = [d for d in DAEMONS if d != victim]
    replayed = sum(status(c, d)["counters"]["replayed"] for d in survivors)
    # what the standbys kept since the victim's last copies, tested at the take-over (the end of
    # the burst may come after it, live)
    print(f"replayed {replayed} samples of {len(moved)} loops")
    assert replayed > 0
    alarms = c["alarms"]
    distinct = distinct_events(alarms)

    def of(loop: str) -> list[dict]:
        return [a for a in distinct if a["event_id"].rpartition("#")[0] == loop]

    for loop in LOOPS:  # never a second "raised", under another id, for a standing alarm
        alarm_sequence_is_consistent(of(loop))
    assert all(a["kind"] != "raised" for loop in LOOPS if loop != FAULTY for a in of(loop))


def status(c: dict, daemon_id: str) -> dict:
    (reply,) = query(c["session"], wire.daemon_key(daemon_id) + "/status")
    return reply


def loop_counters(c: dict) -> dict[str, dict]:
    return {loop: (loop_status(c["session"], loop) or {}).get("counters", {}) for loop in LOOPS}


def test_a_router_restart_loses_no_sample(cluster):
    c = cluster
    stats, the_plant = c["stats"], c["plant"]
    time.sleep(1.0)
    # what the daemons' start lost (samples put while loops moved between settling daemons,
    # before ``since``) is not the restart's
    before = loop_counters(c)
    down = [the_plant.command("burst 0") / RATE]
    stop_process(c["procs"]["router"])
    down.append(the_plant.command("burst 0") / RATE)
    time.sleep(1.0)  # the plant goes on publishing into its caches meanwhile
    c["procs"]["router"] = spawn_router(c["port"])
    t_back = the_plant.command("burst 0") / RATE
    wait_for(
        lambda: all(max(stats.times(loop), default=0.0) > t_back + 1.0 for loop in LOOPS),
        30,
        "stats after the router came back",
    )
    # the plant goes on: a sample it put last before stopping could go down with its session,
    # and a hole at the very end would have no later sample to show it
    sent = the_plant.command("burst 0")
    # every sample put while the route was broken came back from the publishers' caches: the
    # daemons saw the hole in seq and asked for it before going on. Every sample time is in the
    # stats but for the stats messages on their way through the router as it died (put from
    # half a second before the stop on: lost to every consumer, though the daemon tested the
    # sample, as its count below says)
    dying = (down[0] - 0.5, down[1])

    def missing() -> dict[str, list[float]]:
        gone = every_sample_once_at_least(stats, the_plant.put, c["since"])
        return {
            k: ts
            for k, v in gone.items()
            if (ts := [t for t in v if not dying[0] <= t <= dying[1]])
        }

    deadline = time.monotonic() + 30
    while (left := missing()) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not left, {k: (len(v), v[:3], v[-1]) for k, v in left.items()}
    in_flight = every_sample_once_at_least(stats, the_plant.put, c["since"])
    # every sample reached its daemon once: received (live or from a cache) or counted lost
    wait_for(
        lambda: all(
            n.get("samples", -1) + n.get("lost", 0) >= sent for n in loop_counters(c).values()
        ),
        30,
        "every sample counted by its daemon",
    )
    after = loop_counters(c)
    figures = {
        loop: {k: n.get(k, 0) - before[loop].get(k, 0) for k in ("recovered", "lost")}
        for loop, n in after.items()
    }
    print(
        f"router restart: recovered and lost by loop {figures}; stats lost with the router "
        f"{ {k: v for k, v in in_flight.items()} or 'none' }"
    )
    assert all(f["lost"] == 0 for f in figures.values()), figures
    assert all(n.get("rejected") == before[loop].get("rejected") for loop, n in after.items()), (
        before,
        after,
    )
    assert sum(f["recovered"] for f in figures.values()) > 0, figures
    # a daemon that lost its router took nothing over: each loop stayed where it was, so no
    # sample was tested twice (nor fed twice, from the cache and live)
    assert not stats.twice(), stats.twice()


def test_back_from_a_lost_router_a_daemon_takes_a_dead_holders_loops_only_after_a_lease(
    tmp_path, monkeypatch
):
    """Two client daemons of a router process; the router stops, one daemon is SIGKILLed
    meanwhile, the router comes back. The survivor, back, takes the dead daemon's loops, but only
    once a lease has passed since ``router_back``: a holder that is alive reconnects within it
    (its own retries are shorter), and taking its loops at once would run them twice."""
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "1")
    lease = 2.0
    port = free_port()
    registry = tmp_path / "registry.yaml"
    registry.write_text(registry_yaml(registry_entries(DEFS, training_samples=TRAIN, window=100)))
    logs = {name: tmp_path / f"{name}.log" for name in ("d1", "d2")}
    procs: dict[str, object] = {"router": spawn_router(port)}
    try:
        for name, log in logs.items():
            procs[name] = client_daemon(
                log,
                port,
                name,
                registry,
                tmp_path / f"state-{name}",
                "--lease",
                lease,
                "--reconnect",
                0.5,
            )
        for name, log in logs.items():
            wait_log(log, "daemon_started", procs[name], 60)

        def settled() -> set[str] | None:
            """d2's loops once the two daemons hold every loop between them, once each (a daemon
            that starts first may run another's loops for a moment and hand them over)."""
            d1, d2 = _held(logs["d1"]), _held(logs["d2"])
            return d2 if d2 and not d1 & d2 and d1 | d2 == set(LOOPS) else None

        theirs = wait_for(settled, 30, "the loops split between d1 and d2")
        stop_process(procs["router"])
        try:
            wait_for(lambda: _last(logs["d1"], "router_lost"), 10, "d1 sees its router gone")
        except AssertionError as exc:
            # seen once in CI (session 16) and not reproduced: keep d1's own account of it
            events = [(e["ts"], e["event"]) for e in log_events(logs["d1"])]
            raise AssertionError(f"{exc}; d1's last events: {events[-12:]}") from None
        procs["d2"].send_signal(signal.SIGKILL)
        procs["d2"].wait(timeout=5)
        procs["router"] = spawn_router(port)
        back = wait_for(lambda: _last(logs["d1"], "router_back"), 30, "d1 back")["ts"]

        def taken() -> dict[str, float]:
            """d1's loops started since it was back, in seconds after ``router_back``."""
            return {
                e["loop"]: e["ts"] - back
                for e in log_events(logs["d1"])
                if e["event"] == "loop_started" and e["ts"] > back
            }

        wait_for(lambda: set(taken()) >= theirs, lease + 10, "d2's loops on d1")
        time.sleep(0.5)  # nothing more comes
        got = taken()
        print(f"d2's loops taken by d1, seconds after router_back: {got}")
        assert set(got) == theirs, (got, theirs)
        # the membership thread looks again when the grace ends: a tick (20 ms) later at most,
        # and the claims one after another
        assert all(lease - 0.05 <= dt <= lease + 2.0 for dt in got.values()), got
    finally:
        for proc in procs.values():
            stop_process(proc)


def test_a_client_daemon_whose_router_goes_just_after_a_token_takes_nothing(
    tmp_path, port, make_daemon
):
    """Three client daemons in this process, of a router process, all with a lease of 2 s and a
    keep-alive every 0.5 s. A lost link deletes the other daemons' tokens a moment before the
    session stops listing its router, so a client daemon re-places its loops only once its router
    has stayed listed for ``confirm`` (0.5 s here) after a token went. d3 stops: d1 takes its
    share of d3's loops that much later. d2 stops; the router freezes (SIGSTOP) as d1 hears of it
    and is killed 0.25 s later: d1 takes none of d2's loops (it took them 0.1 s after the token
    before, and then did not see its router go), says ``router_lost``, and takes them once a new
    router is up (``router_back``), d2 having handed them over as it stopped."""
    lease, keep_alive = 2.0, 0.5

    def start_router() -> subprocess.Popen:
        log = tmp_path / f"router-{time.monotonic_ns()}.log"
        proc = subprocess.Popen(
            [sys.executable, "-m", "loopwatch.commands.cli", "router", "--listen"]
            + [f"tcp/127.0.0.1:{port}", "--lease", str(lease), "--keep-alive", str(keep_alive)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=open(log, "w"),
        )
        wait_for(lambda: proc.poll() is not None or _last(log, "router_started"), 60, "the router")
        assert proc.poll() is None, log.read_text()
        return proc

    routers = [start_router()]
    frozen = threading.Event()
    try:
        registry = tmp_path / "registry.yaml"
        registry.write_text(
            registry_yaml(registry_entries(DEFS, training_samples=TRAIN, window=100))
        )
        logs = {name: tmp_path / f"{name}.log" for name in ("d1", "d2", "d3")}
        daemons = {}
        for name, log in logs.items():
            conf = client_config(port)
            apply_link_timing(conf, lease=lease, keep_alive=keep_alive, reconnect=0.5)
            daemons[name] = make_daemon(
                registry=registry,
                conf=conf,
                daemon_id=name,
                state_dir=tmp_path / f"state-{name}",
                log=EventLog(name, stream=open(log, "w")),
            )
        assert daemons["d1"].members.confirm == keep_alive

        def split() -> dict[str, set[str]] | None:
            held = {name: _held(log) for name, log in logs.items()}
            every = sorted(loop for h in held.values() for loop in h)
            return held if all(held.values()) and every == sorted(LOOPS) else None

        held = wait_for(split, 30, "the loops split among d1, d2 and d3")

        def first(event: str, after: float = 0.0, **fields: str) -> dict | None:
            return next(
                (
                    e
                    for e in log_events(logs["d1"])
                    if e["event"] == event
                    and e["ts"] > after
                    and all(e.get(k) == v for k, v in fields.items())
                ),
                None,
            )

        def started(since: float) -> dict[str, float]:
            return {
                e["loop"]: e["ts"] - since
                for e in log_events(logs["d1"])
                if e["event"] == "loop_started" and e["ts"] > since
            }

        # 1. d3 stops, its router stays: d1 takes its share once the router has stayed listed
        daemons["d3"].stop()
        gone = wait_for(lambda: first("daemon_left", peer="d3"), 10, "d1 sees d3 go")["ts"]
        share = {k for k in held["d3"] if assign(LOOPS, ["d1", "d2"])[k] == "d1"}
        assert share, held
        wait_for(lambda: set(started(gone)) >= share, 10, "d3's loops on d1")
        assert set(started(gone)) == share, (started(gone), share)
        assert all(keep_alive - 0.05 <= dt <= keep_alive + 2.0 for dt in started(gone).values())
        mine = _held(logs["d1"])

        # 2. d2 stops; its token's deletion is the router's last word to d1, which lists the
        # router for 0.25 s more
        def freeze(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.DELETE and not frozen.is_set():
                routers[0].send_signal(signal.SIGSTOP)
                frozen.set()
                threading.Timer(0.25, routers[0].kill).start()

        watch = (
            daemons["d1"].ctx.session.liveliness().declare_subscriber(wire.daemon_key("d2"), freeze)
        )
        try:
            daemons["d2"].stop()
            assert frozen.wait(10), "d1 did not hear d2 go"
            gone = wait_for(lambda: first("daemon_left", peer="d2"), 5, "d1 sees d2 go")["ts"]
            lost = wait_for(lambda: first("router_lost", after=gone), 5, "d1's router_lost")
        finally:
            watch.undeclare()
        routers[0].wait(timeout=5)
        time.sleep(keep_alive)  # past the time d1 would have taken them
        assert started(gone) == {}, started(gone)
        assert _held(logs["d1"]) == mine

        # 3. a router again: d1, alone now, takes every loop d2 handed over as it stopped
        routers.append(start_router())
        back = wait_for(lambda: first("router_back", after=lost["ts"]), 10, "d1 back")["ts"]
        wait_for(lambda: _held(logs["d1"]) == set(LOOPS), 10, "every loop on d1")
        assert set(started(back)) == set(LOOPS) - mine, (started(back), mine)
    finally:
        if frozen.is_set():
            routers[0].send_signal(signal.SIGCONT)
        for router in routers:
            stop_process(router)


def _held(log: Path) -> set[str]:
    """The loops a daemon runs now, by its log."""
    held: set[str] = set()
    for e in log_events(log):
        if e["event"] == "loop_started":
            held.add(e["loop"])
        elif e["event"] == "loop_handed_over":
            held.discard(e["loop"])
    return held


def _last(log: Path, event: str) -> dict | None:
    found = [e for e in log_events(log) if e["event"] == event]
    return found[-1] if found else None
