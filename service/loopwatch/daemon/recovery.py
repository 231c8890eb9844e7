"""Recovery: the samples a loop's plain subscriber missed (a router restart, a route that broke),
asked of the publishers' caches as soon as ``seq`` shows the hole.

When the first ``seq`` of a message jumps past the loop's last one, the loop's input is held (the
live messages wait in its :class:`~loopwatch.daemon.ingest.Inlet`) and the caches of zenoh's
advanced publishers on the loop's samples key are asked (:func:`loopwatch.wire.cache_key`) with a
plain get: first for the newest messages that the hole and what was held since can need
(``_max``), then for the whole cache. The samples that fall in the hole (after the last one the
loop took, before the message that showed it) are fed first and counted as ``recovered``, then
the held messages in order, so the runner sees one ordered stream. What no cache gave stays a
``seq`` jump, counted ``lost`` by the quality gate. Every get is bounded (``timeout``), and so
are the tries: right after a reconnect the cache's queryable may not be routed yet.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import zenoh

from loopwatch import wire
from loopwatch.daemon.shell import Collaborator, Context

if TYPE_CHECKING:
    from loopwatch.daemon.handle import LoopHandle

HOLD_LIMIT = 100_000  # live messages held while a hole is asked for; past it the loop goes on
MARGIN = 64  # messages more than the hole and the held ones, asked for with ``_max``


class Hole:
    """One loop's missing samples and the state of asking for them."""

    __slots__ = ("h", "first", "missing", "t_next", "tries", "whole", "replies", "asked", "due")

    def __init__(self, h: LoopHandle, first: int, missing: int, t_next: float):
        self.h = h
        self.first = first  # the first seq missing
        self.missing = missing
        self.t_next = t_next  # the time of the first sample held: what is recovered comes before
        self.tries = 0
        self.whole = False  # the last get asked for the whole cache, not its newest messages
        self.replies: list[bytes] | None = None  # the answer of the last get, once complete
        self.asked = 0.0  # when the last get went out (monotonic)
        self.due: float | None = None  # when to ask again


class Recovery(Collaborator):
    """Holes asked of the publishers' caches: the gets go out from the sample path's thread and
    are answered on zenoh's; one thread of its own ("loopwatch-recovery") judges the answers,
    asks again, and feeds what came back and what was held, under the loop's inlet lock."""

    def __init__(
        self,
        ctx: Context,
        feed: Callable[[LoopHandle, wire.SampleBlock, bool], None],
        deliver: Callable[[LoopHandle, bytes], None],
        *,
        timeout: float = 1.5,
        tries: int = 3,
        pause: float = 0.5,
    ):
        self.ctx = ctx
        self._feed = feed  # (loop, block, recovered): one block to the runner, its outputs out
        self._deliver = deliver  # a held message that does not decode: counted the usual way
        self.timeout, self.tries, self.pause = timeout, tries, pause
        self._lock = threading.Lock()
        self._holes: dict[int, Hole] = {}  # by id of the loop's handle
        self._wake = threading.Event()
        self._closing = False

    def start(self) -> None:
        self.ctx.thread(self._run, "loopwatch-recovery")

    def stop(self) -> None:
        """Feed what the holes have now (no more gets), then end the thread: the final states
        include every message that arrived."""
        self._closing = True
        self._wake.set()
        self.ctx.join("loopwatch-recovery", timeout=self.timeout + 2.0)

    @property
    def active(self) -> int:
        with self._lock:
            return len(self._holes)

    # -- from the sample path --------------------------------------------------------------------

    def begin(self, h: LoopHandle, payload: bytes, block: wire.SampleBlock, missing: int) -> bool:
        """Hold the loop's input from ``payload`` on and ask for the ``missing`` samples before it;
        False (nothing done) when the input cannot be held (stopping, or not attached)."""
        if self._closing or not h.inlet.hold(payload):
            return False
        first = int(block.seq[0]) - missing  # type: ignore[index]  # the caller saw a seq
        self._start(Hole(h, first, missing, float(block.t[0])))
        return True

    def _start(self, hole: Hole) -> None:
        with self._lock:
            self._holes[id(hole.h)] = hole
        self._ask(hole)

    def _ask(self, hole: Hole) -> None:
        """One get of the caches, answered into ``hole.replies`` when complete."""
        hole.tries += 1
        hole.replies, hole.due = None, None
        hole.asked = time.monotonic()
        held = len(hole.h.inlet.held or ())
        selector = wire.cache_key(hole.h.runner.spec.samples)
        if not hole.whole:  # the newest messages: as many as the hole and the held ones can be
            selector += f"?_max={hole.missing + 2 * held + MARGIN}"
        got: list[bytes] = []
        attempt = hole.tries

        def reply(r: zenoh.Reply) -> None:
            if r.ok is not None:
                got.append(r.ok.payload.to_bytes())

        def done() -> None:
            if hole.tries == attempt:  # not a get given up on and asked again since
                hole.replies = got
                self._wake.set()

        assert self.ctx.session is not None
        try:
            self.ctx.session.get(
                selector,
                # on zenoh's thread: a Python thread per get would be one per loop after a
                # router restart; both callbacks only keep bytes and set a flag
                zenoh.handlers.Callback(reply, done, indirect=False),
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                accept_replies=zenoh.ReplyKeyExpr.ANY,  # a cache replies with the samples' key
                timeout=self.timeout,
            )
        except Exception as exc:  # the session is closing: the hole is fed as it is
            self.ctx.log.warning("recovery_query_failed", loop=hole.h.loop, reason=str(exc))
            hole.replies = got
            self._wake.set()

    # -- the thread ------------------------------------------------------------------------------

    def _run(self) -> None:
        while True:
            self._wake.wait(0.05)
            self._wake.clear()
            closing = self._closing
            now = time.monotonic()
            with self._lock:
                holes = list(self._holes.values())
            for hole in holes:
                try:
                    self._step(hole, now, closing)
                except Exception as exc:
                    self.ctx.failed("recovery_failed", exc, loop=hole.h.loop)
                    self._end(hole)
            if closing:
                return

    def _step(self, hole: Hole, now: float, closing: bool) -> None:
        replies = hole.replies
        if hole.due is not None:  # waiting to ask again
            if closing:
                self._finish(hole, [])
            elif now >= hole.due:
                self._ask(hole)
            return
        if replies is None and not closing and now < hole.asked + self.timeout + 1.0:
            return  # the get is under way (zenoh ends it within its timeout)
        blocks = self._in_hole(hole, list(replies or ()))
        got = sum(len(b.t) for b in blocks)
        h = hole.h
        held = len(h.inlet.held or ())
        if (
            got >= hole.missing
            or closing
            or hole.tries >= self.tries
            or (hole.whole and replies)  # the whole cache answered: the rest is older than it
            or held >= HOLD_LIMIT
        ):
            self._finish(hole, blocks)
        elif replies:  # the newest messages did not reach back far enough: the whole cache, now
            hole.whole = True
            self._ask(hole)
        else:  # no cache answered (not routed yet, right after a reconnect): again in a moment
            hole.due = now + self.pause

    def _in_hole(self, hole: Hole, replies: list[bytes]) -> list[wire.SampleBlock]:
        """The cached messages' samples in the hole (by ``seq``, before the held ones), in
        order of time, each once."""
        last = hole.first + hole.missing  # the first seq after the hole
        blocks = []
        for payload in replies:
            try:
                block = wire.decode_samples(payload)
            except wire.WireError:
                continue  # it was refused and counted when it came live, if it did
            if block.seq is None or block.seq[-1] < hole.first or block.seq[0] >= last:
                continue
            block = block.before(hole.t_next)
            if block is not None:
                blocks.append(block)
        blocks.sort(key=lambda b: float(b.t[0]))
        out, t_last = [], None
        for b in blocks:  # several caches (a publisher restarted, two of them): each time once
            kept = b.after(t_last)
            if kept is not None:
                out.append(kept)
                t_last = float(kept.t[-1])
        return out

    def _finish(self, hole: Hole, blocks: list[wire.SampleBlock]) -> None:
        """Feed what came back, then what was held, and let live messages through again; a
        held message that shows another hole starts asking again from it."""
        h = hole.h
        inlet = h.inlet
        with inlet.lock:
            if inlet.held is None or inlet.runs is not h:  # let go meanwhile: nothing to feed
                self._end(hole)
                return
            done = h.runner.done_until()
            recovered = 0
            for block in blocks:
                kept = block.after(done)
                if kept is not None:
                    recovered += len(kept.t)
                    self._feed(h, kept, True)
                    done = float(kept.t[-1])
            self._end(hole)
            self.ctx.counters["recovered"] += recovered
            log = self.ctx.log.info if recovered >= hole.missing else self.ctx.log.warning
            log(
                "samples_recovered",
                loop=h.loop,
                missing=hole.missing,
                recovered=recovered,
                tries=hole.tries,
                held=len(inlet.held),
            )
            held = inlet.held
            first = True  # the message that showed this hole: what is still missing is lost
            while held:
                payload = held[0]
                try:
                    block = wire.decode_samples(payload)
                except wire.WireError:
                    held.popleft()
                    self._deliver(h, payload)  # refused and counted as live input is
                    continue
                missing = 0 if self._closing or first else h.runner.missing_before(block)
                first = False
                if missing:  # another hole, behind this one: asked for, the rest still held
                    first = int(block.seq[0]) - missing  # type: ignore[index]
                    self._start(Hole(h, first, missing, float(block.t[0])))
                    return
                held.popleft()
                self._feed(h, block, False)
            inlet.resume()

    def _end(self, hole: Hole) -> None:
        with self._lock:
            if self._holes.get(id(hole.h)) is hole:
                del self._holes[id(hole.h)]
