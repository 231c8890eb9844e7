"""What every collaborator of the daemon shares: the lifecycle contract and the session's context.

A :class:`Collaborator` owns one concern of the daemon (ingest, publishing, placement, ...), its
own structures and the lock over them. The :class:`~loopwatch.daemon.daemon.Daemon` starts them
in order once the session is open and stops them in reverse order. Locks are taken in one order
only, from the outside in: registry, placement, replication, membership (see
``docs/architecture.md``); a collaborator never calls out while it holds a lock of its own that
comes later in that order.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import zenoh

from loopwatch import wire
from loopwatch.daemon.logs import EventLog

# every put of the daemon: BLOCK (nothing computed is silently lost), and REMOTE (nothing in the
# daemon's own session subscribes to its outputs)
BLOCK, REMOTE = zenoh.CongestionControl.BLOCK, zenoh.Locality.REMOTE


class Collaborator:
    """One concern of the daemon, with an explicit start and stop.

    ``start`` runs once the session is open and the collaborators it calls are built; ``stop``
    runs once, in the reverse order of the starts, and must return within a few seconds: it
    ends the collaborator's threads and undeclares what it declared. Both default to nothing.
    """

    def start(self) -> None:
        """Declare the collaborator's Zenoh entities and start its threads."""

    def stop(self) -> None:
        """End the collaborator's threads and undeclare its entities (bounded in time)."""


class Context:
    """The daemon's identity, session, log, counters and stop flag, shared by its collaborators."""

    def __init__(self, daemon_id: str, log: EventLog):
        self.daemon_id = daemon_id
        self.log = log
        self.session: zenoh.Session | None = None
        self.stopping = threading.Event()
        self.counters = {
            "callback_errors": 0,
            "registrations": 0,
            "registrations_rejected": 0,
            "taken_over": 0,
            "handed_over": 0,
            "conflicts": 0,
            "replayed": 0,
            "recovered": 0,
        }
        self._threads: list[threading.Thread] = []

    def thread(self, target: Callable[..., None], name: str, *args: Any) -> threading.Thread:
        th = threading.Thread(target=target, name=name, args=args, daemon=True)
        th.start()
        self._threads.append(th)
        return th

    def join(self, prefix: str = "", timeout: float = 2.0) -> None:
        """Wait (bounded) for the threads whose names start with ``prefix``."""
        for th in self._threads:
            if th.name.startswith(prefix):
                th.join(timeout=timeout)

    def failed(self, what: str, exc: BaseException, **fields: Any) -> None:
        """Count and log an exception that a thread or callback caught so as to go on."""
        self.counters["callback_errors"] += 1
        self.log.error(what, reason=f"{type(exc).__name__}: {exc}", **fields)

    def guard(self, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        """Wrap a callback: its exceptions are counted and logged, never lost in zenoh's logger."""

        def callback(arg: Any) -> None:
            try:
                fn(arg)
            except Exception as exc:
                self.failed("callback_failed", exc, callback=fn.__name__)

        return callback

    def undeclare(self, entity: Any) -> None:
        if entity is None:
            return
        try:
            entity.undeclare()
        except Exception as exc:  # shutting down: note it and go on with the rest
            self.log.warning("undeclare_failed", reason=str(exc))

    def put(self, key: str, payload: bytes, **options: Any) -> None:
        assert self.session is not None
        self.session.put(
            key, payload, congestion_control=BLOCK, allowed_destination=REMOTE, **options
        )

    def event(self, loop: str, event: str, reason: str | None = None) -> None:
        """A loop event (``docs/protocol.md``) on ``loopwatch/loops/<loop>/events``."""
        self.put(
            wire.events_key(loop),
            wire.encode({"loop": loop, "daemon": self.daemon_id, "event": event, "reason": reason}),
        )

    def replies(self, selector: str, timeout: float):
        """The good replies of the other daemons, every one (no consolidation); a failed query
        is logged and ends the replies (the daemon went away meanwhile, or the session closes)."""
        assert self.session is not None
        try:
            for reply in self.session.get(
                selector,
                timeout=timeout,
                consolidation=zenoh.ConsolidationMode.NONE,
                allowed_destination=REMOTE,
            ):
                if reply.ok is not None:
                    yield reply.ok
        except Exception as exc:
            self.log.warning(
                "daemon_query_failed", selector=selector, reason=f"{type(exc).__name__}: {exc}"
            )

    def ask(self, selector: str, timeout: float = 1.0) -> dict | None:
        """The first good reply of another daemon, decoded."""
        for reply in self.replies(selector, timeout):
            return wire.decode(reply.payload.to_bytes())
        return None
