"""Scale-out with real processes on loopback: a router, three daemons and the plant publisher with
60 loops. Every loop runs on exactly one daemon; a SIGKILLed daemon's loops move to the survivors
within the lease plus 1 s; restarted, it takes about a third back; a sample is processed twice
only at the take-over, the same way both times, and no alarm is raised twice.
"""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import msgpack
import pytest
import zenoh

from loopwatch import wire
from loopwatch.daemon.ownership import assign
from loopwatch.testing import StatsLog as Stats
from loopwatch.testing import client_config, free_port, holds, wait_for
from loopwatch.testing.events import alarm_sequence_is_consistent, distinct_events
from loopwatch.testing.processes import (
    client_daemon,
    log_events,
    plant_command,
    plant_registry,
    spawn_router,
    stop_process,
)
from loopwatch.testing.waits import WAIT

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

LEASE_S = 10.0  # zenoh's default transport/link/tx/lease
DAEMONS = ("d1", "d2", "d3")
LOOPS = [f"area{a}/m{i}" for a in range(1, 4) for i in range(20)]
FAULTY = ["area1/m0", "area2/m0", "area3/m0", "area1/m1", "area2/m1", "area3/m1"]
RATE, BATCH = 50, 5  # samples/s per loop, samples per message


def daemon(
    tmp_path: Path, name: str, port: int, registry: Path, mode: str = "w"
) -> subprocess.Popen:
    log = tmp_path / f"{name}.log"
    if mode == "a":  # a restart: keep the first life's log
        (tmp_path / f"{name}.1.log").write_bytes(log.read_bytes())
    return client_daemon(
        log, port, name, registry, tmp_path / f"state-{name}", "--flush-interval", "1"
    )


def test_three_daemons_share_the_loops_survive_a_sigkill_and_rebalance(tmp_path, monkeypatch):
    # five processes on two cores: a BLAS pool per daemon would make the 60 fits crawl
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "1")
    port = free_port()
    plant_args = plant_command(port, LOOPS, rate=RATE, batch=BATCH, seed=7)
    registry = tmp_path / "registry.yaml"
    registry.write_text(plant_registry(plant_args, training_samples=300, window=50))
    for loop in FAULTY:
        plant_args += ["--fault", f"{loop}@12s:poles"]
    router = spawn_router(port)
    procs: dict[str, subprocess.Popen] = {}
    plant = session = stats = alarms_sub = None
    alarms: list[dict] = []
    try:
        session = zenoh.open(client_config(port))
        stats = Stats(session)
        alarms_sub = session.declare_subscriber(
            wire.ALL_ALARMS, lambda s: alarms.append(msgpack.unpackb(s.payload.to_bytes()))
        )
        for name in DAEMONS:
            procs[name] = daemon(tmp_path, name, port, registry)
        for name in DAEMONS:
            wait_for(
                lambda: any(
                    e["event"] == "daemon_started" for e in log_events(tmp_path / f"{name}.log")
                ),
                timeout=30,
                what=f"{name} started",
            )
        plant = subprocess.Popen(
            plant_args,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=open(tmp_path / "plant.log", "w"),
        )

        # 1. every loop monitored, each by exactly one daemon: the one rendezvous hashing names
        wait_for(
            lambda: stats.monitoring(0) >= set(LOOPS), timeout=180, what="every loop monitoring"
        )
        steady = time.monotonic()
        holds(
            lambda: all(len(d) == 1 for d in stats.owners(steady).values()),
            2.0,
            "each loop's stats from one daemon",
            explain=lambda: stats.owners(steady),
        )
        owners = stats.owners(steady)
        assert set(owners) == set(LOOPS)
        assert all(len(d) == 1 for d in owners.values()), {
            k: v for k, v in owners.items() if len(v) > 1
        }
        expected = assign(LOOPS, DAEMONS)
        assert {loop: d.pop() for loop, d in owners.items()} == expected
        wait_for(
            lambda: {a["loop"] for a in alarms if a["kind"] == "raised"} >= set(FAULTY),
            timeout=30,
            what="the faulty loops' alarms",
        )

        # 2. SIGKILL the daemon with the faulty loop area1/m0: its loops go to the survivors
        victim = expected["area1/m0"]
        survivors = [d for d in DAEMONS if d != victim]
        moved = [loop for loop in LOOPS if expected[loop] == victim]
        procs[victim].send_signal(signal.SIGKILL)
        procs[victim].wait(timeout=5)
        killed = time.monotonic()

        def all_back():
            return set(LOOPS) <= {
                r[1] for r in stats.since(killed) if r[2] in survivors and r[4] != "training"
            }

        wait_for(
            all_back,
            timeout=LEASE_S + 1,
            interval=0.01,
            what="every loop's stats from the survivors",
        )
        takeover = (
            max(min(r[0] for r in stats.since(killed) if r[1] == loop) for loop in moved) - killed
        )
        assert takeover <= LEASE_S + 1
        after = assign(LOOPS, survivors)
        holds(
            lambda: all(
                d == {after[loop]} for loop, d in stats.owners(killed + takeover + 0.2).items()
            ),
            1.0,
            "each loop's stats from its survivor only",
            explain=lambda: stats.owners(killed + takeover + 0.2),
        )
        owners = stats.owners(killed + takeover + 0.2)
        assert {loop: d for loop, d in owners.items()} == {loop: {after[loop]} for loop in LOOPS}
        states = {r[1]: r[4] for r in stats.since(killed + takeover) if r[1] in FAULTY}
        assert all(states[loop] == "alarm" for loop in FAULTY), (
            f"an alarm was lost in the handover: {states}"
        )

        # 3. restart it: the loops that hash to it come back, about a third, with no double processing
        procs[victim] = daemon(tmp_path, victim, port, registry, mode="a")
        wait_for(
            lambda: any(
                e["event"] == "daemon_started" for e in log_events(tmp_path / f"{victim}.log")
            ),
            timeout=30,
            what=f"{victim} restarted",
        )
        restarted = time.monotonic()
        wait_for(
            lambda: {r[1] for r in stats.since(restarted) if r[2] == victim} >= set(moved),
            timeout=3 * WAIT,  # a handback of 20 loops: 30 s ran out twice in CI on two cores
            what=f"{victim}'s loops back on it",
        )
        # the last 0.8 s read below then come after the handback (its transient owners left out)
        time.sleep(1.0)
        back = {r[1] for r in stats.since(time.monotonic() - 0.8) if r[2] == victim}
        assert back == set(moved) and 0.2 < len(moved) / len(LOOPS) < 0.5, (
            len(moved),
            sorted(back),
        )
        final = stats.owners(time.monotonic() - 0.8)
        assert all(len(d) == 1 for d in final.values())
        time.sleep(0.5)  # the rebalanced run goes on a while, for the whole-run checks below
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

    # over the whole run: a sample in the stats twice only on the SIGKILLed daemon's loops (tested
    # by it after its last copy, then by its successor from the kept input), with the same
    # numbers both times; no alarm event raised twice
    for loop, by_t in stats.values().items():
        for t, rows in by_t.items():
            if len(rows) > 1:
                assert loop in moved and all(r == rows[0] for r in rows), (loop, t, rows)
    for loop in FAULTY:
        events = distinct_events([a for a in alarms if a["loop"] == loop])
        alarm_sequence_is_consistent(events)
        assert sum(e["kind"] == "raised" for e in events) == 1, (loop, events)
    report = {"takeover_s": round(takeover, 3), "moved": len(moved)}
    print(report)
    for name in DAEMONS:
        for e in log_events(tmp_path / f"{name}.log"):
            assert e["event"] not in (
                "loop_held_twice",
                "callback_failed",
                "sample_callback_failed",
            ), e
