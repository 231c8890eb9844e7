"""Replication: each loop's state, saved and published on ``loopwatch/state/<loop>``, and the
latest copy of every loop that other daemons publish.

A copy's metadata (:class:`~loopwatch.wire.StateMeta`) travels as the put's attachment: the
holder, its generation (one more than the copy it started from) and a sequence number within
the generation, so that the newest copy of a loop is always known.
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import TYPE_CHECKING, Any

import msgpack
import zenoh

from loopwatch import wire
from loopwatch.daemon.shell import REMOTE, Collaborator, Context
from loopwatch.daemon.store import StateStore

if TYPE_CHECKING:
    from loopwatch.daemon.handle import LoopHandle
    from loopwatch.daemon.membership import Members


def version(state: dict | None) -> tuple[int, int]:
    """The (generation, seq) of a saved or replicated state; (-1, -1) for none, (0, 0) for one
    saved before states were replicated."""
    if state is None:
        return (-1, -1)
    meta = state.get("ownership") or {}
    return (int(meta.get("generation", 0)), int(meta.get("seq", 0)))


def _meta(attachment: zenoh.ZBytes) -> dict:
    meta = wire.StateMeta.model_validate(msgpack.unpackb(attachment.to_bytes(), raw=False))
    return meta.model_dump()


class Replication(Collaborator):
    """This daemon's states out, the other daemons' copies in. Its lock is over the copies."""

    def __init__(
        self, ctx: Context, store: StateStore, members: Members, *, wake: Callable[[], None]
    ):
        self.ctx = ctx
        self.store = store
        self.members = members
        self.wake = wake
        self.running: Callable[[], Iterable[LoopHandle]] = tuple  # set by the placement
        self._lock = threading.Lock()
        self._copies: dict[str, tuple[dict, bytes]] = {}  # loop: the latest meta and state
        self._incoming: collections.deque = collections.deque()  # copies to apply, in order
        self._entities: list[Any] = []

    def start(self) -> None:
        s = self.ctx.session
        assert s is not None
        guard = self.ctx.guard
        self._entities = [
            s.declare_queryable(wire.ALL_STATE, guard(self._on_query)),
            # the other daemons' states only: our own would cost a thread hand-off each
            s.declare_subscriber(wire.ALL_STATE, guard(self._on_state), allowed_origin=REMOTE),
        ]

    def stop(self) -> None:
        for ent in reversed(self._entities):
            self.ctx.undeclare(ent)

    # -- out -----------------------------------------------------------------------------------

    def save(self, h: LoopHandle, state: dict | None = None, *, held: bool = True) -> None:
        """Write the loop's state to disk (fsynced) and publish it for the other daemons."""
        try:
            self.store.save_loop(h.loop, self.replicate(h, state, held=held))
        except Exception as exc:
            self.ctx.log.error(
                "state_write_failed", loop=h.loop, reason=f"{type(exc).__name__}: {exc}"
            )

    def write(self, states: list[tuple[str, bytes]]) -> None:
        """Write states already published (``(loop, bytes)``) to disk, with one sync."""
        if not states:
            return
        try:
            self.store.save_loops(states)
        except Exception as exc:
            self.ctx.log.error("state_write_failed", reason=f"{type(exc).__name__}: {exc}")

    def replicate(self, h: LoopHandle, state: dict | None = None, *, held: bool = True) -> bytes:
        """Publish the loop's state on ``loopwatch/state/<loop>``; returns its bytes."""
        state = state if state is not None else h.runner.to_state()
        meta, data = self.stamped(h, state, held)
        h.flushed = state["counters"]["samples"]
        self._put(meta, data)
        return data

    def stamped(self, h: LoopHandle, state: dict, held: bool) -> tuple[dict, bytes]:
        """The next metadata of the loop's copies, and the state's bytes carrying it."""
        meta = self._next_meta(h, held)
        state["ownership"] = meta
        return meta, msgpack.packb(state, use_bin_type=True)

    def announce_claim(self, h: LoopHandle) -> None:
        """Tell the others that this daemon holds the loop now: the metadata alone (their copy of
        the state is the one we started from, or older; the next flush brings it up to date)."""
        self._put(self._next_meta(h, True), b"")

    def states(
        self, loops: Iterable[LoopHandle], *, final: bool = False
    ) -> Iterator[tuple[str, bytes]]:
        """``(loop, state bytes)``, each published as it is made: of every loop with samples since
        its last save, or (``final``) of every loop, released for its next owner."""
        for h in loops:
            changed = h.runner.counters["samples"] != h.flushed
            if not final and not (changed and h.runner.worth_saving(h.flushed)):
                continue
            try:
                if final:  # published for every loop; on disk, the file says it if unchanged
                    data = self.replicate(h, h.runner.release(), held=False)
                    if changed:
                        yield h.loop, data
                else:
                    yield h.loop, self.replicate(h)
            except Exception as exc:
                self.ctx.log.error(
                    "state_write_failed", loop=h.loop, reason=f"{type(exc).__name__}: {exc}"
                )

    def _put(self, meta: dict, data: bytes) -> None:
        self.ctx.put(wire.state_key(meta["loop"]), data, attachment=msgpack.packb(meta))

    def _next_meta(self, h: LoopHandle, held: bool) -> dict:
        h.seq += 1
        return {
            "loop": h.loop,
            "daemon": self.ctx.daemon_id,
            "generation": h.generation,
            "seq": h.seq,
            "held": held,
            "done_until": h.runner.done_until(),
        }

    # -- in ------------------------------------------------------------------------------------

    def _on_state(self, sample: zenoh.Sample) -> None:
        """Another daemon's copy of a loop's state: queued for the membership thread. A zenoh
        callback must not wait for the daemons' locks: the lock's holder may be blocked in a put
        to a daemon whose callback waits for its own lock (BLOCK both ways, a deadlock)."""
        if sample.attachment is None:
            raise ValueError(f"state on {sample.key_expr} without its attachment")
        meta = _meta(sample.attachment)
        if meta["daemon"] != self.ctx.daemon_id:  # (REMOTE only, but a copy could come round)
            self._incoming.append((meta, sample.payload.to_bytes()))
            self.wake()

    def incoming(self) -> Iterator[dict]:
        """The metadata of each copy that arrived and is newer than the one kept (now kept)."""
        while self._incoming:
            meta, payload = self._incoming.popleft()
            if self.keep(meta, payload):
                yield meta

    def keep(self, meta: dict, payload: bytes) -> bool:
        """Keep another daemon's copy of a loop's state if it is newer than the one we have."""
        loop = meta["loop"]
        with self._lock:
            old = self._copies.get(loop)
            if old is not None and (old[0]["generation"], old[0]["seq"]) >= (
                meta["generation"],
                meta["seq"],
            ):
                return False
            # an empty payload is a claim: who holds it now; the state is still the one we have
            self._copies[loop] = (meta, payload or (old[1] if old is not None else b""))
            return True

    def holder(self, loop: str, *, live: bool = True) -> str | None:
        """Another daemon that holds the loop, as its latest copy says: a live one (``live``),
        or any."""
        with self._lock:
            copy = self._copies.get(loop)
        if copy is None:
            return None
        d = copy[0].get("daemon")
        held = copy[0].get("held") and d != self.ctx.daemon_id
        return d if held and (not live or self.members.present(d)) else None

    def take(self, loop: str) -> tuple[dict, dict | None] | None:
        """Remove and return the latest copy of the loop: its metadata and its state, if any."""
        with self._lock:
            copy = self._copies.pop(loop, None)
        if copy is None:
            return None
        meta, data = copy
        return meta, msgpack.unpackb(data, raw=False, strict_map_key=False) if data else None

    def forget(self, loop: str) -> None:
        with self._lock:
            self._copies.pop(loop, None)

    def copies(self) -> dict[str, tuple[dict, bytes]]:
        """The latest copy of each loop: its metadata and state bytes (a shallow copy)."""
        with self._lock:
            return dict(self._copies)

    def learn(self, timeout: float = 5.0) -> None:
        """At start: the current states, from the daemons already up."""
        n = 0
        for reply in self.ctx.replies(wire.ALL_STATE, timeout):
            if reply.attachment is None:
                continue
            try:
                meta = _meta(reply.attachment)
            except ValueError as exc:  # pydantic's error is a ValueError too
                self.ctx.log.warning("state_not_learned", key=str(reply.key_expr), reason=str(exc))
                continue
            if meta["daemon"] != self.ctx.daemon_id:
                n += self.keep(meta, reply.payload.to_bytes())
        self.ctx.log.info("states_learned", copies=n)

    def _on_query(self, query: zenoh.Query) -> None:
        """A late joiner asks for the states: the loops we run (fresh), and the copies of loops
        that no live daemon holds."""
        selector = query.key_expr

        def asked(loop: str) -> bool:
            return selector.intersects(zenoh.KeyExpr(wire.state_key(loop)))

        running = [h for h in self.running() if asked(h.loop)]
        with self._lock:
            copies = [
                (loop, meta, data)
                for loop, (meta, data) in self._copies.items()
                if data and asked(loop)
            ]
        orphans = [(meta, data) for loop, meta, data in copies if self.holder(loop) is None]
        for h in running:
            with h.runner.lock:
                if h.runner.closed:
                    continue
                meta, data = self.stamped(h, h.runner.to_state(), True)
            query.reply(wire.state_key(meta["loop"]), data, attachment=msgpack.packb(meta))
        for meta, data in orphans:
            query.reply(wire.state_key(meta["loop"]), data, attachment=msgpack.packb(meta))
