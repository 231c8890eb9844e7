"""Ingest: the loops' subscribers and the sample path, from a Zenoh callback to the runner.

By default zenoh-python runs each subscriber's callback on a thread of its own, so a loop whose
callback is slow delays only that loop; that costs an OS thread per loop. With ``workers`` W > 0
the callbacks only queue the payload, on zenoh's own thread, and W worker threads process the
loops (each loop always on the same worker, in order): the choice for thousands of loops.
"""

from __future__ import annotations

import collections
import functools
import queue
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import zenoh
import zenoh.ext

from loopwatch import wire
from loopwatch.daemon.ownership import weight
from loopwatch.daemon.recovery import Recovery
from loopwatch.daemon.shell import Collaborator, Context
from loopwatch.spec import LoopSpec

if TYPE_CHECKING:
    from loopwatch.daemon.handle import LoopHandle
    from loopwatch.daemon.publishing import Publishing
    from loopwatch.monitor.runner import Output

BUFFER_LIMIT = 100_000  # messages a loop keeps while it waits to be handed over
QUEUE_LIMIT = 10_000  # messages queued for one ingest worker


def _drop(payload: bytes) -> None:
    """The handler of a loop handed over: its next owner has these messages."""


def last_time(payload: bytes) -> float | None:
    """The time of a message's last sample; None for a message that does not decode (it is kept,
    to be refused and counted when it is replayed)."""
    single = wire.read_single(payload)
    if single is not None:
        return single[0]
    try:
        return float(wire.decode_samples(payload).t[-1])
    except wire.WireError:
        return None


class Inlet:
    """A loop's input. It forwards each payload to the loop's handler once one is attached, and
    keeps the payloads until then: a daemon that waits for a loop to be handed over, or that
    stands by to take it over, subscribes first, so that it has every message the owner did not
    put in a replicated state yet (:meth:`trim` drops those it did)."""

    __slots__ = (
        "handle",
        "buffer",
        "lock",
        "subscriber",
        "misses",
        "overflow",
        "runs",
        "held",
        "resumes",
    )

    def __init__(self) -> None:
        self.handle: Callable[[bytes], None] | None = None
        # the newest BUFFER_LIMIT: the oldest are the likeliest to be in a replicated state
        self.buffer: collections.deque[bytes] | None = collections.deque(maxlen=BUFFER_LIMIT)
        self.lock = threading.Lock()
        self.subscriber: Any = None
        self.misses: Any = None  # the advanced subscriber's sample-miss listener
        self.overflow = 0
        self.runs: LoopHandle | None = None  # the loop it feeds, once attached
        # while a hole is asked of the publishers' caches: the live messages, and their handler
        self.held: collections.deque[bytes] | None = None
        self.resumes: Callable[[bytes], None] | None = None

    def deliver(self, payload: bytes) -> None:
        handle = self.handle
        if handle is None:
            with self.lock:
                handle = self.handle
                if handle is None:
                    if self.held is not None:  # a hole is being filled: after it
                        self.held.append(payload)
                        return
                    assert self.buffer is not None
                    if len(self.buffer) == BUFFER_LIMIT:
                        self.overflow += 1  # the oldest goes
                    self.buffer.append(payload)
                    return
        handle(payload)

    def trim(self, t0: float | None) -> None:
        """Drop the kept messages whose samples are all at or before ``t0``: a replicated state
        has them, so the next owner starts after them."""
        if t0 is None:
            return
        with self.lock:
            buffer = self.buffer
            dropped = False
            while buffer:
                t = last_time(buffer[0])
                if t is not None and t <= t0:
                    buffer.popleft()
                    dropped = True
                else:
                    break
            if dropped:
                self.overflow = 0  # what overflowed was older still: the state has it too

    def first_after(self, t0: float | None) -> float | None:
        """The time of the first kept sample later than ``t0``, or None."""
        with self.lock:
            for payload in self.buffer or ():
                try:
                    block = wire.decode_samples(payload).after(t0)
                except wire.WireError:
                    continue
                if block is not None:
                    return float(block.t[0])
        return None

    def attach(self, handle: Callable[[bytes], None], replay: Callable[[bytes], None]) -> None:
        """Replay what was kept (``replay`` per payload), then forward to ``handle``; under the
        lock, so that a message arriving meanwhile waits and comes after the kept ones."""
        with self.lock:
            for payload in self.buffer or ():
                replay(payload)
            self.buffer = None  # never used again: the handle is set from now on
            self.handle = handle

    def hold(self, payload: bytes) -> bool:
        """Hold the input from ``payload`` on (a hole before it is being filled); False when
        there is no handler to come back to (not attached, handed over, already holding)."""
        with self.lock:
            handle = self.handle
            if handle is None or handle is _drop or self.held is not None:
                return False
            self.held, self.resumes, self.handle = collections.deque([payload]), handle, None
            return True

    def resume(self) -> None:
        """The hole is filled and the held messages fed (the caller holds the lock): live input
        goes straight to the handler again."""
        self.handle, self.held, self.resumes = self.resumes, None, None

    def keep(self) -> None:
        """Keep the input from now on, for the loop's start from another state: what a hole's
        recovery held comes first (the recovery, finding nothing held, ends)."""
        with self.lock:
            self.handle, self.runs = None, None
            self.buffer = collections.deque(self.held or (), maxlen=BUFFER_LIMIT)
            self.held = self.resumes = None

    def detach(self) -> None:
        with self.lock:  # not while a recovery feeds the loop
            self.handle, self.held, self.resumes = _drop, None, None


class _Forward:
    """A subscriber's callback in worker mode: the payload goes to the loop's worker queue (a
    slotted object, not a closure: a daemon holds one per loop)."""

    __slots__ = ("taking", "put", "deliver")

    def __init__(self, taking: list, put: Callable, deliver: Callable[[bytes], None]):
        self.taking, self.put, self.deliver = taking, put, deliver

    def __call__(self, sample: zenoh.Sample) -> None:
        if self.taking[0]:
            self.put((self.deliver, sample.payload.to_bytes()))


class Ingest(Collaborator):
    """The loops' subscribers and the sample path.

    Every handler catches and counts its own exceptions (zenoh would only log them), and the
    loop goes on with its next message. Its lock is each inlet's own.
    """

    def __init__(
        self,
        ctx: Context,
        publishing: Publishing,
        *,
        workers: int = 0,
        max_message_bytes: int = 4 << 20,
        recovery: bool = True,
        history: float = 0.0,
        recover_timeout: float = 1.5,
    ):
        self.ctx = ctx
        self.publishing = publishing
        self.max_message_bytes = max_message_bytes
        self.recovery = recovery  # zenoh's advanced subscriber (``--history``)
        self.history = history
        # holes asked of the publishers' caches, with plain subscribers (the advanced one's
        # own miss listener counts what never came)
        self.holes: Recovery | None = (
            Recovery(ctx, self._feed, self._on_payload, timeout=recover_timeout)
            if recover_timeout > 0 and not recovery
            else None
        )
        self._taking = [True]  # False once stopping: the subscribers' callbacks drop what comes
        # bounded: when the workers fall behind, zenoh's thread waits, and with BLOCK the
        # publishers do, instead of the queue growing without limit
        self._queues: list[queue.Queue] = [queue.Queue(maxsize=QUEUE_LIMIT) for _ in range(workers)]

    @property
    def workers(self) -> int:
        return len(self._queues)

    def start(self) -> None:
        for i, q in enumerate(self._queues):
            self.ctx.thread(self._worker, f"loopwatch-ingest-{i}", q)
        if self.holes is not None:
            self.holes.start()

    def stop(self) -> None:
        """Input stops here; the loops' subscribers go with the session at the end (closing it
        takes 0.04 s with 10,000 of them, undeclaring them one by one 2.6 s)."""
        self._taking[0] = False
        if self.holes is not None:
            self.holes.stop()  # what holes were held is fed, for the final states
        for q in self._queues:
            q.put(None)  # the workers finish what is queued, then stop
        self.ctx.join("loopwatch-ingest")

    def subscribe(self, loop: str, spec: LoopSpec, inlet: Inlet) -> None:
        assert self.ctx.session is not None
        deliver = inlet.deliver
        taking = self._taking
        callback: Any
        if self._queues:
            # each loop always on the same worker, so that its messages stay in order
            put = self._queues[weight(loop, "ingest") % len(self._queues)].put
            callback = zenoh.handlers.Callback(_Forward(taking, put, deliver), indirect=False)
        else:
            # zenoh-python runs this on a Python thread of the subscriber's own; the alternative
            # (on zenoh's receive thread, indirect=False) caps a session's rate (benchmarks/)
            def callback(sample: zenoh.Sample) -> None:
                if taking[0]:
                    handle = inlet.handle  # attached: straight to the handler, a call less
                    (deliver if handle is None else handle)(sample.payload.to_bytes())

        if not self.recovery:
            inlet.subscriber = self.ctx.session.declare_subscriber(spec.samples, callback)
            return
        # an advanced publisher's cache gives the samples of the last ``history`` seconds on
        # subscribing; its sequence numbers let the listener count what never came. Not its
        # recovery: a sample it cannot fetch holds every later one back (a loop stalled so)
        inlet.subscriber = zenoh.ext.declare_advanced_subscriber(
            self.ctx.session,
            spec.samples,
            callback,
            history=zenoh.ext.HistoryConfig(max_age=self.history),
        )
        inlet.misses = inlet.subscriber.sample_miss_listener(
            self.ctx.guard(functools.partial(self._on_miss, inlet))
        )

    def _on_miss(self, inlet: Inlet, miss: Any) -> None:
        h = inlet.runs
        if h is None:  # not running here yet: the owner counts its own
            return
        self.publishing.publish(h, h.runner.missed(int(miss.nb)))

    def unsubscribe(self, inlet: Inlet) -> None:
        inlet.detach()
        self.release(inlet)

    def release(self, inlet: Inlet) -> None:
        """Undeclare the inlet's subscriber (an advanced one must go before the session closes,
        or closing can hang)."""
        inlet.runs = None
        self.ctx.undeclare(inlet.misses)
        self.ctx.undeclare(inlet.subscriber)
        inlet.misses = inlet.subscriber = None

    def attach(self, h: LoopHandle, *, replayed: bool = False) -> None:
        """Start delivering the loop's input to its runner, the kept messages first; with
        ``replayed`` (its holder died), those after its last copy are counted as ``replayed``:
        the holder may have tested them too."""
        h.inlet.runs = h
        h.inlet.attach(functools.partial(self._on_payload, h), self._replay_handler(h, replayed))
        if h.inlet.overflow:  # counted, not silent: the wait outlasted the buffer
            h.runner.reject("handover_buffer_full", h.inlet.overflow)
            self.ctx.log.warning(
                "handover_buffer_full", loop=h.loop, dropped=h.inlet.overflow, kept=BUFFER_LIMIT
            )

    def _worker(self, q: queue.Queue) -> None:
        get = q.get
        while True:
            item = get()
            if item is None:
                return
            item[0](item[1])  # the handler catches and counts its own exceptions

    def _on_payload(self, h: LoopHandle, payload: bytes) -> None:
        """One message's payload for loop ``h``: the daemon's hot path. Bound per loop with a
        partial (a closure with its cells costs a daemon of thousands of loops more memory)."""
        try:
            if len(payload) > self.max_message_bytes:
                self.bad_input(
                    h, "too_large", f"{len(payload)} bytes, limit {self.max_message_bytes}"
                )
                return
            # the common single sample the runner's fast way; anything else, or anything the
            # runner does not take as it is, goes the general way
            out = h.runner.fast_single(payload)
            if out.__class__ is bytes:
                h.stats_pub.put(out)
                return
            if out is not None:
                self.publishing.publish(h, out)
                return
            try:
                block = wire.decode_samples(payload)
            except wire.WireError as exc:
                self.bad_input(h, exc.reason, exc.detail)
                return
            # attached (not the replay of kept input, which runs under the inlet's lock)
            if block.seq is not None and self.holes is not None and h.inlet.handle is not None:
                missing = h.runner.missing_before(block)
                if missing and self.holes.begin(h, payload, block, missing):
                    return  # held: fed once the publishers' caches have filled the hole
            self._out(h, h.runner.feed(block))
        except Exception as exc:
            if h.inlet.handle is _drop:  # handed over while this one was on its way: its publishers
                return  # are gone, and the next owner has the message from its own input
            self.ctx.failed("sample_callback_failed", exc, loop=h.loop)

    def _feed(self, h: LoopHandle, block: wire.SampleBlock, recovered: bool) -> None:
        """A block from a hole's recovery (``recovered``: from a cache, else held live input)."""
        try:
            self._out(h, h.runner.recovered(block) if recovered else h.runner.feed(block))
        except Exception as exc:
            self.ctx.failed("sample_callback_failed", exc, loop=h.loop)

    def _out(self, h: LoopHandle, out: Output) -> None:
        if out.alarms or out.events or out.health or out.fit or out.persist:
            self.publishing.publish(h, out)
        elif out.stats is not None:
            h.stats_pub.put(wire.encode(out.stats))

    def _replay_handler(self, h: LoopHandle, replayed: bool) -> Callable[[bytes], None]:
        """The handler of the messages kept while the loop was held elsewhere: the samples the
        previous owner already processed are skipped, the others go the way they would have gone
        live (a single sample the fast way), so that a replay gives the owner's numbers exactly."""
        runner = h.runner
        counters = self.ctx.counters

        def replay(payload: bytes) -> None:
            single = wire.read_single(payload)
            if single is not None:
                done = runner.done_until()
                if done is None or single[0] > done:
                    counters["replayed"] += replayed
                    self._on_payload(h, payload)
                return
            try:
                block = wire.decode_samples(payload)
            except wire.WireError as exc:
                self.bad_input(h, exc.reason, exc.detail)
                return
            block = block.after(runner.done_until())
            if block is not None:
                if replayed:
                    counters["replayed"] += len(block.t)
                self.publishing.publish(h, runner.feed(block))

        return replay

    def bad_input(self, h: LoopHandle, reason: str, detail: str) -> None:
        h.runner.reject(reason)
        self.publishing.health(
            h,
            {
                "loop": h.loop,
                "daemon": self.ctx.daemon_id,
                "event": "rejected",
                "reason": reason,
                "t": None,
                "detail": detail,
            },
        )
