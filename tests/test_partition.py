"""Partitions across network namespaces, with real processes: a router and the plant publisher in
this namespace, daemon ``a`` in namespace ``a``, daemons ``b1`` and ``b2`` in namespace ``b``, each
namespace joined to this one by a veth pair of its own. A cut drops every packet of a's link
both ways, silently (the ``blackhole`` qdisc on both ends: no reset, no carrier change), so only
the lease can tell; the heal removes it.

The tests make the namespaces themselves (root, iproute2) and skip, saying why, where they
cannot; the fixture deletes them on every path.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest
import zenoh

from loopwatch import wire
from loopwatch.daemon.ownership import assign
from loopwatch.testing import StatsLog, client_config, free_port, holds, wait_for
from loopwatch.testing.events import alarm_sequence_is_consistent, distinct_events
from loopwatch.testing.netns import Namespaces, measure_cut, unavailable
from loopwatch.testing.processes import log_events, plant_command, plant_registry, stop_process

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

LEASE_S, KEEP_ALIVE_S = 2.0, 0.5  # the daemons' and the router's
DAEMONS = {"a": "a", "b1": "b", "b2": "b"}  # daemon id: namespace
LOOPS = [f"area{a}/m{i}" for a in (1, 2) for i in range(6)]
OWNER = assign(LOOPS, DAEMONS)  # with every daemon connected
FAULTY_A = next(loop for loop in LOOPS if OWNER[loop] == "a")  # a's, faulty during the cut
FAULTY_B = next(loop for loop in LOOPS if OWNER[loop] != "a")  # the other side's, likewise
RATE, BATCH = 50, 5  # samples/s per loop, samples per message
CUT_AT, FAULT_AT = 24.0, 30.0  # plant seconds: training ends at 6 s, the fault during the cut
HEAL_AFTER = 12.0  # seconds of partition, at least (until the alarms are in, if later)


@pytest.fixture
def netns():
    """A factory of namespaces (``add``), all deleted at teardown; skips where none can be made."""
    reason = unavailable()
    if reason is not None:
        pytest.skip(f"network namespaces: {reason}")
    made = Namespaces()
    try:
        yield made
    finally:
        made.close()


def _link_timing(lease: float = LEASE_S, keep_alive: float = KEEP_ALIVE_S) -> list[str]:
    return ["--lease", str(lease), "--keep-alive", str(keep_alive), "--reconnect", "0.5"]


# -- 1. how long a silent partition goes unseen, for two leases -----------------------------------


@pytest.mark.parametrize("lease", [1.0, 2.0])
def test_a_silent_partition_is_seen_within_the_lease_on_both_sides(netns, lease):
    """A router here, a client in namespace ``a``, each watching the other's liveliness token; the
    link is cut silently. Each side sees the other's token go once the lease has passed without
    a word: after the lease less one keep-alive interval at the soonest (the last keep-alive may
    have come just before the cut), and within the lease and a margin for the token's delete to
    be delivered. zenoh's default lease (10 s) fails this. Healed, the client is back within
    the lease and the reconnection period (0.5 s here)."""
    keep_alive = lease / 4
    netns.add("a")
    got = measure_cut(netns, "a", free_port(), lease, keep_alive)
    print(got)
    for detection in (got["seen_here_s"], got["seen_there_s"]):
        assert lease - keep_alive - 0.1 <= detection <= lease + 1.0, got
    assert got["reconnected_s"] <= lease + 0.5 + 1.0, got


# -- 2. one daemon cut off from two: the side with the router runs its loops, the cut-off client sees
# its router gone and takes none, and one owner remains after the heal -----------------------------


def _daemon(tmp_path: Path, name: str, side, port: int, registry: Path) -> subprocess.Popen:
    with open(tmp_path / f"{name}.log", "w") as err:
        return subprocess.Popen(
            side.exec(
                sys.executable,
                "-m",
                "loopwatch.commands.cli",
                "serve",
                "--registry",
                str(registry),
                "--state-dir",
                str(tmp_path / f"state-{name}"),
                "--mode",
                "client",
                "--connect",
                f"tcp/{side.host_ip}:{port}",
                "--daemon-id",
                name,
                "--flush-interval",
                "1",
                *_link_timing(),
            ),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=err,
        )


def plant_time(stats: StatsLog) -> float:
    """The latest sample time in the stats so far (the plant's clock)."""
    with stats.lock:
        rows = stats.rows[-50:]
    return max((max(r[3]) for r in rows if r[3]), default=0.0)


def _events(tmp_path: Path, name: str, event: str) -> list[dict]:
    return [e for e in log_events(tmp_path / f"{name}.log") if e["event"] == event]


def test_a_daemon_cut_off_from_two_gives_its_loops_to_them_then_one_owner_remains(
    tmp_path, netns, monkeypatch
):
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "1")
    assert {OWNER[FAULTY_A], OWNER[FAULTY_B]} != {"a"} and OWNER[FAULTY_A] == "a"
    sides = {"a": netns.add("a"), "b": netns.add("b")}
    port = free_port()
    plant_args = plant_command(port, LOOPS, rate=RATE, batch=BATCH, seed=7)
    registry = tmp_path / "registry.yaml"
    registry.write_text(plant_registry(plant_args, training_samples=300, window=50))
    for loop in (FAULTY_A, FAULTY_B):
        plant_args += ["--fault", f"{loop}@{FAULT_AT:g}s:poles"]
    router_args = [sys.executable, "-m", "loopwatch.commands.cli", "router"]
    for host in ("127.0.0.1", sides["a"].host_ip, sides["b"].host_ip):
        router_args += ["--listen", f"tcp/{host}:{port}"]
    router = subprocess.Popen(
        router_args + _link_timing(),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=open(tmp_path / "router.log", "w"),
    )
    procs: dict[str, subprocess.Popen] = {}
    plant = session = stats = alarms_sub = None
    alarms: list[tuple[float, dict]] = []
    try:
        wait_for(
            lambda: any(
                e["event"] == "router_started" for e in log_events(tmp_path / "router.log")
            ),
            60,
            "the router",
        )
        session = zenoh.open(client_config(port))
        stats = StatsLog(session)
        alarms_sub = session.declare_subscriber(
            wire.ALL_ALARMS,
            lambda s: alarms.append((time.time(), msgpack.unpackb(s.payload.to_bytes()))),
        )
        for name, ns in DAEMONS.items():
            procs[name] = _daemon(tmp_path, name, sides[ns], port, registry)
        for name in DAEMONS:
            wait_for(lambda: _events(tmp_path, name, "daemon_started"), 90, f"{name} started")
        plant = subprocess.Popen(
            plant_args,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=open(tmp_path / "plant.log", "w"),
        )

        # 1. connected: every loop monitored, each by the daemon rendezvous hashing names
        wait_for(lambda: stats.monitoring(0) >= set(LOOPS), 90, "every loop monitoring")
        steady = time.monotonic()
        holds(
            lambda: all(len(d) == 1 for d in stats.owners(steady).values()),
            1.0,
            "each loop's stats from one daemon",
            explain=lambda: stats.owners(steady),
        )
        assert {loop: d.pop() for loop, d in stats.owners(steady).items()} == OWNER
        # the plant's clock, not the wall's: on a loaded machine the plant falls behind
        late = plant_time(stats)
        assert late < CUT_AT - 1, f"commissioning took until t={late:.1f}: the cut comes too late"
        wait_for(lambda: plant_time(stats) >= CUT_AT, 60, f"the plant at t={CUT_AT:g}")

        # 2. the silent cut: each side sees the other go within the lease, and takes its loops
        cut = netns.cut("a")
        cut_mono = time.monotonic()
        for name in DAEMONS:
            wait_for(lambda: _events(tmp_path, name, "daemon_left"), LEASE_S + 3, f"{name} sees")
        detected = {
            name: max(e["ts"] for e in _events(tmp_path, name, "daemon_left")) - cut
            for name in DAEMONS
        }
        moved = [loop for loop in LOOPS if OWNER[loop] == "a"]
        others = assign(LOOPS, ["b1", "b2"])
        wait_for(
            lambda: (
                set(moved)
                <= {
                    r[1]
                    for r in stats.since(cut_mono)
                    if r[2] == others[r[1]] and r[4] != "training"
                }
            ),
            LEASE_S + 3,
            "a's loops on b1 and b2",
        )
        # the cut-off daemon sees every other daemon go, and its router go a moment later: it
        # takes none of their loops (it waits a keep-alive interval for its router) and says so
        wait_for(lambda: _events(tmp_path, "a", "router_lost"), LEASE_S + 3, "a's router_lost")
        # the fault comes during the cut: b1 or b2 raises it on a's loop, and on its own loop
        wait_for(
            lambda: {a["loop"] for _, a in alarms if a["kind"] == "raised"} >= {FAULTY_A, FAULTY_B},
            30,
            "the faulty loops' alarms during the cut",
        )
        time.sleep(max(0.0, cut + HEAL_AFTER - time.time()))

        # 3. the heal: within the lease and 2 s, each loop's stats come from its owner only
        healed = netns.heal("a")
        healed_mono = time.monotonic()
        for name in ("b1", "b2"):
            wait_for(
                lambda: any(e["ts"] > healed for e in _events(tmp_path, name, "daemon_joined")),
                LEASE_S + 5,
                f"{name} sees a again",
            )
        settled = healed_mono + LEASE_S + 2.0
        time.sleep(max(0.0, settled - time.monotonic()))
        holds(
            lambda: all(d == {OWNER[loop]} for loop, d in stats.owners(settled).items()),
            1.5,
            "each loop's stats from its owner only",
            explain=lambda: stats.owners(settled),
        )
        assert set(stats.owners(settled)) == set(LOOPS)
        # the fault stands: the alarm state went back with a's loop (no second raise)
        states = {r[1]: r[4] for r in stats.since(settled) if r[1] in (FAULTY_A, FAULTY_B)}
        assert states == {FAULTY_A: "alarm", FAULTY_B: "alarm"}, states

        # 4. every daemon's copy follows the state that went on: SIGKILL the owner of the other
        # side's faulty loop, and its survivor goes on from the alarm, not from a's stale copy
        victim = OWNER[FAULTY_B]
        survivor = assign(LOOPS, [d for d in DAEMONS if d != victim])[FAULTY_B]
        killed = time.time()
        procs[victim].send_signal(signal.SIGKILL)
        procs[victim].wait(timeout=5)
        killed_mono = time.monotonic()
        wait_for(
            lambda: [r for r in stats.since(killed_mono) if r[1] == FAULTY_B and r[2] == survivor],
            LEASE_S + 2,
            f"{FAULTY_B} on {survivor}",
        )
        holds(
            lambda: all(r[4] == "alarm" for r in stats.since(killed_mono) if r[1] == FAULTY_B),
            1.0,
            f"{FAULTY_B} in alarm on {survivor}",
            explain=lambda: [r[2:] for r in stats.since(killed_mono) if r[1] == FAULTY_B][-3:],
        )
    finally:
        if alarms_sub is not None:
            alarms_sub.undeclare()
        if stats is not None:
            stats.close()
        stop_process(plant)
        for proc in procs.values():
            stop_process(proc)
        if session is not None:
            session.close()
        stop_process(router)

    # how long each loop ran on both sides: its start by a daemon not its owner, to its hand-over
    def held(name: str) -> dict[str, list[float]]:
        out: dict[str, list[float]] = {}
        for e in log_events(tmp_path / f"{name}.log"):
            loop = e.get("loop")
            if not cut < e["ts"] < killed or loop not in OWNER or OWNER[loop] == name:
                continue
            if e["event"] == "loop_started":
                out[loop] = [e["ts"], float("inf")]
            elif e["event"] == "loop_handed_over" and loop in out:
                out[loop][1] = e["ts"]
        return out

    # the other side runs a's loops; a, cut off, takes none of the others'
    theirs = {**held("b1"), **held("b2")}
    assert set(theirs) == {loop for loop in LOOPS if OWNER[loop] == "a"}, sorted(theirs)
    taken = held("a")
    assert taken == {}, sorted(taken)
    assert all(end < float("inf") for _, end in theirs.values()), theirs
    ended = max(end for _, end in theirs.values()) - healed
    both = {loop: round(end - start, 3) for loop, (start, end) in theirs.items()}
    assert ended <= LEASE_S + 2.0, (ended, both)
    # at the heal the owner of every loop held twice chose between the two states (which one
    # depends on how much of the cut each recovered from the plant's caches)
    rejoined = {
        e["loop"]: e["daemon"] for name in DAEMONS for e in _events(tmp_path, name, "loop_rejoined")
    }
    assert rejoined == {loop: OWNER[loop] for loop in theirs}, rejoined
    # no alarm lost, none raised twice under two ids; a re-send keeps its id and says the same
    for loop in (FAULTY_A, FAULTY_B):
        events = distinct_events([a for _, a in alarms if a["loop"] == loop])
        alarm_sequence_is_consistent(events)
        assert sum(e["kind"] == "raised" for e in events) == 1, (loop, events)
    sent = [a["event_id"] for _, a in alarms]
    report = {
        "lease_s": LEASE_S,
        "detected_s": {k: round(v, 3) for k, v in detected.items()},
        "held_twice_s": {"min": min(both.values()), "max": max(both.values())},
        "one_owner_after_heal_s": round(ended, 3),
        "alarm_messages": len(sent),
        "alarm_duplicates": len(sent) - len(set(sent)),
    }
    print(report)
    for name in DAEMONS:
        for e in log_events(tmp_path / f"{name}.log"):
            assert e["event"] not in ("callback_failed", "sample_callback_failed"), e
