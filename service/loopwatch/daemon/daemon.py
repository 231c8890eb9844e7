"""The daemon: one Zenoh session and the collaborators that share it.

* :class:`~loopwatch.daemon.ingest.Ingest`: the loops' subscribers and the sample path.
* :class:`~loopwatch.daemon.publishing.Publishing`: stats, alarms, events and health out.
* :class:`~loopwatch.daemon.fitter.Fitter`: training off the sample path.
* :class:`~loopwatch.daemon.replication.Replication`: each loop's state saved and replicated,
  and the other daemons' copies.
* :class:`~loopwatch.daemon.membership.Members`: the live daemons, and the thread that
  re-places the loops when they change.
* :class:`~loopwatch.daemon.placement.Placement`: which loops run here; start, hand-over.
* :class:`~loopwatch.daemon.registry.Registry`: the watched file and the Zenoh registrations.
* :class:`~loopwatch.daemon.queryables.Queryables`: status, commands, the daemon's status.
* :class:`~loopwatch.daemon.flusher.Flusher`: timers and periodic saves.
* :class:`~loopwatch.daemon.assessing.Assessing`: the loop assessments, off the sample path.

SIGINT and SIGTERM (``loopwatch serve``) stop the input first, then hand the loops over, flush,
undeclare and close, well within 5 s.
"""

from __future__ import annotations

import json
import re
import socket
import time
from pathlib import Path
from types import TracebackType
from typing import Any

import zenoh

from loopwatch import wire
from loopwatch.daemon.assessing import Assessing
from loopwatch.daemon.fitter import Fitter
from loopwatch.daemon.flusher import Flusher
from loopwatch.daemon.handle import LoopHandle
from loopwatch.daemon.ingest import Ingest
from loopwatch.daemon.logs import EventLog
from loopwatch.daemon.membership import Members
from loopwatch.daemon.ownership import check_shard
from loopwatch.daemon.placement import Placement
from loopwatch.daemon.publishing import Publishing
from loopwatch.daemon.queryables import Queryables
from loopwatch.daemon.registry import Registry
from loopwatch.daemon.replication import Replication
from loopwatch.daemon.shell import Context
from loopwatch.daemon.store import StateStore
from loopwatch.spec import LoopSpec


class DaemonIdInUse(RuntimeError):
    """Another live daemon has this daemon's id: two daemons would claim the same loops."""


def default_daemon_id(zid: str) -> str:
    """The host name and the first six hex digits of the Zenoh session id: unique per process, so
    that several daemons on one host (one per core) never share an id."""
    host = re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname()) or "loopwatch"
    return f"{host}-{zid[:6]}"


def _setting(conf: zenoh.Config, key: str, default: Any) -> Any:
    """The value the config gives ``key``, or ``default`` where it has none (zenoh's own)."""
    try:
        return json.loads(conf.get_json(key))
    except Exception:
        return default


class Daemon:
    """The monitoring daemon; a context manager, as a Zenoh session is::

        with Daemon(conf, registry=Path("plant.yaml"), state_dir=state, daemon_id="d1") as daemon:
            stop.wait()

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
    flush_samples
        A loop's state is also saved and replicated at the one-second tick after every
        ``flush_samples`` samples (0: only every ``flush_interval``).
    history
        Seconds of samples asked of the publishers' caches on subscribing (zenoh's advanced
        subscriber, which also counts what never came); 0: plain subscribers. Off by default:
        with zenoh 1.10 the history query can hold a loop's samples back for good
        (docs/guarantees.md); a take-over replays from the standby's kept input either way.
    recover_timeout
        With plain subscribers: seconds each get of the publishers' caches waits for the
        samples of a hole that ``seq`` shows (a router restart); 0: holes are only counted.
    """

    def __init__(
        self,
        conf: zenoh.Config,
        *,
        registry: Path | None,
        state_dir: Path,
        daemon_id: str,
        log: EventLog | None = None,
        watch_interval: float = 1.0,
        flush_interval: float = 5.0,
        max_message_bytes: int = 4 << 20,
        health_interval: float = 1.0,
        shard: str | None = None,
        settle: float = 0.5,
        ingest_workers: int = 0,
        flush_samples: int = 1000,
        history: float = 0.0,
        recover_timeout: float = 1.5,
    ):
        self.conf = conf
        self.daemon_id = daemon_id
        self.shard = check_shard(shard) if shard else None
        self.settle = settle
        self.log = log or EventLog(daemon_id)
        self.ctx = ctx = Context(daemon_id, self.log)
        self.store = store = StateStore(state_dir)
        # the link lease, in seconds, and its keep-alives (zenoh's defaults: 10 s, 4 a lease)
        lease = float(_setting(conf, "transport/link/tx/lease", None) or 10_000) / 1000.0
        keep_alives = int(_setting(conf, "transport/link/tx/keep_alive", None) or 4)
        self.members = Members(
            ctx,
            self.shard,
            client=_setting(conf, "mode", "peer") == "client",
            lease=lease,
            keep_alive=lease / keep_alives,
        )
        self.replication = Replication(ctx, store, self.members, wake=self.members.wake)
        self.fitter = Fitter(ctx, publish=lambda h, out: self.publishing.publish(h, out))
        self.publishing = Publishing(
            ctx,
            save=self.replication.save,
            fit=self.fitter.submit,
            declared=ingest_workers == 0,
            health_interval=health_interval,
        )
        self.ingest = Ingest(
            ctx,
            self.publishing,
            workers=ingest_workers,
            max_message_bytes=max_message_bytes,
            recovery=history > 0,
            history=history,
            recover_timeout=recover_timeout,
        )
        self.placement = Placement(
            ctx,
            store,
            ingest=self.ingest,
            publishing=self.publishing,
            replication=self.replication,
            members=self.members,
            fitter=self.fitter,
        )
        self.members.placement, self.members.replication = self.placement, self.replication
        self.registry = Registry(
            ctx,
            store,
            self.placement,
            self.members,
            path=Path(registry) if registry else None,
            watch_interval=watch_interval,
        )
        self.queryables = Queryables(
            ctx,
            placement=self.placement,
            publishing=self.publishing,
            members=self.members,
            registry=self.registry,
            shard=self.shard,
        )
        self.flusher = Flusher(
            ctx,
            store,
            placement=self.placement,
            publishing=self.publishing,
            replication=self.replication,
            interval=flush_interval,
            samples=flush_samples,
        )
        self.assessing = Assessing(ctx, placement=self.placement, publishing=self.publishing)
        self.session: zenoh.Session | None = None
        self._started = self._stopped = False

    # -- views (tests, status) -----------------------------------------------------------------

    @property
    def counters(self) -> dict[str, int]:
        return self.ctx.counters

    @property
    def loops(self) -> dict[str, LoopHandle]:
        """The loops this daemon runs now (a copy)."""
        return {h.loop: h for h in self.placement.handles()}

    @property
    def applied(self) -> dict[str, tuple[LoopSpec, str]]:
        """Every registered loop: its spec and source (a copy)."""
        return self.placement.registered()

    @property
    def replicas(self) -> dict[str, tuple[dict, bytes]]:
        """Other daemons' latest copy of each loop: metadata and state bytes (a copy)."""
        return self.replication.copies()

    # -- lifecycle -----------------------------------------------------------------------------

    def __enter__(self) -> Daemon:
        self.start()
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    def start(self) -> None:
        """Open the session, learn the other daemons and the replicated states, apply the registry,
        declare the token, settle, then take this daemon's loops. A bad registry file raises
        RegistryError before anything is declared."""
        self.registry.load()
        self.session = self.ctx.session = zenoh.open(self.conf)
        self._started = True
        for part in (self.ingest, self.queryables, self.replication, self.members, self.registry):
            part.start()
        self.replication.learn()
        self.registry.learn()
        deadline = time.monotonic() + max(1.0, self.settle)
        while self.members.pending and time.monotonic() < deadline:  # the others' shards
            time.sleep(0.01)
        if self.members.twin_alive():
            raise DaemonIdInUse(
                f"daemon id {self.daemon_id!r} is already alive (its liveliness token "
                f"{wire.daemon_key(self.daemon_id)} is present): give each daemon its own "
                f"--daemon-id, or leave the option out for a unique one"
            )
        self.registry.apply_all()
        self.members.declare()
        self.ctx.stopping.wait(self.settle)
        self.placement.open_claims()
        self.flusher.start()
        self.assessing.start()
        self.registry.run_threads()
        counts = self.placement.counts()
        self.log.info(
            "daemon_started",
            loops=counts["loops"],
            registered=counts["registered"],
            daemons=sorted(self.members.shards),
            shard=self.shard,
            registry=str(self.registry.path),
            state_dir=str(self.store.root),
        )

    def stop(self) -> None:
        """Stop input, finish fits, hand the loops over (their final states published), flush,
        undeclare everything and close the session."""
        if self._stopped or not self._started:
            self._stopped = True
            return
        self._stopped = True
        self.ctx.stopping.set()
        loops = self.placement.stop()
        self.ingest.stop()
        self.fitter.stop()
        # released, not cleared: the alarm state goes on with the loop's next owner; one sync
        self.flusher.save(loops, final=True)
        self.placement.close(loops)
        self.members.withdraw()  # after the final states, which the next owners start from
        for part in (self.registry, self.members, self.replication, self.queryables):
            part.stop()
        self.ctx.join()
        if self.session is not None:
            self.session.close()
        self.log.info("daemon_stopped", loops=len(loops))
