"""The daemon's queryables: the loops' status (the "bad actors" ranking), the operators'
commands, and the daemon's own status."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import zenoh

from loopwatch import wire
from loopwatch.daemon.shell import Collaborator, Context

if TYPE_CHECKING:
    from loopwatch.daemon.membership import Members
    from loopwatch.daemon.placement import Placement
    from loopwatch.daemon.publishing import Publishing
    from loopwatch.daemon.registry import Registry

COMMANDS = ("retrain", "ack", "shelve", "unshelve")


def badness(status: dict) -> tuple[float, float, float]:
    """A loop's place in the "bad actors" list, worst first: the change test's severity while
    the statistic is outside its band (in band widths; 0 inside it or before the first window),
    then the assessments' score (:func:`loopwatch.assess.score`, 0 to 4: stiction index,
    oscillating, time in manual, saturation), then the severity itself (the loops nearest their
    band's edge first, those without a decision last). The change alarm comes first: it is the
    monitor's own finding, and band widths and the score have no common unit."""
    severity = status["severity"]
    assessed = status.get("assessments")
    return (
        -(max(severity, 0.0) if severity is not None else 0.0),
        -(assessed["score"] if assessed else 0.0),
        -severity if severity is not None else float("inf"),
    )


def rank(statuses: list[dict]) -> list[dict]:
    """The "bad actors" order (:func:`badness`); ranks from 1."""
    statuses.sort(key=badness)
    for i, status in enumerate(statuses, start=1):
        status["rank"] = i
    return statuses


class Queryables(Collaborator):
    """Answers ``loopwatch/status/**``, ``loopwatch/command/**`` and the daemon's status key.
    It holds no structure of its own: each answer reads the collaborators' views."""

    def __init__(
        self,
        ctx: Context,
        *,
        placement: Placement,
        publishing: Publishing,
        members: Members,
        registry: Registry,
        shard: str | None,
    ):
        self.ctx = ctx
        self.placement = placement
        self.publishing = publishing
        self.members = members
        self.registry = registry
        self.shard = shard
        self.started = time.time()
        self._entities: list[Any] = []

    def start(self) -> None:
        s = self.ctx.session
        assert s is not None
        guard = self.ctx.guard
        self._entities = [
            s.declare_queryable(
                f"{wire.daemon_key(self.ctx.daemon_id)}/status", guard(self._on_daemon)
            ),
            s.declare_queryable(wire.ALL_STATUS, guard(self._on_status)),
            s.declare_queryable(wire.ALL_COMMANDS, guard(self._on_command)),
        ]

    def stop(self) -> None:
        for ent in reversed(self._entities):
            self.ctx.undeclare(ent)

    def _on_status(self, query: zenoh.Query) -> None:
        selector = query.key_expr
        handles = [
            h
            for h in self.placement.handles()
            if selector.intersects(zenoh.KeyExpr(wire.status_key(h.loop)))
        ]
        for status in rank([h.runner.status() for h in handles]):
            query.reply(wire.status_key(status["loop"]), wire.encode(status))

    def _on_command(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        loop, _, command = key[len(f"{wire.PREFIX}/command/") :].rpartition("/")
        if command not in COMMANDS:
            query.reply_err(
                f"unknown command {command!r} in {key!r}: use one of {', '.join(COMMANDS)}"
            )
            return
        h = self.placement.handle(loop)
        if h is None and loop in self.placement.registered():
            return  # the daemon that runs it answers
        if h is None:
            query.reply_err(f"loop {loop!r} is not registered on daemon {self.ctx.daemon_id!r}")
            return
        params = dict(query.parameters) if query.parameters else {}
        try:
            with h.runner.lock:
                out, reply = h.runner.command(command, params)
                self.publishing.publish(h, out)
        except ValueError as exc:
            query.reply_err(f"{command} on {loop!r}: {exc}")
            return
        self.ctx.log.info(f"loop_{command}", loop=loop, params=params)
        query.reply(
            key,
            wire.encode({"loop": loop, "command": command, "daemon": self.ctx.daemon_id, **reply}),
        )

    def _on_daemon(self, query: zenoh.Query) -> None:
        states: dict[str, int] = {}
        samples = tested = 0
        for h in self.placement.handles():
            states[h.runner.state] = states.get(h.runner.state, 0) + 1
            samples += h.runner.counters["samples"]
            tested += h.runner.counters["tested"]
        reply = {
            "daemon": self.ctx.daemon_id,
            **self.placement.counts(),
            "states": states,
            "shard": self.shard,
            "samples": samples,
            "tested": tested,
            "daemons": sorted(self.members.shards),
            "registry": str(self.registry.path),
            "registry_digest": self.registry.digest,
            "registry_error": self.registry.error,
            "counters": dict(self.ctx.counters),
            "started": self.started,
        }
        query.reply(query.key_expr, wire.encode(reply))
