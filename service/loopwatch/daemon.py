"""``loopwatch serve``: the daemon, a thin Zenoh shell around one :class:`LoopRunner` per loop.

Threads and guarantees:

* Each loop has its own subscriber, and zenoh-python runs each subscriber's callback on a
  thread of its own, so a loop whose callback is slow delays only that loop. The callback does
  bounded work (decode, one detector step, publish); the one slow step, the fit at the end of
  training, runs on the fit executor while the loop keeps collecting what arrives.
* Every callback catches and counts its own exceptions (zenoh would only log them), and the
  loop goes on with its next message.
* Durable state (trained baseline, alarm state, event counter) is written atomically when it
  changes, and every loop's history is flushed periodically and at shutdown.
* SIGINT and SIGTERM stop the input first, then flush, undeclare and close, well within 5 s.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import signal
import socket
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import msgpack
import zenoh

from . import wire
from .logs import EventLog
from .registry import RegistryError, dump_entry, load_file, load_text, parse_text
from .runner import LoopRunner, Output
from .spec import LoopSpec
from .store import StateStore
from .zconfig import DEFAULT_ENDPOINT, add_zenoh_arguments, make_config

COMMANDS = ("retrain", "ack", "shelve", "unshelve")


def default_daemon_id() -> str:
    return re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname()) or "loopwatch"


class _Loop:
    """A runner and its Zenoh entities."""

    __slots__ = ("runner", "source", "subscriber", "stats_pub", "alarms_pub", "health_pub", "liveliness",
                 "health_last", "flushed")

    def __init__(self, runner: LoopRunner, source: str):
        self.runner = runner
        self.source = source
        self.subscriber = self.stats_pub = self.alarms_pub = self.health_pub = self.liveliness = None
        self.health_last: dict[str, tuple[float, int]] = {}
        self.flushed = -1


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
    """

    def __init__(self, conf: zenoh.Config, *, registry: Path | None, state_dir: Path, daemon_id: str,
                 log: EventLog | None = None, watch_interval: float = 1.0, flush_interval: float = 5.0,
                 max_message_bytes: int = 4 << 20, health_interval: float = 1.0):
        self.conf = conf
        self.registry_path = Path(registry) if registry else None
        self.store = StateStore(state_dir)
        self.daemon_id = daemon_id
        self.log = log or EventLog(daemon_id)
        self.watch_interval = watch_interval
        self.flush_interval = flush_interval
        self.max_message_bytes = max_message_bytes
        self.health_interval = health_interval
        self.loops: dict[str, _Loop] = {}
        self.file_entries: dict[str, LoopSpec] = {}
        self.zenoh_entries: dict[str, LoopSpec] = {}
        self.registry_error: str | None = None
        self.counters = {"callback_errors": 0, "registrations": 0, "registrations_rejected": 0}
        self._lock = threading.RLock()   # the loops dict and the registries
        self._stop = threading.Event()
        self._fits = ThreadPoolExecutor(max_workers=1, thread_name_prefix="loopwatch-fit")
        self._threads: list[threading.Thread] = []
        self._registry_digest: str | None = None
        # group commit of Zenoh registrations: the writer thread saves, then announces
        self._commit = threading.Condition()
        self._commit_dirty = False
        self._commit_events: list[tuple[str, str]] = []
        self._dumps: dict[str, tuple[LoopSpec, dict]] = {}
        self._registry_stat = None
        self.session: zenoh.Session | None = None
        self._entities: list = []
        self.started = time.time()

    # -- lifecycle ------------------------------------------------------------------------------

    def start(self) -> None:
        """Open the session and apply the registry. A bad registry file raises RegistryError
        before anything is declared."""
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
        self._entities = [
            s.liveliness().declare_token(wire.daemon_key(self.daemon_id)),
            s.declare_subscriber(wire.ALL_REGISTRY, self._guard(self._on_registration)),
            s.declare_queryable(wire.ALL_REGISTRY, self._guard(self._on_registry_query)),
            s.declare_queryable(wire.ALL_STATUS, self._guard(self._on_status_query)),
            s.declare_queryable(wire.ALL_COMMANDS, self._guard(self._on_command)),
            s.declare_queryable(f"{wire.daemon_key(self.daemon_id)}/status", self._guard(self._on_daemon_query)),
        ]
        with self._lock:
            for loop, spec in self.file_entries.items():
                self._apply(loop, spec, "file")
            for loop, spec in self.zenoh_entries.items():
                if loop in self.file_entries:
                    self.log.warning("registration_shadowed", loop=loop,
                                     reason="the registry file defines this loop; its entry wins")
                    continue
                self._apply(loop, spec, "zenoh")
        for target, name in ((self._watch, "loopwatch-watch"), (self._flusher, "loopwatch-flush"),
                             (self._registry_writer, "loopwatch-registry")):
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)
        self.log.info("daemon_started", loops=len(self.loops), registry=str(self.registry_path),
                      state_dir=str(self.store.root))

    def stop(self) -> None:
        """Stop input, finish fits, flush state, undeclare everything and close the session."""
        if self._stop.is_set():
            return
        self._stop.set()
        with self._lock:
            loops = list(self.loops.values())
        for h in loops:
            self._undeclare(h.subscriber)
            self._undeclare(h.liveliness)
            h.subscriber = h.liveliness = None
        self._fits.shutdown(wait=True, cancel_futures=True)
        for h in loops:
            self._save(h)
        for h in loops:
            for ent in (h.stats_pub, h.alarms_pub, h.health_pub):
                self._undeclare(ent)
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
        it on the loop's events unless ``announce`` is False (the caller announces it later)."""
        with self._lock:
            old = self.loops.get(loop)
            if spec is None:
                if old is None:
                    return "absent"
                self._retire(old)
                del self.loops[loop]
                self.store.delete_loop(loop)
                if announce:
                    self._event(loop, "unregistered")
                return "unregistered"
            if old is not None and old.runner.spec == spec:
                old.source = source
                return "unchanged"
            if old is not None:
                self._retire(old)
                saved = old.runner.to_state()
            else:
                try:
                    saved = self.store.load_loop(loop)
                except ValueError as exc:
                    self.log.error("state_unreadable", loop=loop, reason=str(exc))
                    saved = None
            runner = LoopRunner(spec, self.daemon_id, saved)
            h = _Loop(runner, source)
            s = self.session
            h.stats_pub = self._publisher(wire.stats_key(loop))
            # zenoh-python runs each subscriber's callback on a Python thread of its own. That
            # costs about 1 ms to declare and a thread per loop, but the alternative (the callback
            # on zenoh's receive thread, indirect=False) caps a session at about 100k messages/s
            # here, against about 500k: measured in benchmarks/README.md.
            h.subscriber = s.declare_subscriber(spec.samples, self._sample_callback(h))
            if spec.quality.liveliness:
                h.liveliness = s.liveliness().declare_subscriber(
                    spec.quality.liveliness, self._guard(self._liveliness_callback(h)), history=True)
            self.loops[loop] = h
            if runner.outbox:
                # alarm events persisted but perhaps not published before a crash: again, same ids
                self._send_alarms(h, list(runner.outbox))
            what = "replaced" if old is not None else "registered"
            if announce:
                self._event(loop, what)
            self.log.info(f"loop_{what}", loop=loop, source=source, samples=spec.samples, state=runner.state)
            if runner.state == "fitting":   # restored mid-commissioning with complete training data
                self._fits.submit(self._fit, h)
            return what

    def _publisher(self, key: str):
        # BLOCK, not zenoh's default DROP: nothing the daemon computed is silently lost. A
        # subscriber that cannot keep up slows the loops it subscribes to instead.
        return self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)

    def _liveliness_callback(self, h: _Loop):
        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._publish(h, h.runner.publisher_gone())
        on_token.__name__ = "liveliness"
        return on_token

    def _retire(self, h: _Loop) -> None:
        self._undeclare(h.subscriber)
        self._undeclare(h.liveliness)
        h.subscriber = h.liveliness = None
        self._publish(h, h.runner.close())
        for ent in (h.stats_pub, h.alarms_pub, h.health_pub):
            self._undeclare(ent)

    def _sample_callback(self, h: _Loop):
        runner = h.runner
        feed, fast = runner.feed, runner.fast_single
        decode = wire.decode_samples
        unpack = msgpack.unpackb
        limit = self.max_message_bytes
        stats_put = h.stats_pub.put
        encode = wire.encode
        publish = self._publish

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                payload = sample.payload.to_bytes()
                if len(payload) > limit:
                    self._bad_input(h, "too_large", f"{len(payload)} bytes, limit {limit}")
                    return
                # The hot path: a map of exactly three finite floats t, u, y. Anything else, or
                # anything the runner does not take as it is, goes the general way.
                try:
                    d = unpack(payload)
                except Exception:
                    d = None
                if type(d) is dict and len(d) == 3:
                    t, u, y = d.get("t"), d.get("u"), d.get("y")
                    if type(t) is float and type(u) is float and type(y) is float and (t + u + y) * 0.0 == 0.0:
                        out = fast(t, u, y)
                        if out.__class__ is bytes:
                            stats_put(out)
                            return
                        if out is not None:
                            publish(h, out)
                            return
                try:
                    block = decode(payload)
                except wire.WireError as exc:
                    self._bad_input(h, exc.reason, exc.detail)
                    return
                out = feed(block)
                if out.alarms or out.events or out.health or out.fit or out.persist:
                    publish(h, out)
                elif out.stats is not None:
                    stats_put(encode(out.stats))
            except Exception as exc:
                self.counters["callback_errors"] += 1
                self.log.error("sample_callback_failed", loop=runner.loop, reason=f"{type(exc).__name__}: {exc}")
        return on_sample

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
            h.flushed = -1   # the emptied outbox goes to disk with the next flush

    def _health(self, h: _Loop, message: dict) -> None:
        """Publish a health message, at most once a second per kind for each loop, so that a
        broken publisher cannot flood the key; the counts are in the status all the same."""
        now = time.monotonic()
        kind = (message["event"], message.get("reason"))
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

    def _save(self, h: _Loop) -> None:
        try:
            state = h.runner.to_state()
            self.store.save_loop(h.runner.loop, state)
            h.flushed = state["counters"]["samples"]
        except Exception as exc:
            self.log.error("state_write_failed", loop=h.runner.loop, reason=f"{type(exc).__name__}: {exc}")

    def _event(self, loop: str, event: str, reason: str | None = None) -> None:
        self.session.put(wire.events_key(loop), wire.encode(
            {"loop": loop, "daemon": self.daemon_id, "event": event, "reason": reason}),
            congestion_control=zenoh.CongestionControl.BLOCK)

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
                    self._event(loop, "rejected", f"the daemon could not persist the registration: {exc}")
                continue
            for loop, outcome in events:
                self._event(loop, outcome)

    def _on_registry_query(self, query: zenoh.Query) -> None:
        selector = query.key_expr
        with self._lock:
            items = [(loop, h.source, h.runner.spec) for loop, h in self.loops.items()]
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
            for h in self.loops.values():
                states[h.runner.state] = states.get(h.runner.state, 0) + 1
            reply = {"daemon": self.daemon_id, "loops": len(self.loops), "states": states,
                     "registry": str(self.registry_path), "registry_error": self.registry_error,
                     "counters": dict(self.counters), "started": self.started}
        query.reply(query.key_expr, wire.encode(reply))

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
                if self.loops.get(loop) and self.loops[loop].source == "file":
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
                for h in loops:
                    if h.runner.counters["samples"] != h.flushed:
                        self._save(h)


# -- command line ---------------------------------------------------------------------------------------

def add_arguments(p: argparse.ArgumentParser) -> None:
    env = os.environ.get
    p.add_argument("--registry", default=env("LOOPWATCH_REGISTRY"), metavar="FILE",
                   help="YAML registry of loops, watched for changes [env LOOPWATCH_REGISTRY]")
    p.add_argument("--state-dir", default=env("LOOPWATCH_STATE_DIR", "./loopwatch-state"), metavar="DIR",
                   help="where trained baselines and Zenoh registrations persist [env LOOPWATCH_STATE_DIR]")
    p.add_argument("--daemon-id", default=env("LOOPWATCH_DAEMON_ID", default_daemon_id()),
                   help="this daemon's id, [A-Za-z0-9_-] [env LOOPWATCH_DAEMON_ID]")
    p.add_argument("--watch-interval", type=float, default=float(env("LOOPWATCH_WATCH_INTERVAL", "1.0")),
                   help="seconds between checks of the registry file [env LOOPWATCH_WATCH_INTERVAL]")
    p.add_argument("--flush-interval", type=float, default=float(env("LOOPWATCH_FLUSH_INTERVAL", "5.0")),
                   help="seconds between flushes of every loop's state [env LOOPWATCH_FLUSH_INTERVAL]")
    add_zenoh_arguments(p, default_mode=None)


def daemon_config(args: argparse.Namespace) -> zenoh.Config:
    """The daemon embeds a router on :data:`DEFAULT_ENDPOINT` unless told to join others."""
    if args.mode is None and not args.zenoh_config:   # a config file's own mode stands
        args.mode = "client" if args.connect or os.environ.get("LOOPWATCH_ZENOH_CONNECT") else "router"
    if args.mode != "client" and not args.listen and not os.environ.get("LOOPWATCH_ZENOH_LISTEN") \
            and not args.zenoh_config:
        args.listen = [DEFAULT_ENDPOINT]
    conf = make_config(args)
    if args.mode == "client" and not args.zenoh_config:
        # zenoh's client defaults give up at once when the router is not up yet; a daemon
        # started with its router waits for it (and reconnects forever once connected)
        conf.insert_json5("connect/timeout_ms", "30000")
        conf.insert_json5("connect/exit_on_failure", "false")
    return conf


def run(args: argparse.Namespace) -> int:
    if not re.fullmatch(r"[A-Za-z0-9_-]+", args.daemon_id or ""):
        print(f"loopwatch serve: --daemon-id {args.daemon_id!r} must be [A-Za-z0-9_-]+", file=sys.stderr)
        return 2
    log = EventLog(args.daemon_id)
    try:
        conf = daemon_config(args)
    except Exception as exc:
        print(f"loopwatch serve: bad zenoh configuration: {exc}", file=sys.stderr)
        return 2
    daemon = Daemon(conf, registry=Path(args.registry) if args.registry else None, state_dir=Path(args.state_dir),
                    daemon_id=args.daemon_id, log=log, watch_interval=args.watch_interval,
                    flush_interval=args.flush_interval)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        daemon.start()
    except RegistryError as exc:
        print(f"loopwatch serve: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:
        print(f"loopwatch serve: cannot start: {type(exc).__name__}: {exc}", file=sys.stderr)
        daemon.stop()
        return 1
    try:
        while not stop.wait(0.2):
            pass
    finally:
        daemon.stop()
    return 0
