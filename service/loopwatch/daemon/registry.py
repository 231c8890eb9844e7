"""The registry as the daemon keeps it: the watched YAML file and the registrations over Zenoh.

A loop the file defines wins over a Zenoh registration of the same id. Zenoh registrations are
persisted in the state directory by a writer thread that gathers a burst of them into one write
(group commit), and each is announced on the loop's events once it is on disk.
"""

from __future__ import annotations

import hashlib
import json
import threading
from pathlib import Path
from typing import Any

import zenoh

from loopwatch import wire
from loopwatch.daemon.membership import Members
from loopwatch.daemon.placement import Placement
from loopwatch.daemon.shell import Collaborator, Context
from loopwatch.daemon.store import StateStore
from loopwatch.spec import LoopSpec
from loopwatch.spec.registry import (
    RegistryError,
    dump_entry,
    load_file,
    load_text,
    parse_entry,
    parse_text,
)


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class Registry(Collaborator):
    """The file's entries and the Zenoh registrations, applied to the placement.

    Its lock is the outermost of the daemon's (applying a loop takes the placement's).
    """

    def __init__(
        self,
        ctx: Context,
        store: StateStore,
        placement: Placement,
        members: Members,
        *,
        path: Path | None,
        watch_interval: float = 1.0,
    ):
        self.ctx = ctx
        self.store = store
        self.placement = placement
        self.members = members
        self.path = path
        self.watch_interval = watch_interval
        self.error: str | None = None  # why the file's last change was not applied
        self.digest: str | None = None
        self._lock = threading.RLock()
        self._file: dict[str, LoopSpec] = {}
        self._zenoh: dict[str, LoopSpec] = {}
        self._stat: tuple[int, int] | None = None
        self._commit = threading.Condition()
        self._dirty = False
        self._announce: list[tuple[str, str | None]] = []
        self._dumps: dict[str, tuple[LoopSpec, dict]] = {}
        self._entities: list[Any] = []

    # -- lifecycle -----------------------------------------------------------------------------

    def load(self) -> None:
        """Read the file and the persisted registrations; a bad file raises RegistryError before
        anything is declared."""
        if self.path is not None:
            self._file = load_file(self.path)
            self.digest = _digest(self.path.read_bytes())
            self._stat = self._stat_now()
        for loop, entry in self.store.load_registry().items():
            try:
                self._zenoh[loop] = LoopSpec.model_validate(entry)
            except Exception as exc:  # a persisted entry that no longer validates is reported
                self.ctx.log.error("persisted_registration_invalid", loop=loop, reason=str(exc))

    def start(self) -> None:
        s = self.ctx.session
        assert s is not None
        guard = self.ctx.guard
        self._entities = [
            s.declare_subscriber(wire.ALL_REGISTRY, guard(self._on_registration)),
            s.declare_queryable(wire.ALL_REGISTRY, guard(self._on_query)),
        ]

    def apply_all(self) -> None:
        """Apply every entry (claims are still closed: this only subscribes, for the loops that
        are ours but held by another daemon, before that daemon can see us and hand them over)."""
        with self._lock:
            for loop, spec in self._file.items():
                self.placement.apply(loop, spec, "file")
            for loop, spec in self._zenoh.items():
                if loop in self._file:
                    self.ctx.log.warning(
                        "registration_shadowed",
                        loop=loop,
                        reason="the registry file defines this loop; its entry wins",
                    )
                    continue
                self.placement.apply(loop, spec, "zenoh")

    def run_threads(self) -> None:
        self.ctx.thread(self._watch, "loopwatch-watch")
        self.ctx.thread(self._writer, "loopwatch-registry")

    def stop(self) -> None:
        for ent in reversed(self._entities):
            self.ctx.undeclare(ent)
        with self._commit:
            self._commit.notify_all()

    # -- Zenoh registrations -------------------------------------------------------------------

    def _on_registration(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            loop = wire.loop_of(key, "registry")
        except ValueError as exc:
            self.ctx.log.warning("registration_rejected", key=key, reason=str(exc))
            return
        self.ctx.counters["registrations"] += 1
        with self._lock:
            if loop in self._file:
                return self._reject(
                    loop,
                    f"loop {loop!r} is defined in the registry file "
                    f"{self.path}; edit the file instead",
                )
            if sample.kind == zenoh.SampleKind.DELETE:
                if loop not in self._zenoh:
                    return self._reject(loop, f"loop {loop!r} is not registered")
                del self._zenoh[loop]
                what = self.placement.apply(loop, None, "zenoh", announce=False)
            else:
                try:
                    spec = parse_text(
                        sample.payload.to_string(), f"registration on {key}", loop_id=loop
                    )
                except (RegistryError, UnicodeDecodeError) as exc:
                    return self._reject(loop, str(exc))
                self._zenoh[loop] = spec
                what = self.placement.apply(loop, spec, "zenoh", announce=False)
            self._persist(loop, what)

    def _reject(self, loop: str, reason: str) -> None:
        self.ctx.counters["registrations_rejected"] += 1
        self.ctx.log.warning("registration_rejected", loop=loop, reason=reason)
        if self.members.mine(loop):  # every daemon hears the registration; the owner answers
            self.ctx.event(loop, "rejected", reason)

    def _persist(self, loop: str | None = None, outcome: str | None = None) -> None:
        """Ask the writer to save the Zenoh registrations; ``outcome`` is announced on the loop's
        events once they are on disk."""
        with self._commit:
            self._dirty = True
            if loop is not None:
                self._announce.append((loop, outcome))
            self._commit.notify()

    def _writer(self) -> None:
        stopping = self.ctx.stopping
        while True:
            with self._commit:
                while not self._dirty and not stopping.is_set():
                    self._commit.wait(0.5)
                if not self._dirty:
                    return
            # registrations come in bursts: gather what arrives in the next moment into one write
            stopping.wait(0.05)
            with self._commit:
                self._dirty = False
                events, self._announce = self._announce, []
            # the registry's lock is taken after the commit lock is released: registrations take
            # them in the other order
            with self._lock:
                # dumps are cached per entry object: a burst dumps each entry once
                cached = self._dumps
                self._dumps = {
                    k: cached[k]
                    if k in cached and cached[k][0] is v
                    else (v, v.model_dump(mode="json"))
                    for k, v in self._zenoh.items()
                }
                snapshot = {k: dump for k, (_, dump) in self._dumps.items()}
            try:
                self.store.save_registry(snapshot)
            except Exception as exc:
                self.ctx.log.error("registry_write_failed", reason=f"{type(exc).__name__}: {exc}")
                for loop, _ in events:
                    self.ctx.event(
                        loop,
                        "rejected",
                        f"daemon {self.ctx.daemon_id} could not persist the registration: {exc}",
                    )
                continue
            for loop, outcome in events:
                if outcome is not None and self.members.mine(loop):
                    self.ctx.event(loop, outcome)

    def _on_query(self, query: zenoh.Query) -> None:
        """Each loop's entry from its owner; with ``?zenoh``, every Zenoh registration this daemon
        has (a starting daemon asks the others so)."""
        selector = query.key_expr
        every = query.parameters is not None and "zenoh" in dict(query.parameters)
        if every:
            with self._lock:
                items = [(loop, "zenoh", spec) for loop, spec in self._zenoh.items()]
        else:
            items = [
                (loop, source, spec)
                for loop, (spec, source) in self.placement.registered().items()
                if self.members.mine(loop)
            ]
        for loop, source, spec in items:
            key = wire.registry_key(loop)
            if selector.intersects(zenoh.KeyExpr(key)):
                query.reply(key, json.dumps({**dump_entry(spec), "source": source}))

    def learn(self, timeout: float = 5.0) -> None:
        """At start: the Zenoh registrations that the daemons already up have, and this one
        missed while it was down (or never had). Its own persisted ones stay; a loop
        unregistered while it was down comes back with them (``docs/guarantees.md``)."""
        learned = 0
        for reply in self.ctx.replies(f"{wire.ALL_REGISTRY}?zenoh", timeout):
            key = str(reply.key_expr)
            try:
                loop = wire.loop_of(key, "registry")
                entry = json.loads(reply.payload.to_string())
                entry.pop("source", None)
                spec = parse_entry(entry, f"registration from a daemon on {key}", loop_id=loop)
            except (ValueError, RegistryError) as exc:
                self.ctx.log.warning("registration_not_learned", key=key, reason=str(exc))
                continue
            with self._lock:
                if loop not in self._zenoh and loop not in self._file:
                    self._zenoh[loop] = spec
                    learned += 1
        if learned:
            self._persist()
        self.ctx.log.info("registrations_learned", entries=learned)

    # -- the file ------------------------------------------------------------------------------

    def _stat_now(self) -> tuple[int, int] | None:
        assert self.path is not None
        try:
            st = self.path.stat()
            return st.st_mtime_ns, st.st_size
        except FileNotFoundError:
            return None

    def _watch(self) -> None:
        while not self.ctx.stopping.wait(self.watch_interval):
            if self.path is None:
                continue
            try:
                self.check()
            except Exception as exc:
                self.ctx.log.error("registry_watch_failed", reason=f"{type(exc).__name__}: {exc}")

    def check(self) -> None:
        """Apply the registry file if it changed; a bad file changes nothing and is reported."""
        if self.path is None:
            return
        stat = self._stat_now()
        if stat == self._stat:
            return
        self._stat = stat
        try:
            data = self.path.read_bytes()
        except OSError as exc:
            self.error = f"{self.path}: cannot be read ({exc.strerror})"
            self.ctx.log.error("registry_invalid", reason=self.error)
            return
        digest = _digest(data)
        if digest == self.digest:
            return
        try:
            entries = load_text(data.decode("utf-8", errors="replace"), str(self.path))
        except RegistryError as exc:
            self.error = str(exc)
            self.ctx.log.error(
                "registry_invalid", reason=self.error, action="running loops kept as they were"
            )
            return
        self.digest = digest
        self.error = None
        with self._lock:
            changed = []
            registered = self.placement.registered()
            for loop in set(self._file) - set(entries):
                if registered.get(loop, (None, None))[1] == "file":
                    changed.append((loop, self.placement.apply(loop, None, "file")))
            for loop, spec in entries.items():
                if loop in self._zenoh:
                    del self._zenoh[loop]
                    self._persist()
                    self.ctx.log.warning(
                        "registration_shadowed",
                        loop=loop,
                        reason="the registry file now defines this loop; its entry wins",
                    )
                what = self.placement.apply(loop, spec, "file")
                if what != "unchanged":
                    changed.append((loop, what))
            self._file = entries
        self.ctx.log.info("registry_reloaded", loops=len(entries), changes=len(changed))
