"""Holes filled from the publishers' caches, in-process on loopback: a router session, a
publisher session and a daemon (a client of the router, plain subscribers, the defaults).

The publisher puts every message into a real zenoh advanced publisher's cache, one declared
``SESSION_LOCAL`` so that its puts reach no subscriber, and sends the same messages but a stretch
of them live with a plain publisher: the daemon's subscriber then sees a real hole in ``seq``
that only the cache can fill. A router restart (the cache's own publisher, its route broken for
real) is ``test_failover.py::test_a_router_restart_loses_no_sample``.
"""

from __future__ import annotations

import time

import pytest
import zenoh
import zenoh.ext as ze

from loopwatch import wire
from loopwatch.monitor.runner import LoopRunner
from loopwatch.spec.registry import parse_entry
from loopwatch.testing import (
    StatsLog,
    client_config,
    entry,
    fault_trace,
    loop_status,
    wait_for,
    wait_routed,
    write_registry,
)

pytestmark = pytest.mark.zenoh

LOOP = "area1/fic101"
TRAIN, WINDOW = 300, 100
N = 1000  # samples put, one a message with its seq, as clients/plant.py does
HOLE = range(600, 700)  # sent to the cache only


def message(tr, k: int) -> bytes:
    return wire.encode({"t": float(tr.t[k]), "u": float(tr.u[k]), "y": float(tr.y[k]), "seq": k})


class Plant:
    """A publisher session: every message into an advanced publisher's cache (``cache``
    messages), and live, but for the ones left out, with a plain publisher (BLOCK)."""

    def __init__(self, port: int, key: str, cache: int | None):
        self.session = zenoh.open(client_config(port))
        self.live = self.session.declare_publisher(
            key, congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.cache = (
            None
            if cache is None
            else ze.declare_advanced_publisher(
                self.session,
                key,
                allowed_destination=zenoh.Locality.SESSION_LOCAL,  # a cache, never sent
                cache=ze.CacheConfig(cache),
                sample_miss_detection=ze.MissDetectionConfig(),  # seq-numbered, as the plant's
            )
        )

    def put(self, tr, ks, left_out=()) -> None:
        """Messages ``ks`` into the cache, then live but ``left_out``: the cache holds what it
        will hold when the daemon asks."""
        if self.cache is not None:
            for k in ks:
                self.cache.put(message(tr, k))
        for k in ks:
            if k not in left_out:
                self.live.put(message(tr, k))

    def close(self) -> None:
        if self.cache is not None:
            self.cache.undeclare()
        self.live.undeclare()
        self.session.close()


@pytest.fixture
def setup(router, port, tmp_path, make_daemon, client_session):
    """``setup(cache=C, **daemon options)``: the daemon of LOOP, a plant whose cache keeps C
    messages (None: a plain publisher only), the test's stats log; closed at teardown."""
    made: list = []

    def start(cache: int | None = N, **kw):
        spec = entry(LOOP, train=TRAIN, window=WINDOW)
        registry = write_registry(tmp_path / "registry.yaml", spec)
        d = make_daemon(registry=registry, conf=client_config(port), **kw)
        test = client_session(port)
        stats = StatsLog(test)
        made.append(stats)
        plant = Plant(port, spec["samples"], cache)
        made.append(plant)
        wait_routed(test, spec["samples"])  # the daemon's subscriber, at the router
        wait_routed(plant.session, wire.stats_key(LOOP))  # the test's stats subscriber
        return d, test, stats, plant, spec

    yield start
    for m in reversed(made):
        if isinstance(m, StatsLog):
            m.sub.undeclare()
        else:
            m.close()


def monitoring(session: zenoh.Session, upto: float) -> bool:
    s = loop_status(session, LOOP) or {}
    return s.get("state") == "monitoring" and (s.get("t") or -1.0) >= upto


def expected(spec: dict, tr) -> dict[float, tuple]:
    """The stats of the whole stream, every message in order, from a runner of our own."""
    runner = LoopRunner(parse_entry(spec, "test"), "expected")
    rows: dict[float, tuple] = {}

    def keep(stats) -> None:
        fields = ("residual", "variance", "statistic", "mean_statistic", "state")
        rows[float(stats["t"])] = tuple(stats.get(f) for f in fields)

    for k in range(N):
        out = runner.feed(wire.decode_samples(message(tr, k)))
        if out.stats is not None:
            keep(out.stats)
        if out.fit:
            for s in runner.commission(runner.train()).backlog:
                keep(s)
    return rows


INGEST = pytest.mark.parametrize("ingest_workers", [0, 2], ids=["thread-per-loop", "two-workers"])


@INGEST
def test_a_hole_is_filled_from_the_cache_in_order_with_the_numbers_of_the_whole_stream(
    setup, ingest_workers
):
    d, test, stats, plant, spec = setup(ingest_workers=ingest_workers)
    tr = fault_trace(7, N)
    plant.put(tr, range(0, 400))
    wait_for(lambda: monitoring(test, float(tr.t[399])), 30, "the loop monitoring")
    plant.put(tr, range(400, N), left_out=HOLE)
    times = [float(t) for t in tr.t[:N]]
    wait_for(lambda: set(stats.times(LOOP)) >= set(times), 20, "the stats of every sample")
    got = stats.times(LOOP)
    assert got == times  # each once, and in the order of the stream: the hole before the rest
    want = expected(spec, tr)
    seen = stats.values()[LOOP]
    assert {t: rows[0] for t, rows in seen.items()} == want
    c = loop_status(test, LOOP)["counters"]
    assert (c["recovered"], c["lost"], c["rejected"], c["samples"]) == (len(HOLE), 0, {}, N)
    assert d.counters["recovered"] == len(HOLE)
    assert d.ingest.holes is not None and d.ingest.holes.active == 0


def test_a_hole_longer_than_the_cache_recovers_what_it_has_and_counts_the_rest_lost(setup):
    cache = 60  # messages: the newest 60, so seq 940..999 when the hole is asked for
    d, test, stats, plant, _ = setup(cache=cache)
    tr = fault_trace(8, N)
    plant.put(tr, range(0, 400))
    wait_for(lambda: monitoring(test, float(tr.t[399])), 30, "the loop monitoring")
    hole = range(400, 960)  # 560 samples, all but the last 20 older than the cache reaches
    plant.put(tr, range(400, 980), left_out=hole)
    started = time.monotonic()
    wait_for(lambda: max(stats.times(LOOP), default=0.0) >= float(tr.t[979]), 20, "the last stats")
    # the newest messages asked first, then the whole cache: answered at once on loopback
    assert time.monotonic() - started < 5.0
    c = loop_status(test, LOOP)["counters"]
    in_cache = [k for k in hole if k >= 980 - cache]
    assert (c["recovered"], c["lost"], c["rejected"]) == (
        len(in_cache),
        len(hole) - len(in_cache),
        {},
    )
    got = stats.times(LOOP)
    assert got == sorted(set(got))  # in order, each once
    assert set(got) >= {float(tr.t[k]) for k in in_cache}


def test_without_a_cache_a_hole_is_counted_lost_within_the_bound(setup):
    d, test, stats, plant, _ = setup(cache=None)
    tr = fault_trace(9, N)
    plant.put(tr, range(0, 400))
    wait_for(lambda: monitoring(test, float(tr.t[399])), 30, "the loop monitoring")
    started = time.monotonic()
    plant.put(tr, range(400, 500), left_out=range(420, 450))
    wait_for(lambda: max(stats.times(LOOP), default=0.0) >= float(tr.t[499]), 20, "the last stats")
    # three gets that no queryable answers, half a second apart: held about a second
    waited = time.monotonic() - started
    assert waited < d.ingest.holes.tries * (d.ingest.holes.timeout + d.ingest.holes.pause)
    c = loop_status(test, LOOP)["counters"]
    assert (c["recovered"], c["lost"], c["rejected"]) == (0, 30, {})
    assert stats.times(LOOP) == sorted(set(stats.times(LOOP)))


def test_recover_timeout_0_only_counts_the_hole(setup):
    d, test, stats, plant, _ = setup(recover_timeout=0)
    assert d.ingest.holes is None
    tr = fault_trace(10, N)
    plant.put(tr, range(0, 400))
    wait_for(lambda: monitoring(test, float(tr.t[399])), 30, "the loop monitoring")
    plant.put(tr, range(400, 500), left_out=range(420, 450))
    wait_for(lambda: max(stats.times(LOOP), default=0.0) >= float(tr.t[499]), 20, "the last stats")
    c = loop_status(test, LOOP)["counters"]
    assert (c["recovered"], c["lost"]) == (0, 30)
