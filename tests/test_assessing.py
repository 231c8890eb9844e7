"""The daemon's assessment worker: a process of its own, the same results as in-process, and
a fresh process after one died or failed."""

from __future__ import annotations

import json
import os
import threading

import numpy as np
import pytest

from loopwatch.daemon.assessing import Worker, WorkerFailed
from loopwatch.monitor.assessor import Assessor, compute
from loopwatch.sim.assess_cases import simulate_case
from loopwatch.spec import AssessSpec


def _snapshot(case: str, seed: int = 0):
    c = simulate_case(case, seed)
    a = Assessor(AssessSpec(enabled=True, horizon=1200, every=300), dead_time=2)
    a.extend(np.arange(len(c.u)) * c.sample_time, c.u, c.y)
    return a.snapshot()


def _same(a, b) -> bool:
    # NaN compares unequal to itself; the JSON text of two equal results is the same
    return json.dumps(a, sort_keys=True, default=repr) == json.dumps(
        b, sort_keys=True, default=repr
    )


@pytest.fixture
def worker():
    w = Worker(threading.Event(), timeout=60.0)
    yield w
    w.close()


def test_the_worker_gives_what_compute_gives_in_a_process_of_its_own(worker):
    snaps = [
        _snapshot("external_60"),
        _snapshot("stiction_S3_J1", 1),
        _snapshot("healthy_coloured"),
    ]
    got = [worker.compute(s) for s in snaps]
    assert worker.pid is not None and worker.pid != os.getpid()
    pid = worker.pid
    for s, g in zip(snaps, got):
        assert g is not None and _same(g, compute(s))
    assert got[0]["oscillation"]["detected"]  # a result with something in it
    worker.compute(snaps[0])
    assert worker.pid == pid  # one process, kept between refreshes


def test_a_dead_worker_is_replaced_and_a_failure_comes_back_with_its_reason(worker):
    snap = _snapshot("external_60")
    first = worker.compute(snap)
    proc = worker._proc
    proc.kill()
    proc.join(timeout=10)
    assert _same(worker.compute(snap), first) and worker.pid != proc.pid
    with pytest.raises(WorkerFailed, match="AttributeError"):
        worker.compute(None)  # type: ignore[arg-type]  # not a snapshot: compute raises there
    assert _same(worker.compute(snap), first)  # the same process goes on after an error


def test_a_stopping_daemon_is_not_held_up_by_a_refresh():
    stopping = threading.Event()
    w = Worker(stopping, timeout=60.0)
    try:
        w.compute(_snapshot("external_60"))  # started
        stopping.set()
        # a horizon long enough to take more than a slice of the wait
        c = simulate_case("external_60", 0)
        a = Assessor(AssessSpec(enabled=True, horizon=400_000, every=1), dead_time=2)
        for _ in range(400_000 // len(c.u) + 1):
            a.extend(np.arange(len(c.u)) * c.sample_time, c.u, c.y)
        big = a.snapshot()
        with pytest.raises(WorkerFailed, match="stopping"):
            w.compute(big)
        assert w.pid is None  # closed: the process went with the wait
    finally:
        w.close()
