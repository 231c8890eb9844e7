"""Publishing: what a runner's :class:`~loopwatch.monitor.runner.Output` asks for goes out.

Stats, alarms, loop events and health messages, in that order of concern: alarm events are
persisted (in the runner's outbox) before they go out, health messages are rate-limited per
loop and kind, and every put is BLOCK, so that nothing computed is silently lost.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import zenoh

from loopwatch import wire
from loopwatch.daemon.shell import BLOCK, REMOTE, Collaborator, Context

if TYPE_CHECKING:
    from loopwatch.daemon.handle import LoopHandle
    from loopwatch.monitor.runner import Output

# the health events that are a warning in the daemon's log; the others are information
_WARNINGS = ("rejected", "stale", "frozen", "sample_loss", "gap")


class KeyPut:
    """A publisher that is not declared: ``session.put`` on its key. A declared publisher costs
    zenoh memory per loop that thousands of loops feel (``benchmarks/README.md``)."""

    __slots__ = ("session", "key")

    def __init__(self, session: zenoh.Session, key: str):
        self.session, self.key = session, key

    def put(self, payload: bytes) -> None:
        # REMOTE: a put that may also deliver locally matches every local subscriber (one a loop)
        self.session.put(self.key, payload, congestion_control=BLOCK, allowed_destination=REMOTE)

    def undeclare(self) -> None:
        pass


class Publishing(Collaborator):
    """Puts a loop's outputs on its keys.

    Parameters
    ----------
    save
        Persists and replicates a loop's state (:meth:`Replication.save`).
    fit
        Runs a loop's fit off the sample path (:meth:`Fitter.submit`).
    declared
        Declare a publisher per loop and key (fewer loops, a little faster), or put on the key.
    health_interval
        Seconds between two health messages of one kind for one loop.
    """

    def __init__(
        self,
        ctx: Context,
        *,
        save: Callable[[LoopHandle], None],
        fit: Callable[[LoopHandle], None],
        declared: bool = True,
        health_interval: float = 1.0,
    ):
        self.ctx = ctx
        self.save = save
        self.fit = fit
        self.declared = declared
        self.health_interval = health_interval

    def publisher(self, key: str) -> Any:
        session = self.ctx.session
        assert session is not None
        if not self.declared:
            return KeyPut(session, key)
        return session.declare_publisher(key, congestion_control=BLOCK, allowed_destination=REMOTE)

    def open(self, h: LoopHandle) -> None:
        h.stats_pub = self.publisher(wire.stats_key(h.loop))

    def close(self, h: LoopHandle) -> None:
        for ent in (h.stats_pub, h.alarms_pub, h.health_pub):
            self.ctx.undeclare(ent)

    def publish(self, h: LoopHandle, out: Output, *, stats: bool = True) -> None:
        loop = h.loop
        if out.persist or out.alarms:
            # alarm events are in the runner's outbox: persisted before they go out, so that a
            # crash in between re-publishes them (same event_id) instead of losing them
            self.save(h)
        # events first: a consumer hears "trained" before the alarms of the backlog it enables
        for event in out.events:
            self.ctx.event(loop, event["event"], event.get("reason"))
        if stats and out.stats is not None:
            h.stats_pub.put(wire.encode(out.stats))
        for backlog in out.backlog:
            h.stats_pub.put(wire.encode(backlog))
        for health in out.health:
            self.health(h, health)
        self.alarms(h, out.alarms)
        if out.fit and not self.ctx.stopping.is_set():
            self.fit(h)

    def alarms(self, h: LoopHandle, alarms: list[dict]) -> None:
        if not alarms:
            return
        if h.alarms_pub is None:
            h.alarms_pub = self.publisher(wire.alarms_key(h.loop))  # rare: declared on first use
        for alarm in alarms:
            h.alarms_pub.put(wire.encode(alarm))
            self.ctx.log.info(
                f"alarm_{alarm['kind']}",
                loop=h.loop,
                test=alarm["test"],
                event_id=alarm["event_id"],
                t=alarm["t"],
                statistic=alarm["statistic"],
            )
        h.runner.published([a["event_id"] for a in alarms])
        # the emptied outbox goes to disk and to the other daemons at once: a daemon that takes
        # the loop over must not publish these again
        self.save(h)

    def health(self, h: LoopHandle, message: dict) -> None:
        """Publish a health message, at most once per ``health_interval`` for each loop and kind,
        so that a broken publisher cannot flood the key; the counts are in the status anyway."""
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
            h.health_pub = self.publisher(wire.health_key(h.loop))  # rare: declared on first use
        h.health_pub.put(wire.encode({**message, "suppressed": suppressed}))
        level = "warning" if kind[0] in _WARNINGS else "info"
        getattr(self.ctx.log, level)(
            f"quality_{kind[0]}",
            loop=h.loop,
            reason=kind[1],
            t=message.get("t"),
            detail=message.get("detail"),
            suppressed=suppressed,
        )
