"""``loopwatch serve``: the daemon, a thin Zenoh shell around one :class:`LoopRunner` per loop.

Threads and guarantees:

* Each loop has its own subscriber. By default zenoh-python runs each subscriber's callback on
  a thread of its own, so a loop whose callback is slow delays only that loop; that costs an OS
  thread and about 20 KB a loop. With ``ingest_workers`` W > 0, the callbacks only queue the
  payload, on zenoh's own thread, and W worker threads process the loops (each loop always on
  the same worker, in order): the choice for thousands of loops.
* Every callback catches and counts its own exceptions (zenoh would only log them), and the
  loop goes on with its next message.
* Durable state (trained baseline, alarm state, event counter) is written atomically when it
  changes, and every loop's history is flushed periodically and at shutdown. Each write is
  also published on ``loopwatch/state/<loop>`` for the other daemons.
* Several daemons share the loops: each loop is run by the live daemon that rendezvous hashing
  (:mod:`loopwatch.daemon.ownership`) names. A daemon takes a loop only when no live daemon holds it,
  from the newest copy of its state, so no loop runs on two daemons at once (see
  ``docs/guarantees.md`` for the bounds, and for the partition case where it can).
* SIGINT and SIGTERM stop the input first, then hand the loops over, flush, undeclare and close,
  well within 5 s.
"""

from __future__ import annotations

import collections
import functools
import hashlib
import json
import queue
import re
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import msgpack
import zenoh

from loopwatch import wire
from loopwatch.daemon.logs import EventLog
from loopwatch.daemon.ownership import Membership, check_shard, weight
from loopwatch.daemon.store import StateStore
from loopwatch.monitor.runner import LoopRunner, Output
from loopwatch.spec import LoopSpec
from loopwatch.spec.registry import (
    RegistryError,
    dump_entry,
    load_file,
    load_text,
    parse_entry,
    parse_text,
)

COMMANDS = ("retrain", "ack", "shelve", "unshelve")
BUFFER_LIMIT = 100_000   # messages a loop keeps while it waits to be handed over
QUEUE_LIMIT = 10_000     # messages queued for one ingest worker


def default_daemon_id() -> str:
    return re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname()) or "loopwatch"


# every put of the daemon: BLOCK (nothing computed is silently lost), and REMOTE (nothing in the
# daemon's own session subscribes to its outputs)
_BLOCK, _REMOTE = zenoh.CongestionControl.BLOCK, zenoh.Locality.REMOTE

_SINGLE = wire.SINGLE
_T, _U, _Y = wire.SINGLE_HEADS


def _drop(payload: bytes) -> None:
    """The handler of a loop handed over: its next owner has these messages."""


class _Inlet:
    """A loop's input. It forwards each payload to the loop's handler once one is attached, and
    keeps the payloads until then: a daemon that waits for a loop to be handed over subscribes
    first, so that it has every message the old owner did not process."""

    __slots__ = ("handle", "buffer", "lock", "subscriber", "overflow")

    def __init__(self):
        self.handle = None
        self.buffer: list[bytes] | None = []
        self.lock = threading.Lock()
        self.subscriber = None
        self.overflow = 0

    def deliver(self, payload: bytes) -> None:
        handle = self.handle
        if handle is None:
            with self.lock:
                handle = self.handle
                if handle is None:
                    if len(self.buffer) < BUFFER_LIMIT:
                        self.buffer.append(payload)
                    else:
                        self.overflow += 1
                    return
        handle(payload)

    def attach(self, handle, replay) -> None:
        """Replay what was kept (``replay`` per payload), then forward to ``handle``; under the
        lock, so that a message arriving meanwhile waits and comes after the kept ones."""
        with self.lock:
            for payload in self.buffer:
                replay(payload)
            self.buffer = None   # never used again: the handle is set from now on
            self.handle = handle

    def detach(self) -> None:
        self.handle = _drop


class _Forward:
    """A subscriber's callback in worker mode: the payload goes to the loop's worker queue (a
    slotted object, not a closure: a daemon holds one per loop)."""

    __slots__ = ("taking", "put", "deliver")

    def __init__(self, taking: list, put, deliver):
        self.taking, self.put, self.deliver = taking, put, deliver

    def __call__(self, sample: zenoh.Sample) -> None:
        if self.taking[0]:
            self.put((self.deliver, sample.payload.to_bytes()))


class _Loop:
    """A runner and its Zenoh entities."""

    __slots__ = ("runner", "source", "inlet", "stats_pub", "alarms_pub", "health_pub", "liveliness",
                 "health_last", "flushed", "generation", "seq")

    def __init__(self, runner: LoopRunner, source: str, inlet: _Inlet, generation: int):
        self.runner = runner
        self.source = source
        self.inlet = inlet
        self.stats_pub = self.alarms_pub = self.health_pub = self.liveliness = None
        self.health_last: dict[tuple, tuple[float, int]] | None = None   # made when first needed
        self.flushed = -1
        self.generation = generation
        self.seq = 0


class _KeyPut:
    """A publisher that is not declared: ``session.put`` on its key. Declared publishers cost
    zenoh about 2.4 KB each (measured), which thousands of loops feel; a put costs a little more."""

    __slots__ = ("session", "key")

    def __init__(self, session: zenoh.Session, key: str):
        self.session, self.key = session, key

    def put(self, payload: bytes) -> None:
        # REMOTE: nothing in the daemon's own session subscribes to its outputs, and a session.put
        # that may also deliver locally matches the key against every local subscriber (one per
        # loop): measured at about 0.2 ms a put with 2,000 loops, against 0.01 ms
        self.session.put(self.key, payload, congestion_control=_BLOCK, allowed_destination=_REMOTE)

    def undeclare(self) -> None:
        pass


def _version(state: dict | None) -> tuple[int, int]:
    """The (generation, seq) of a saved or replicated state; (-1, -1) for none, (0, 0) for one
    saved before states were replicated."""
    if state is None:
        return (-1, -1)
    meta = state.get("ownership") or {}
    return (int(meta.get("generation", 0)), int(meta.get("seq", 0)))


class Daemon:
    """The monitoring daemon.

    Parameters
    ----------
    conf
        The Zenoh configuration of its session.
    registry
        The registry file (watched), or None for Zenoh registrations only.
    state_dir
        Where trained baselines and Zenoh registrations persist.
    shard
        A key expression over loop ids (``area1/**``): this daemon runs only loops that match
        it, and the loops that match it run only on daemons of that shard while one is live.
    settle
        Seconds a starting daemon waits, with its token declared, before it takes loops that
        nobody holds: the time for the other daemons to see it (and it them).
    ingest_workers
        0: a callback thread per loop; W > 0: W worker threads for all loops.
    """

    def __init__(self, conf: zenoh.Config, *, registry: Path | None, state_dir: Path, daemon_id: str,
                 log: EventLog | None = None, watch_interval: float = 1.0, flush_interval: float = 5.0,
                 max_message_bytes: int = 4 << 20, health_interval: float = 1.0, shard: str | None = None,
                 settle: float = 0.5, ingest_workers: int = 0):
        self.conf = conf
        self.registry_path = Path(registry) if registry else None
        self.store = StateStore(state_dir)
        self.daemon_id = daemon_id
        self.log = log or EventLog(daemon_id)
        self.watch_interval = watch_interval
        self.flush_interval = flush_interval
        self.max_message_bytes = max_message_bytes
        self.health_interval = health_interval
        self.shard = check_shard(shard) if shard else None
        self.settle = settle
        self.loops: dict[str, _Loop] = {}              # the loops this daemon runs
        self.applied: dict[str, tuple[LoopSpec, str]] = {}   # every registered loop: spec, source
        self.waiting: dict[str, _Inlet] = {}           # ours, still held by another daemon
        self.replicas: dict[str, tuple[dict, bytes]] = {}   # other daemons' latest copies: meta, state
        self.members = Membership(daemon_id, self.shard)
        self.file_entries: dict[str, LoopSpec] = {}
        self.zenoh_entries: dict[str, LoopSpec] = {}
        self.registry_error: str | None = None
        self.counters = {"callback_errors": 0, "registrations": 0, "registrations_rejected": 0,
                         "taken_over": 0, "handed_over": 0, "conflicts": 0}
        self._lock = threading.RLock()   # loops, waiting, replicas, members and the registries
        self._stop = threading.Event()
        self._claims_open = False
        self._input = [True]   # False once stopping: the subscribers' callbacks drop what comes
        self._states_in: collections.deque = collections.deque()   # other daemons' copies, to apply
        self._wake = threading.Event()
        self._due: float | None = None   # when every loop's ownership is to be looked at again
        self._fits = ThreadPoolExecutor(max_workers=1, thread_name_prefix="loopwatch-fit")
        self._threads: list[threading.Thread] = []
        # bounded: when the workers fall behind, zenoh's thread waits, and with BLOCK the
        # publishers do, instead of the queue growing without limit
        self._queues = [queue.Queue(maxsize=QUEUE_LIMIT) for _ in range(ingest_workers)]
        self._registry_digest: str | None = None
        # group commit of Zenoh registrations: the writer thread saves, then announces
        self._commit = threading.Condition()
        self._commit_dirty = False
        self._commit_events: list[tuple[str, str]] = []
        self._dumps: dict[str, tuple[LoopSpec, dict]] = {}
        self._registry_stat = None
        self.session: zenoh.Session | None = None
        self._entities: list = []
        self._token = None
        self.started = time.time()

    # -- lifecycle ------------------------------------------------------------------------------

    def start(self) -> None:
        """Open the session, learn the other daemons and the replicated states, apply the registry,
        declare the token, settle, then take this daemon's loops. A bad registry file raises
        RegistryError before anything is declared."""
        if self.registry_path is not None:
            self.file_entries = load_file(self.registry_path)
            self._registry_digest = self._digest(self.registry_path.read_bytes())
            self._registry_stat = self._stat()
        for loop, entry in self.store.load_registry().items():
            try:
                self.zenoh_entries[loop] = LoopSpec.model_validate(entry)
            except Exception as exc:   # a persisted entry that no longer validates is reported, not fatal
                self.log.error("persisted_registration_invalid", loop=loop, reason=str(exc))
        self.session = zenoh.open(self.conf)
        s = self.session
        for i, q in enumerate(self._queues):
            self._thread(self._ingest_worker, f"loopwatch-ingest-{i}", q)
        self._entities = [
            s.declare_queryable(f"{wire.daemon_key(self.daemon_id)}/status", self._guard(self._on_daemon_query)),
            s.declare_queryable(wire.ALL_STATE, self._guard(self._on_state_query)),
            # the other daemons' states only: our own would cost a thread hand-off each
            s.declare_subscriber(wire.ALL_STATE, self._guard(self._on_state), allowed_origin=_REMOTE),
            s.liveliness().declare_subscriber(wire.ALL_DAEMONS, self._guard(self._on_daemon_token), history=True),
            s.declare_subscriber(wire.ALL_REGISTRY, self._guard(self._on_registration)),
            s.declare_queryable(wire.ALL_REGISTRY, self._guard(self._on_registry_query)),
            s.declare_queryable(wire.ALL_STATUS, self._guard(self._on_status_query)),
            s.declare_queryable(wire.ALL_COMMANDS, self._guard(self._on_command)),
        ]
        self._thread(self._membership, "loopwatch-members")
        self._learn_states()
        self._learn_registrations()
        deadline = time.monotonic() + max(1.0, self.settle)
        while self.members.pending and time.monotonic() < deadline:   # the others' shards
            time.sleep(0.01)
        with self._lock:
            # claims are closed: this only subscribes, for the loops that are ours but held by
            # another daemon, before that daemon can see us and hand them over
            for loop, spec in self.file_entries.items():
                self._apply(loop, spec, "file")
            for loop, spec in self.zenoh_entries.items():
                if loop in self.file_entries:
                    self.log.warning("registration_shadowed", loop=loop,
                                     reason="the registry file defines this loop; its entry wins")
                    continue
                self._apply(loop, spec, "zenoh")
        self._token = s.liveliness().declare_token(wire.daemon_key(self.daemon_id))
        self._stop.wait(self.settle)
        with self._lock:
            self._claims_open = True
            self._reconcile_all()
        for target, name in ((self._watch, "loopwatch-watch"), (self._flusher, "loopwatch-flush"),
                             (self._registry_writer, "loopwatch-registry")):
            self._thread(target, name)
        self.log.info("daemon_started", loops=len(self.loops), registered=len(self.applied),
                      daemons=sorted(self.members.shards), shard=self.shard, registry=str(self.registry_path),
                      state_dir=str(self.store.root))

    def _thread(self, target, name: str, *args) -> None:
        th = threading.Thread(target=target, name=name, args=args, daemon=True)
        th.start()
        self._threads.append(th)

    def stop(self) -> None:
        """Stop input, finish fits, hand the loops over (their final states published), flush,
        undeclare everything and close the session."""
        if self._stop.is_set():
            return
        self._stop.set()
        with self._lock:
            loops = list(self.loops.values())
            self.waiting.clear()
        # input stops here; the loops' subscribers go with the session at the end (closing it
        # takes 0.04 s with 10,000 of them, undeclaring them one by one 2.6 s)
        self._input[0] = False
        for q in self._queues:
            q.put(None)   # the workers finish what is queued, then stop
        for th in self._threads:
            if th.name.startswith("loopwatch-ingest"):
                th.join(timeout=2.0)
        self._fits.shutdown(wait=True, cancel_futures=True)
        with self._lock:
            # released, not cleared: the alarm state goes on with the loop's next owner; one
            # sync for all, so that thousands of loops stop well within 5 s
            try:
                self.store.save_loops(self._states(loops, final=True))
            except Exception as exc:
                self.log.error("state_write_failed", reason=f"{type(exc).__name__}: {exc}")
        for h in loops:
            for ent in (h.stats_pub, h.alarms_pub, h.health_pub):
                self._undeclare(ent)
        self._undeclare(self._token)   # after the final states, which the next owners start from
        for ent in reversed(self._entities):
            self._undeclare(ent)
        with self._commit:
            self._commit.notify_all()
        for th in self._threads:
            th.join(timeout=2.0)
        if self.session is not None:
            self.session.close()
        self.log.info("daemon_stopped", loops=len(loops))

    def _undeclare(self, entity) -> None:
        if entity is None:
            return
        try:
            entity.undeclare()
        except Exception as exc:  # shutting down: note it and go on with the rest
            self.log.warning("undeclare_failed", reason=str(exc))

    def _guard(self, fn):
        """Wrap a callback: its exceptions are counted and logged, never lost in zenoh's logger."""
        def callback(arg):
            try:
                fn(arg)
            except Exception as exc:
                self.counters["callback_errors"] += 1
                self.log.error("callback_failed", callback=fn.__name__, reason=f"{type(exc).__name__}: {exc}")
        return callback

    # -- loops ----------------------------------------------------------------------------------

    def _apply(self, loop: str, spec: LoopSpec | None, source: str, *, announce: bool = True) -> str:
        """Register, replace or (spec None) remove a loop; returns what happened, and publishes
        it on the loop's events unless ``announce`` is False (the caller announces it later).
        Only the loop's owner announces, so that n daemons do not say it n times."""
        with self._lock:
            old = self.applied.get(loop)
            h = self.loops.get(loop)
            if spec is None:
                if old is None:
                    return "absent"
                del self.applied[loop]
                if h is not None:
                    self._retire(h)
                    del self.loops[loop]
                inlet = self.waiting.pop(loop, None)
                if inlet is not None:
                    self._undeclare(inlet.subscriber)
                self.replicas.pop(loop, None)
                self.store.delete_loop(loop)
                if announce and self.members.mine(loop):
                    self._event(loop, "unregistered")
                return "unregistered"
            if old is not None and old[0] == spec:
                self.applied[loop] = (spec, source)
                if h is not None:
                    h.source = source
                return "unchanged"
            self.applied[loop] = (spec, source)
            what = "replaced" if old is not None else "registered"
            if h is not None:
                self._retire(h)
                del self.loops[loop]
                self._announce_claim(self._start(loop, h.runner.to_state(), h.generation, _Inlet()))
            else:
                self._reconcile(loop)
            if announce and self.members.mine(loop):
                self._event(loop, what)
            self.log.info(f"loop_{what}", loop=loop, source=source, samples=spec.samples)
            return what

    def _holder(self, loop: str) -> str | None:
        """Another live daemon that holds the loop, as its latest copy says."""
        rep = self.replicas.get(loop)
        if rep is None:
            return None
        meta = rep[0]
        d = meta.get("daemon")
        return d if meta.get("held") and d != self.daemon_id and d in self.members.present else None

    def _reconcile(self, loop: str) -> None:
        """Run, hand over, wait for or take the loop, as ownership says now."""
        mine = loop in self.applied and self.members.mine(loop) and not self._stop.is_set()
        h = self.loops.get(loop)
        if h is not None:
            if not mine:
                self._release(h)
            return
        if not mine:
            inlet = self.waiting.pop(loop, None)
            if inlet is not None:
                self._undeclare(inlet.subscriber)
            return
        if self._holder(loop) is not None:
            if loop not in self.waiting:
                inlet = _Inlet()
                self._subscribe(loop, self.applied[loop][0], inlet)
                self.waiting[loop] = inlet
            return
        if self._claims_open:
            self._claim(loop)

    def _reconcile_all(self) -> None:
        for loop in list(self.applied):
            try:
                self._reconcile(loop)
            except Exception as exc:   # one loop's trouble (a bad state file, say) is its own
                self.counters["callback_errors"] += 1
                self.log.error("reconcile_failed", loop=loop, reason=f"{type(exc).__name__}: {exc}")

    def _claim(self, loop: str) -> None:
        """Take the loop, from the newest of the state on disk and the replicated copy."""
        try:
            disk = self.store.load_loop(loop)
        except ValueError as exc:
            self.log.error("state_unreadable", loop=loop, reason=str(exc))
            disk = None
        rep = self.replicas.pop(loop, None)
        copy = msgpack.unpackb(rep[1], raw=False, strict_map_key=False) if rep is not None and rep[1] else None
        replicated = copy is not None and _version(copy) > _version(disk)
        saved = copy if replicated else disk
        inlet = self.waiting.pop(loop, None) or _Inlet()
        h = self._start(loop, saved, _version(saved)[0] + 1, inlet,
                        resumed=replicated and rep[0]["held"])   # its holder died: no final state
        if saved is not None and not replicated:
            h.flushed = h.runner.counters["samples"]   # the file says it already
        if replicated:
            self.counters["taken_over"] += 1
            self.log.info("loop_taken_over", loop=loop, previous=rep[0].get("daemon"),
                          released=not rep[0].get("held"), generation=h.generation)
        self._announce_claim(h)   # held by this daemon, from this generation on

    def _start(self, loop: str, saved: dict | None, generation: int, inlet: _Inlet, *,
               resumed: bool = False) -> _Loop:
        spec, source = self.applied[loop]
        runner = LoopRunner(spec, self.daemon_id, saved)
        if resumed:
            runner.resumed()
        h = _Loop(runner, source, inlet, generation)
        h.stats_pub = self._publisher(wire.stats_key(loop))
        if inlet.subscriber is None:
            self._subscribe(loop, spec, inlet)
        if spec.quality.liveliness:
            h.liveliness = self.session.liveliness().declare_subscriber(
                spec.quality.liveliness, self._guard(self._liveliness_callback(h)), history=True)
        self.loops[loop] = h
        self.log.info("loop_started", loop=loop, state=runner.state, generation=generation)
        if runner.outbox:
            # alarm events persisted but perhaps not published before a crash: again, same ids
            self._send_alarms(h, list(runner.outbox))
        inlet.attach(functools.partial(self._on_payload, h), self._replay_handler(h))
        if inlet.overflow:   # counted, not silent: the wait outlasted the buffer
            runner.reject("handover_buffer_full", inlet.overflow)
            self.log.warning("handover_buffer_full", loop=loop, dropped=inlet.overflow, kept=BUFFER_LIMIT)
        if runner.state == "fitting":   # restored mid-commissioning with complete training data
            self._fits.submit(self._fit, h)
        return h

    def _subscribe(self, loop: str, spec: LoopSpec, inlet: _Inlet) -> None:
        deliver = inlet.deliver
        taking = self._input
        if self._queues:
            # each loop always on the same worker, so that its messages stay in order
            put = self._queues[weight(loop, "ingest") % len(self._queues)].put
            callback = zenoh.handlers.Callback(_Forward(taking, put, deliver), indirect=False)
        else:
            # zenoh-python runs this on a Python thread of the subscriber's own. That costs about
            # 1 ms to declare and a thread per loop, but the alternative (the callback on
            # zenoh's receive thread, indirect=False) caps a session at about 100k messages/s
            # here, against about 500k: measured in benchmarks/README.md.
            def callback(sample: zenoh.Sample) -> None:
                if taking[0]:
                    handle = inlet.handle   # attached: straight to the handler, a call less
                    (deliver if handle is None else handle)(sample.payload.to_bytes())
        inlet.subscriber = self.session.declare_subscriber(spec.samples, callback)

    def _ingest_worker(self, q: queue.Queue) -> None:
        get = q.get
        while True:
            item = get()
            if item is None:
                return
            item[0](item[1])   # the handler catches and counts its own exceptions

    def _release(self, h: _Loop) -> None:
        """Hand the loop over: stop its input, publish its final state, and let it go."""
        loop = h.runner.loop
        h.inlet.detach()
        self._undeclare(h.inlet.subscriber)
        self._undeclare(h.liveliness)
        h.liveliness = None
        del self.loops[loop]
        self._save(h, h.runner.release(), held=False)
        for ent in (h.stats_pub, h.alarms_pub, h.health_pub):
            self._undeclare(ent)
        self.counters["handed_over"] += 1
        self.log.info("loop_handed_over", loop=loop, to=self.members.owner(loop), generation=h.generation)

    def _publisher(self, key: str):
        # BLOCK, not zenoh's default DROP: nothing the daemon computed is silently lost. A
        # subscriber that cannot keep up slows the loops it subscribes to instead.
        if self._queues:   # thousands of loops: spare zenoh's state of a declared publisher each
            return _KeyPut(self.session, key)
        return self.session.declare_publisher(key, congestion_control=_BLOCK, allowed_destination=_REMOTE)

    def _liveliness_callback(self, h: _Loop):
        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._publish(h, h.runner.publisher_gone())
        on_token.__name__ = "liveliness"
        return on_token

    def _retire(self, h: _Loop) -> None:
        """The loop is unregistered or replaced here: stop it and clear what is active."""
        h.inlet.detach()
        self._undeclare(h.inlet.subscriber)
        self._undeclare(h.liveliness)
        h.liveliness = None
        self._publish(h, h.runner.close())
        for ent in (h.stats_pub, h.alarms_pub, h.health_pub):
            self._undeclare(ent)

    def _on_payload(self, h: _Loop, payload: bytes) -> None:
        """One message's payload for loop ``h``: the daemon's hot path. Bound per loop with a
        partial (a closure with its cells costs a daemon of 10,000 loops about 5 MB more)."""
        try:
            if len(payload) > self.max_message_bytes:
                self._bad_input(h, "too_large", f"{len(payload)} bytes, limit {self.max_message_bytes}")
                return
            # The hot path: {"t": float, "u": float, "y": float} as msgpack writes it, 34 bytes
            # read with one struct call (msgpack and the checks of its dict cost twice as much).
            # Anything else (other key orders too), or anything the runner does not take as it
            # is, goes the general way.
            if len(payload) == 34:
                h1, t, h2, u, h3, y = _SINGLE.unpack(payload)
                if h1 == _T and h2 == _U and h3 == _Y and (t + u + y) * 0.0 == 0.0:
                    out = h.runner.fast_single(t, u, y)
                    if out.__class__ is bytes:
                        h.stats_pub.put(out)
                        return
                    if out is not None:
                        self._publish(h, out)
                        return
            try:
                block = wire.decode_samples(payload)
            except wire.WireError as exc:
                self._bad_input(h, exc.reason, exc.detail)
                return
            out = h.runner.feed(block)
            if out.alarms or out.events or out.health or out.fit or out.persist:
                self._publish(h, out)
            elif out.stats is not None:
                h.stats_pub.put(wire.encode(out.stats))
        except Exception as exc:
            self.counters["callback_errors"] += 1
            self.log.error("sample_callback_failed", loop=h.runner.loop, reason=f"{type(exc).__name__}: {exc}")

    def _replay_handler(self, h: _Loop):
        """The handler of the messages kept while the loop was held elsewhere: the samples the
        previous owner already processed (up to the last time in its final state) are skipped."""
        runner = h.runner

        def replay(payload: bytes) -> None:
            try:
                block = wire.decode_samples(payload)
            except wire.WireError as exc:
                self._bad_input(h, exc.reason, exc.detail)
                return
            gate = runner.gate
            done = max((t for t in [gate.last_t, *(x[0] for x in gate.heap)] if t is not None), default=None)
            block = block.after(done)
            if block is not None:
                self._publish(h, runner.feed(block))
        return replay

    def _bad_input(self, h: _Loop, reason: str, detail: str) -> None:
        h.runner.reject(reason)
        self._health(h, {"loop": h.runner.loop, "daemon": self.daemon_id, "event": "rejected", "reason": reason,
                         "t": None, "detail": detail})

    def _publish(self, h: _Loop, out: Output, *, stats: bool = True) -> None:
        loop = h.runner.loop
        if out.persist or out.alarms:
            # alarm events are in the runner's outbox: persisted before they go out, so that a
            # crash in between re-publishes them (same event_id) instead of losing them
            self._save(h)
        # events first: a consumer hears "trained" before the alarms of the backlog it enables
        for event in out.events:
            self._event(loop, event["event"], event.get("reason"))
        if stats and out.stats is not None:
            h.stats_pub.put(wire.encode(out.stats))
        for backlog in out.backlog:
            h.stats_pub.put(wire.encode(backlog))
        for health in out.health:
            self._health(h, health)
        self._send_alarms(h, out.alarms)
        if out.fit and not self._stop.is_set():
            self._fits.submit(self._fit, h)

    def _send_alarms(self, h: _Loop, alarms: list[dict]) -> None:
        if alarms and h.alarms_pub is None:
            h.alarms_pub = self._publisher(wire.alarms_key(h.runner.loop))   # rare: declared on first use
        for alarm in alarms:
            h.alarms_pub.put(wire.encode(alarm))
            self.log.info(f"alarm_{alarm['kind']}", loop=h.runner.loop, test=alarm["test"],
                          event_id=alarm["event_id"], t=alarm["t"], statistic=alarm["statistic"])
        if alarms:
            h.runner.published([a["event_id"] for a in alarms])
            # the emptied outbox goes to disk and to the other daemons at once: a daemon that
            # takes the loop over must not publish these again
            self._save(h)

    def _health(self, h: _Loop, message: dict) -> None:
        """Publish a health message, at most once a second per kind for each loop, so that a
        broken publisher cannot flood the key; the counts are in the status all the same."""
        now = time.monotonic()
        kind = (message["event"], message.get("reason"))
        if h.health_last is None:
            h.health_last = {}
        last, suppressed = h.health_last.get(kind, (-1e9, 0))
        if now - last < self.health_interval:
            h.health_last[kind] = (last, suppressed + 1)
            return
        h.health_last[kind] = (now, 0)
        if h.health_pub is None:
            h.health_pub = self._publisher(wire.health_key(h.runner.loop))   # rare: declared on first use
        h.health_pub.put(wire.encode({**message, "suppressed": suppressed}))
        level = "warning" if kind[0] in ("rejected", "stale", "frozen", "sample_loss", "gap") else "info"
        getattr(self.log, level)(f"quality_{kind[0]}", loop=h.runner.loop, reason=kind[1], t=message.get("t"),
                                 detail=message.get("detail"), suppressed=suppressed)

    def _fit(self, h: _Loop) -> None:
        try:
            started = time.perf_counter()
            trained = h.runner.train()
            # published under the runner's lock, so that the backlog's stats precede those of
            # samples that arrive meanwhile
            with h.runner.lock:
                self._publish(h, h.runner.commission(trained))
            self.log.info("loop_fitted", loop=h.runner.loop, state=h.runner.state, reason=h.runner.reason,
                          seconds=round(time.perf_counter() - started, 3))
        except Exception as exc:
            self.counters["callback_errors"] += 1
            self.log.error("fit_failed", loop=h.runner.loop, reason=f"{type(exc).__name__}: {exc}")

    def _save(self, h: _Loop, state: dict | None = None, *, held: bool = True) -> None:
        """Write the loop's state to disk (fsynced) and publish it for the other daemons."""
        try:
            data = self._replicate(h, state, held=held)
            self.store.save_loop(h.runner.loop, data)
        except Exception as exc:
            self.log.error("state_write_failed", loop=h.runner.loop, reason=f"{type(exc).__name__}: {exc}")

    def _replicate(self, h: _Loop, state: dict | None = None, *, held: bool = True) -> bytes:
        """Publish the loop's state on ``loopwatch/state/<loop>``; returns its bytes."""
        state = state if state is not None else h.runner.to_state()
        meta, data = self._stamped(h, state, held)
        h.flushed = state["counters"]["samples"]
        self._put_state(meta, data)
        return data

    def _stamped(self, h: _Loop, state: dict, held: bool) -> tuple[dict, bytes]:
        """The next metadata of the loop's copies, and the state's bytes carrying it."""
        meta = self._next_meta(h, held)
        state["ownership"] = meta
        return meta, msgpack.packb(state, use_bin_type=True)

    def _put_state(self, meta: dict, data: bytes) -> None:
        self.session.put(wire.state_key(meta["loop"]), data, attachment=msgpack.packb(meta),
                         congestion_control=_BLOCK, allowed_destination=_REMOTE)

    def _next_meta(self, h: _Loop, held: bool) -> dict:
        h.seq += 1
        return {"loop": h.runner.loop, "daemon": self.daemon_id, "generation": h.generation, "seq": h.seq,
                "held": held}

    def _announce_claim(self, h: _Loop) -> None:
        """Tell the others that this daemon holds the loop now: the metadata alone (their copy of
        the state is the one we started from, or older; the next flush brings it up to date)."""
        self._put_state(self._next_meta(h, True), b"")

    def _event(self, loop: str, event: str, reason: str | None = None) -> None:
        self.session.put(wire.events_key(loop), wire.encode(
            {"loop": loop, "daemon": self.daemon_id, "event": event, "reason": reason}),
            congestion_control=_BLOCK, allowed_destination=_REMOTE)

    # -- registry over Zenoh ------------------------------------------------------------------------

    def _on_registration(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            loop = wire.loop_of(key, "registry")
        except ValueError as exc:
            self.log.warning("registration_rejected", key=key, reason=str(exc))
            return
        self.counters["registrations"] += 1
        with self._lock:
            if loop in self.file_entries:
                return self._reject(loop, f"loop {loop!r} is defined in the registry file "
                                          f"{self.registry_path}; edit the file instead")
            if sample.kind == zenoh.SampleKind.DELETE:
                if loop not in self.zenoh_entries:
                    return self._reject(loop, f"loop {loop!r} is not registered")
                del self.zenoh_entries[loop]
                what = self._apply(loop, None, "zenoh", announce=False)
            else:
                try:
                    spec = parse_text(sample.payload.to_string(), f"registration on {key}", loop_id=loop)
                except (RegistryError, UnicodeDecodeError) as exc:
                    return self._reject(loop, str(exc))
                self.zenoh_entries[loop] = spec
                what = self._apply(loop, spec, "zenoh", announce=False)
            self._persist_registrations(loop, what)

    def _reject(self, loop: str, reason: str) -> None:
        self.counters["registrations_rejected"] += 1
        self.log.warning("registration_rejected", loop=loop, reason=reason)
        if self.members.mine(loop):   # every daemon hears the registration; the owner answers
            self._event(loop, "rejected", reason)

    def _persist_registrations(self, loop: str | None = None, outcome: str | None = None) -> None:
        """Ask the registry writer to save the Zenoh registrations; ``outcome`` is announced on the
        loop's events once they are on disk (group commit: one write for a burst of them)."""
        with self._commit:
            self._commit_dirty = True
            if loop is not None:
                self._commit_events.append((loop, outcome))
            self._commit.notify()

    def _registry_writer(self) -> None:
        while True:
            with self._commit:
                while not self._commit_dirty and not self._stop.is_set():
                    self._commit.wait(0.5)
                if not self._commit_dirty:
                    return
            # registrations come in bursts: gather what arrives in the next moment into one write
            self._stop.wait(0.05)
            with self._commit:
                self._commit_dirty = False
                events, self._commit_events = self._commit_events, []
            # the daemon's lock is taken after the commit lock is released: registrations take
            # them in the other order
            with self._lock:
                # dumps are cached per entry object: a burst of registrations dumps each entry once
                cached = self._dumps
                self._dumps = {k: cached[k] if k in cached and cached[k][0] is v else (v, v.model_dump(mode="json"))
                               for k, v in self.zenoh_entries.items()}
                snapshot = {k: dump for k, (_, dump) in self._dumps.items()}
            try:
                self.store.save_registry(snapshot)
            except Exception as exc:
                self.log.error("registry_write_failed", reason=f"{type(exc).__name__}: {exc}")
                for loop, _ in events:
                    self._event(loop, "rejected", f"daemon {self.daemon_id} could not persist the registration: {exc}")
                continue
            for loop, outcome in events:
                if self.members.mine(loop):
                    self._event(loop, outcome)

    def _on_registry_query(self, query: zenoh.Query) -> None:
        """Each loop's entry from its owner; with ``?zenoh``, every Zenoh registration this daemon
        has (a starting daemon asks the others so)."""
        selector = query.key_expr
        every = query.parameters is not None and "zenoh" in dict(query.parameters)
        with self._lock:
            if every:
                items = [(loop, "zenoh", spec) for loop, spec in self.zenoh_entries.items()]
            else:
                items = [(loop, source, spec) for loop, (spec, source) in self.applied.items()
                         if self.members.mine(loop)]
        for loop, source, spec in items:
            key = wire.registry_key(loop)
            if selector.intersects(zenoh.KeyExpr(key)):
                query.reply(key, json.dumps({**dump_entry(spec), "source": source}))

    # -- status and commands ------------------------------------------------------------------------

    def _on_status_query(self, query: zenoh.Query) -> None:
        selector = query.key_expr
        with self._lock:
            handles = [h for loop, h in self.loops.items()
                       if selector.intersects(zenoh.KeyExpr(wire.status_key(loop)))]
        statuses = [h.runner.status() for h in handles]
        # the "bad actors" view: the loops furthest outside their band first
        statuses.sort(key=lambda s: -s["severity"] if s["severity"] is not None else float("inf"))
        for rank, status in enumerate(statuses, start=1):
            status["rank"] = rank
            query.reply(wire.status_key(status["loop"]), wire.encode(status))

    def _on_command(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        loop, _, command = key[len(f"{wire.PREFIX}/command/"):].rpartition("/")
        if command not in COMMANDS:
            query.reply_err(f"unknown command {command!r} in {key!r}: use one of {', '.join(COMMANDS)}")
            return
        with self._lock:
            h = self.loops.get(loop)
            elsewhere = h is None and loop in self.applied
        if elsewhere:
            return   # the daemon that runs it answers
        if h is None:
            query.reply_err(f"loop {loop!r} is not registered on daemon {self.daemon_id!r}")
            return
        params = dict(query.parameters) if query.parameters else {}
        try:
            with h.runner.lock:
                out, reply = h.runner.command(command, params)
                self._publish(h, out)
        except ValueError as exc:
            query.reply_err(f"{command} on {loop!r}: {exc}")
            return
        self.log.info(f"loop_{command}", loop=loop, params=params)
        query.reply(key, wire.encode({"loop": loop, "command": command, "daemon": self.daemon_id, **reply}))

    def _on_daemon_query(self, query: zenoh.Query) -> None:
        with self._lock:
            states: dict[str, int] = {}
            samples = tested = 0
            for h in self.loops.values():
                states[h.runner.state] = states.get(h.runner.state, 0) + 1
                samples += h.runner.counters["samples"]
                tested += h.runner.counters["tested"]
            reply = {"daemon": self.daemon_id, "loops": len(self.loops), "states": states,
                     "registered": len(self.applied), "waiting": len(self.waiting), "shard": self.shard,
                     "samples": samples, "tested": tested,
                     "daemons": sorted(self.members.shards), "registry": str(self.registry_path),
                     "registry_digest": self._registry_digest, "registry_error": self.registry_error,
                     "counters": dict(self.counters), "started": self.started}
        query.reply(query.key_expr, wire.encode(reply))

    # -- the other daemons --------------------------------------------------------------------------

    def _on_daemon_token(self, sample: zenoh.Sample) -> None:
        daemon = str(sample.key_expr).rpartition("/")[2]
        if daemon == self.daemon_id:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.members.left(daemon)
                self.log.info("daemon_left", peer=daemon)
                # a moment's grace for the final states it published just before it left
                self._schedule(0.1)
            elif self.members.seen(daemon):
                self.log.info("daemon_seen", peer=daemon)   # the membership thread asks its shard

    def _schedule(self, delay: float) -> None:
        due = time.monotonic() + delay
        self._due = due if self._due is None else min(self._due, due)

    def _membership(self) -> None:
        """Learns the shards of daemons newly seen (asking them), and re-assigns the loops when
        the membership changed."""
        while not self._stop.is_set():
            self._wake.wait(0.02)
            self._wake.clear()
            try:
                self._apply_states()
            except Exception as exc:
                self.counters["callback_errors"] += 1
                self.log.error("state_apply_failed", reason=f"{type(exc).__name__}: {exc}")
            with self._lock:
                pending = sorted(self.members.pending)
            for daemon in pending:
                info = self._ask(f"{wire.daemon_key(daemon)}/status")
                with self._lock:
                    if daemon in self.members.pending and info is not None:
                        self.members.joined(daemon, info.get("shard"))
                        self.log.info("daemon_joined", peer=daemon, shard=info.get("shard"))
                        self._schedule(0.0)   # its token means it is ready for the loops it owns
            with self._lock:
                if self._due is not None and time.monotonic() >= self._due and self._claims_open:
                    self._due = None
                    self._reconcile_all()

    def _ask(self, selector: str, timeout: float = 1.0) -> dict | None:
        for reply in self._replies(selector, timeout):
            return wire.decode(reply.payload.to_bytes())
        return None

    def _replies(self, selector: str, timeout: float):
        """The good replies of the other daemons, every one (no consolidation); a failed query
        is logged and ends the replies (the daemon went away meanwhile, or the session closes)."""
        try:
            for reply in self.session.get(selector, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE,
                                          allowed_destination=_REMOTE):
                if reply.ok is not None:
                    yield reply.ok
        except Exception as exc:
            self.log.warning("daemon_query_failed", selector=selector, reason=f"{type(exc).__name__}: {exc}")

    def _keep(self, meta: dict, payload: bytes) -> bool:
        """Keep another daemon's copy of a loop's state if it is newer than the one we have."""
        loop = meta["loop"]
        old = self.replicas.get(loop)
        if old is not None and (old[0]["generation"], old[0]["seq"]) >= (meta["generation"], meta["seq"]):
            return False
        # an empty payload is a claim: who holds it now; the state is still the one we have
        self.replicas[loop] = (meta, payload or (old[1] if old is not None else b""))
        return True

    @staticmethod
    def _meta(attachment) -> dict:
        meta = wire.StateMeta.model_validate(msgpack.unpackb(attachment.to_bytes(), raw=False))
        return meta.model_dump()

    def _on_state(self, sample: zenoh.Sample) -> None:
        """Another daemon's copy of a loop's state: queued for the membership thread. A zenoh
        callback must not wait for the daemon's lock: the lock's holder may be blocked in a put
        to a daemon whose callback waits for its own lock (BLOCK both ways, a deadlock)."""
        if sample.attachment is None:
            raise ValueError(f"state on {sample.key_expr} without its attachment")
        meta = self._meta(sample.attachment)
        if meta["daemon"] != self.daemon_id:   # (REMOTE only, but a copy could come round)
            self._states_in.append((meta, sample.payload.to_bytes()))
            self._wake.set()

    def _apply_states(self) -> None:
        while self._states_in:
            meta, payload = self._states_in.popleft()
            loop = meta["loop"]
            with self._lock:
                if not self._keep(meta, payload):
                    continue
                if meta["held"] and loop in self.loops:
                    # two holders: views of the membership differed (a partition healing, say).
                    # The one that is not the owner by its own view lets go.
                    self.counters["conflicts"] += 1
                    self.log.warning("loop_held_twice", loop=loop, other=meta["daemon"],
                                     owner=self.members.owner(loop))
                self._reconcile(loop)

    def _on_state_query(self, query: zenoh.Query) -> None:
        """A late joiner asks for the states: the loops we run (fresh), and the copies of loops
        that no live daemon holds."""
        selector = query.key_expr
        with self._lock:
            running = [h for loop, h in self.loops.items() if selector.intersects(zenoh.KeyExpr(wire.state_key(loop)))]
            orphans = [(meta, data) for loop, (meta, data) in self.replicas.items()
                       if data and self._holder(loop) is None and selector.intersects(zenoh.KeyExpr(wire.state_key(loop)))]
        for h in running:
            with h.runner.lock:
                if h.runner.closed:
                    continue
                meta, data = self._stamped(h, h.runner.to_state(), True)
            query.reply(wire.state_key(meta["loop"]), data, attachment=msgpack.packb(meta))
        for meta, data in orphans:
            query.reply(wire.state_key(meta["loop"]), data, attachment=msgpack.packb(meta))

    def _learn_registrations(self, timeout: float = 5.0) -> None:
        """At start: the Zenoh registrations that the daemons already up have, and this one
        missed while it was down (or never had: a new daemon). Its own persisted ones stay; a
        loop unregistered while it was down comes back with them (docs/guarantees.md)."""
        learned = 0
        for reply in self._replies(f"{wire.ALL_REGISTRY}?zenoh", timeout):
            key = str(reply.key_expr)
            try:
                loop = wire.loop_of(key, "registry")
                entry = json.loads(reply.payload.to_string())
                entry.pop("source", None)
                spec = parse_entry(entry, f"registration from a daemon on {key}", loop_id=loop)
            except (ValueError, RegistryError) as exc:
                self.log.warning("registration_not_learned", key=key, reason=str(exc))
                continue
            with self._lock:
                if loop not in self.zenoh_entries and loop not in self.file_entries:
                    self.zenoh_entries[loop] = spec
                    learned += 1
        if learned:
            self._persist_registrations()
        self.log.info("registrations_learned", entries=learned)

    def _learn_states(self, timeout: float = 5.0) -> None:
        """At start: the current states, from the daemons already up."""
        n = 0
        for reply in self._replies(wire.ALL_STATE, timeout):
            if reply.attachment is None:
                continue
            try:
                meta = self._meta(reply.attachment)
            except ValueError as exc:   # pydantic's error is a ValueError too
                self.log.warning("state_not_learned", key=str(reply.key_expr), reason=str(exc))
                continue
            if meta["daemon"] != self.daemon_id:
                with self._lock:
                    n += self._keep(meta, reply.payload.to_bytes())
        self.log.info("states_learned", copies=n)

    # -- background threads ---------------------------------------------------------------------------

    @staticmethod
    def _digest(data: bytes) -> str:
        return hashlib.sha256(data).hexdigest()

    def _stat(self):
        try:
            st = self.registry_path.stat()
            return st.st_mtime_ns, st.st_size
        except FileNotFoundError:
            return None

    def _watch(self) -> None:
        while not self._stop.wait(self.watch_interval):
            if self.registry_path is None:
                continue
            try:
                self.check_registry()
            except Exception as exc:
                self.log.error("registry_watch_failed", reason=f"{type(exc).__name__}: {exc}")

    def check_registry(self) -> None:
        """Apply the registry file if it changed; a bad file changes nothing and is reported."""
        stat = self._stat()
        if stat == self._registry_stat:
            return
        self._registry_stat = stat
        try:
            data = self.registry_path.read_bytes()
        except OSError as exc:
            self.registry_error = f"{self.registry_path}: cannot be read ({exc.strerror})"
            self.log.error("registry_invalid", reason=self.registry_error)
            return
        digest = self._digest(data)
        if digest == self._registry_digest:
            return
        try:
            entries = load_text(data.decode("utf-8", errors="replace"), str(self.registry_path))
        except RegistryError as exc:
            self.registry_error = str(exc)
            self.log.error("registry_invalid", reason=self.registry_error, action="running loops kept as they were")
            return
        self._registry_digest = digest
        self.registry_error = None
        with self._lock:
            changed = []
            for loop in set(self.file_entries) - set(entries):
                if self.applied.get(loop, (None, None))[1] == "file":
                    changed.append((loop, self._apply(loop, None, "file")))
            for loop, spec in entries.items():
                if loop in self.zenoh_entries:
                    del self.zenoh_entries[loop]
                    self._persist_registrations()
                    self.log.warning("registration_shadowed", loop=loop,
                                     reason="the registry file now defines this loop; its entry wins")
                what = self._apply(loop, spec, "file")
                if what != "unchanged":
                    changed.append((loop, what))
            self.file_entries = entries
        self.log.info("registry_reloaded", loops=len(entries), changes=len(changed))

    def _flusher(self) -> None:
        """Once a second: the loops' timers (stale, end of shelving); every flush interval: the
        state of every loop that saw samples since its last save."""
        last_flush = time.monotonic()
        while not self._stop.wait(min(1.0, self.flush_interval)):
            with self._lock:
                loops = list(self.loops.values())
            for h in loops:
                try:
                    with h.runner.lock:
                        self._publish(h, h.runner.tick())
                except Exception as exc:
                    self.counters["callback_errors"] += 1
                    self.log.error("tick_failed", loop=h.runner.loop, reason=f"{type(exc).__name__}: {exc}")
            if time.monotonic() - last_flush >= self.flush_interval:
                last_flush = time.monotonic()
                # one sync for the lot: thousands of loops cannot afford an fsync each
                try:
                    self.store.save_loops(self._states(loops))
                except Exception as exc:
                    self.log.error("state_write_failed", reason=f"{type(exc).__name__}: {exc}")

    def _states(self, loops: list[_Loop], *, final: bool = False):
        """``(loop, state bytes)``, each published as it is made: of every loop with samples since
        its last save, or (``final``) of every loop, released for its next owner."""
        for h in loops:
            changed = h.runner.counters["samples"] != h.flushed
            if final or changed:
                try:
                    if final:   # published for every loop; on disk, the file already says it if unchanged
                        data = self._replicate(h, h.runner.release(), held=False)
                        if changed:
                            yield h.runner.loop, data
                    else:
                        yield h.runner.loop, self._replicate(h)
                except Exception as exc:
                    self.log.error("state_write_failed", loop=h.runner.loop, reason=f"{type(exc).__name__}: {exc}")
