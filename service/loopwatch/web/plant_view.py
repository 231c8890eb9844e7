"""What the web server knows of the plant, kept up to date over Zenoh.

:class:`PlantView` subscribes to every loop's stats, alarms, events and health, and asks the
status queryable (``loopwatch/status/**``) every ``refresh`` seconds and after each command
event. It keeps, per loop, the latest status map with the live fields of the stats laid over it
(``state``, ``t``, ``statistic``, ``severity``), a short history of the statistic and its band
for the chart, the ISA-18.2 detail of its alarms and its last health reports; and, for the
plant, the times alarms were raised (the alarm rate). Everything it holds is bounded.

Listeners (the server-sent event hub) are told of each alarm transition and command event
as it arrives, on the Zenoh callback thread: they must not block.
"""

from __future__ import annotations

import math
import threading
import time
from array import array
from collections import deque
from collections.abc import Callable
from urllib.parse import urlencode

import zenoh

from loopwatch import wire
from loopwatch.core.window import band_severity
from loopwatch.web.alarm_list import isa_state, rate_per_10_minutes

TESTS = ("variance", "mean")
#: a test.method cusum loop's tests: added to a loop's alarms when its messages name them
CUSUM_TESTS = ("mean_up", "mean_down", "variance_up", "variance_down")
_NO_ALARM = {"active": False, "acknowledged": False, "shelved_until": None}
#: state order of the "state" sort: what needs an operator first
STATE_ORDER = {"alarm": 0, "failed": 1, "fitting": 2, "training": 3, "monitoring": 4}
SORTS = ("rank", "severity", "state")
COMMANDS = ("ack", "shelve", "unshelve")


class CommandFailed(RuntimeError):
    """A command the daemon refused (its error reply), or that no daemon answered."""

    def __init__(self, message: str, *, answered: bool):
        super().__init__(message)
        self.answered = answered


class History:
    """The statistic's largest value and its band per bucket of sample time, for the last
    ``points`` buckets: a ring of four float arrays (about 32 bytes a point).

    >>> h = History(points=3, bucket_s=10.0)
    >>> for t, s in [(0, 1.0), (5, 3.0), (12, 2.0), (25, 4.0), (31, 5.0)]:
    ...     h.add(t, s, 0.5, 6.0)
    >>> h.series()["t"], h.series()["statistic"]
    ([10.0, 20.0, 30.0], [2.0, 4.0, 5.0])
    """

    __slots__ = ("points", "bucket_s", "_t", "_s", "_lo", "_hi", "_n", "_head")

    def __init__(self, points: int, bucket_s: float):
        self.points, self.bucket_s = points, bucket_s
        self._t, self._s = array("d", bytes(8 * points)), array("d", bytes(8 * points))
        self._lo, self._hi = array("d", bytes(8 * points)), array("d", bytes(8 * points))
        self._n = self._head = 0

    def add(self, t: float, statistic: float, lower: float | None, upper: float | None) -> None:
        bucket = math.floor(t / self.bucket_s) * self.bucket_s
        last = (self._head - 1) % self.points
        if self._n and self._t[last] == bucket:
            if statistic > self._s[last]:
                self._s[last] = statistic
            return
        if self._n and bucket < self._t[last]:
            return  # a sample older than the newest bucket (replay after a handover): drawn already
        i = self._head
        self._t[i], self._s[i] = bucket, statistic
        self._lo[i] = math.nan if lower is None else lower
        self._hi[i] = math.nan if upper is None else upper
        self._head = (i + 1) % self.points
        self._n = min(self._n + 1, self.points)

    def series(self) -> dict[str, list]:
        start = (self._head - self._n) % self.points
        idx = [(start + k) % self.points for k in range(self._n)]

        def col(a: array) -> list:
            return [None if math.isnan(a[i]) else a[i] for i in idx]

        return {
            "t": col(self._t),
            "statistic": col(self._s),
            "lower": col(self._lo),
            "upper": col(self._hi),
        }


class _Loop:
    __slots__ = (
        "loop",
        "status",
        "daemon",
        "state",
        "t",
        "statistic",
        "lower",
        "upper",
        "alarms",
        "history",
        "health",
        "events",
        "seen",
    )

    def __init__(self, loop: str, points: int, bucket_s: float):
        self.loop = loop
        self.status: dict | None = None
        self.daemon: str | None = None
        self.state: str | None = None
        self.t = self.statistic = self.lower = self.upper = None
        self.alarms: dict[str, dict] = {
            t: {"active": False, "acknowledged": False, "shelved_until": None} for t in TESTS
        }
        self.history = History(points, bucket_s)
        self.health: deque = deque(maxlen=20)
        self.events: deque = deque(maxlen=20)
        self.seen = time.time()

    def severity(self) -> float | None:
        if self.statistic is None or self.lower is None or self.upper is None:
            return (self.status or {}).get("severity")
        return band_severity(self.statistic, self.lower, self.upper)

    def view(self) -> dict:
        """The status map with the live fields over it."""
        out = (
            dict(self.status) if self.status else {"loop": self.loop, "params": {}, "counters": {}}
        )
        out.update(
            loop=self.loop,
            daemon=self.daemon or out.get("daemon"),
            state=self.state or out.get("state"),
            severity=self.severity(),
            alarms={t: d["active"] for t, d in self.alarms.items()},
            alarm_detail={t: dict(d) for t, d in self.alarms.items()},
        )
        if self.t is not None:
            out["t"], out["statistic"] = self.t, self.statistic
        if self.lower is not None:
            out["lower"], out["upper"] = self.lower, self.upper
        return out


def area_matches(area: str | None, loop: str) -> bool:
    """Whether ``loop`` lies in ``area``: a loop-id prefix (``area1``, ``site1/area2``) or a key
    expression (``area1/**``, ``*/fic*``).

    >>> area_matches("area1", "area1/fic101"), area_matches("area1", "area10/x")
    (True, False)
    >>> area_matches("*/fic101", "area2/fic101"), area_matches(None, "x")
    (True, True)
    """
    if not area:
        return True
    area = area.strip("/")
    if "*" in area or "$" in area:
        return zenoh.KeyExpr(area).intersects(zenoh.KeyExpr(loop))
    return loop == area or loop.startswith(area + "/")


def _sort_key(sort: str):
    """The key of a loop in ``sort`` order: a tuple of plain values ending with the loop id."""

    def severity(h: _Loop) -> float:
        s = h.severity()
        return -s if isinstance(s, (int, float)) and math.isfinite(s) else math.inf

    if sort == "severity":
        return lambda h: (severity(h), h.loop)
    if sort == "state":
        return lambda h: (
            STATE_ORDER.get(h.state or (h.status or {}).get("state"), 9),
            severity(h),
            h.loop,
        )
    # the protocol's order with several daemons: each daemon's rank, then severity
    return lambda h: ((h.status or {}).get("rank") or 1 << 30, severity(h), h.loop)


class PlantView:
    """The plant as the pages and ``/metrics`` see it; ``start`` opens the Zenoh session,
    ``stop`` closes it. Public methods are safe from any thread."""

    APPLY_CHUNK = 200

    def __init__(
        self,
        conf: zenoh.Config,
        *,
        refresh: float = 5.0,
        history_points: int = 240,
        history_bucket: float = 60.0,
        query_timeout: float = 5.0,
        alarm_times: int = 10_000,
        rank_every: float = 0.25,
    ):
        if refresh <= 0 or history_points < 2 or history_bucket <= 0 or query_timeout <= 0:
            raise ValueError(
                "refresh, history_bucket and query_timeout must be > 0 and history_points >= 2"
            )
        self.conf = conf
        self.refresh, self.query_timeout, self.rank_every = refresh, query_timeout, rank_every
        self.history_points, self.history_bucket = history_points, history_bucket
        self._lock = threading.Lock()
        self._loops: dict[str, _Loop] = {}
        self._raised_at: deque[float] = deque(maxlen=alarm_times)
        self._listeners: list[Callable[[str, dict], None]] = []
        self._pending: set[str] = set()
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._session: zenoh.Session | None = None
        self._bulk: zenoh.Session | None = None
        self._subs: list = []
        self._thread: threading.Thread | None = None
        self._sorted: dict[str, tuple[int, float, list[str]]] = {}
        self.version = 0
        self.polled_at: float | None = None
        self.counters = {
            "stats": 0,
            "alarms": 0,
            "events": 0,
            "health": 0,
            "status_replies": 0,
            "undecodable": 0,
            "status_errors": 0,
        }

    # -- life ------------------------------------------------------------------------------------

    def start(self) -> None:
        # two sessions, two links: the bulk (every loop's stats, the status replies of the whole
        # plant) can fill its link's queues without delaying an alarm, an event or a command
        self._bulk = zenoh.open(self.conf)
        try:
            self._session = zenoh.open(self.conf)
        except Exception:
            self._bulk.close()
            self._bulk = None
            raise
        s = self._session
        self._subs = [
            self._bulk.declare_subscriber(
                f"{wire.PREFIX}/loops/**/stats", self._guard(self._on_stats)
            ),
            s.declare_subscriber(wire.ALL_ALARMS, self._guard(self._on_alarm)),
            s.declare_subscriber(wire.ALL_EVENTS, self._guard(self._on_event)),
            s.declare_subscriber(wire.ALL_HEALTH, self._guard(self._on_health)),
        ]
        self._thread = threading.Thread(
            target=self._poller, name="loopwatch-web-status", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        self._stopping.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=self.query_timeout + 2)
        for sub in self._subs:
            sub.undeclare()
        self._subs = []
        for session in (self._session, self._bulk):
            if session is not None:
                session.close()
        self._session = self._bulk = None

    def listen(self, callback: Callable[[str, dict], None]) -> Callable[[], None]:
        """Call ``callback(kind, data)`` on each alarm transition (``alarm``) and command or
        registry event (``event``); returns the function that stops it."""
        with self._lock:
            self._listeners.append(callback)

        def remove() -> None:
            with self._lock:
                if callback in self._listeners:
                    self._listeners.remove(callback)

        return remove

    def poll_now(self) -> None:
        """Ask the status of every loop now rather than at the next refresh."""
        with self._lock:
            self._pending.add("**")
        self._wake.set()

    # -- what the pages read ---------------------------------------------------------------------

    def ranking(
        self, *, area: str | None = None, sort: str = "rank", offset: int = 0, limit: int = 50
    ) -> tuple[int, list[dict]]:
        """(how many loops match, the page of their status maps in ``sort`` order)."""
        if sort not in SORTS:
            raise ValueError(f"sort={sort!r}: use one of {', '.join(SORTS)}")
        if offset < 0 or limit < 1:
            raise ValueError(f"offset={offset} must be >= 0 and limit={limit} >= 1")
        order = self._order(sort)
        if area:
            order = [loop for loop in order if area_matches(area, loop)]
        with self._lock:
            rows = [
                h.view() for loop in order[offset : offset + limit] if (h := self._loops.get(loop))
            ]
        return len(order), rows

    def _order(self, sort: str) -> list[str]:
        """Every loop id in ``sort`` order: made again when the plant changed, at most every
        ``rank_every`` seconds (at 10,000 loops the stats change it 10,000 times a second)."""
        now = time.monotonic()
        with self._lock:
            version = self.version
            cached = self._sorted.get(sort)
            if cached is not None and (cached[0] == version or now - cached[1] < self.rank_every):
                return cached[2]
            key = _sort_key(sort)
            keys = [key(h) for h in self._loops.values()]
        keys.sort()  # outside the lock: the callbacks go on meanwhile
        order = [k[-1] for k in keys]
        with self._lock:
            self._sorted[sort] = (version, now, order)
        return order

    def areas(self) -> list[dict]:
        """Per first chunk of the loop ids: how many loops, in alarm, per state."""
        out: dict[str, dict] = {}
        with self._lock:
            for h in self._loops.values():
                name = h.loop.split("/", 1)[0]
                a = out.setdefault(name, {"area": name, "loops": 0, "alarms": 0, "states": {}})
                a["loops"] += 1
                a["alarms"] += any(d["active"] for d in h.alarms.values())
                state = h.state or (h.status or {}).get("state") or "unknown"
                a["states"][state] = a["states"].get(state, 0) + 1
        return sorted(out.values(), key=lambda a: a["area"])

    def loop(self, loop: str) -> dict | None:
        """One loop's view with its history, alarms, health and events; None if unknown."""
        with self._lock:
            h = self._loops.get(loop)
            if h is None:
                return None
            view = h.view()
            view["history"] = h.history.series()
            view["health"] = list(h.health)
            view["events"] = list(h.events)
        view["alarm_list"] = self._alarm_rows([view], time.time())
        return view

    def views(self) -> list[dict]:
        """Every loop's view, unordered (for ``/metrics``), made in chunks under the lock."""
        with self._lock:
            handles = list(self._loops.values())
        out = []
        for start in range(0, len(handles), self.APPLY_CHUNK):
            with self._lock:
                out += [h.view() for h in handles[start : start + self.APPLY_CHUNK]]
        return out

    def alarms(self) -> dict:
        """The alarm list (ISA-18.2 states) and the plant's alarm rate per 10 minutes."""
        now = time.time()
        with self._lock:
            views = [
                h.view()
                for h in self._loops.values()
                if any(d["active"] or d["shelved_until"] for d in h.alarms.values())
            ]
            raised = list(self._raised_at)
        rows = self._alarm_rows(views, now)
        counts = {
            s: sum(1 for r in rows if r["state"] == s)
            for s in ("unacknowledged", "acknowledged", "shelved")
        }
        return {
            "alarms": rows,
            "counts": counts,
            "rate": rate_per_10_minutes(raised, now),
            "now": now,
        }

    @staticmethod
    def _alarm_rows(views: list[dict], now: float) -> list[dict]:
        rows = []
        for v in views:
            for test, d in v["alarm_detail"].items():
                state = isa_state(d, now)
                if state is not None:
                    rows.append(
                        {
                            "loop": v["loop"],
                            "test": test,
                            "state": state,
                            "daemon": v.get("daemon"),
                            "active": d["active"],
                            "acknowledged": d["acknowledged"],
                            "shelved_until": d["shelved_until"],
                            "raised_t": d.get("raised_t"),
                            "raised_at": d.get("raised_at"),
                            "event_id": d.get("event_id"),
                            "statistic": d.get("statistic"),
                            "upper": d.get("upper"),
                        }
                    )
        order = {"unacknowledged": 0, "acknowledged": 1, "shelved": 2}
        rows.sort(key=lambda r: (order[r["state"]], -(r["raised_at"] or 0.0), r["loop"], r["test"]))
        return rows

    def summary(self) -> dict:
        """What the event stream's ``tick`` carries: enough for a page to know whether to refetch."""
        with self._lock:
            states: dict[str, int] = {}
            active = 0
            for h in self._loops.values():
                st = h.state or "unknown"
                states[st] = states.get(st, 0) + 1
                active += sum(d["active"] for d in h.alarms.values())
            return {
                "version": self.version,
                "loops": len(self._loops),
                "states": states,
                "active_alarms": active,
                "polled_at": self.polled_at,
            }

    # -- commands ----------------------------------------------------------------------------------

    def command(self, loop: str, command: str, params: dict[str, str]) -> dict:
        """Send ``loopwatch/command/<loop>/<command>?params`` and return the daemon's reply;
        :class:`CommandFailed` for an error reply or when no daemon answered."""
        if command not in COMMANDS:
            raise ValueError(f"unknown command {command!r}: use one of {', '.join(COMMANDS)}")
        session = self._session
        if session is None:
            raise CommandFailed("the web server is not connected to Zenoh", answered=False)
        selector = wire.command_key(loop, command)
        if params:
            selector += "?" + urlencode(params).replace("&", ";")
        for reply in session.get(selector, timeout=self.query_timeout):
            if reply.ok is not None:
                out = wire.decode(reply.ok.payload.to_bytes())
                self._refresh(loop)
                return out
            raise CommandFailed(reply.err.payload.to_string(), answered=True)
        raise CommandFailed(
            f"no daemon answered {command} on {loop!r} within {self.query_timeout:g} s "
            "(no daemon runs it, or access control refused the query)",
            answered=False,
        )

    # -- zenoh callbacks ---------------------------------------------------------------------------

    def _guard(self, fn):
        def callback(sample: zenoh.Sample) -> None:
            try:
                fn(wire.decode(sample.payload.to_bytes()))
            except (wire.WireError, KeyError, TypeError, ValueError):
                self.counters["undecodable"] += 1

        return callback

    def _handle(self, loop: str) -> _Loop:
        h = self._loops.get(loop)
        if h is None:
            h = self._loops[loop] = _Loop(loop, self.history_points, self.history_bucket)
        return h

    def _on_stats(self, m: dict) -> None:
        t, stat = m["t"], m["statistic"]
        lower, upper = m.get("lower"), m.get("upper")
        with self._lock:
            self.counters["stats"] += 1
            h = self._handle(m["loop"])
            h.daemon, h.state, h.lower, h.upper, h.seen = (
                m["daemon"],
                m["state"],
                lower,
                upper,
                time.time(),
            )
            if isinstance(t, list):
                for tk, sk in zip(t, stat):
                    if sk is not None:
                        h.history.add(tk, sk, lower, upper)
                t, stat = t[-1], stat[-1]
            elif stat is not None:
                h.history.add(t, stat, lower, upper)
            h.t, h.statistic = t, stat
            self.version += 1

    def _on_alarm(self, m: dict) -> None:
        now = time.time()
        with self._lock:
            self.counters["alarms"] += 1
            h = self._handle(m["loop"])
            d = h.alarms.setdefault(m["test"], dict(_NO_ALARM))
            if m["kind"] == "raised":
                d.update(
                    active=True,
                    acknowledged=False,
                    raised_t=m["t"],
                    raised_at=now,
                    event_id=m["event_id"],
                    statistic=m.get("statistic"),
                    upper=m.get("upper"),
                )
                self._raised_at.append(now)
            else:
                d.update(active=False, acknowledged=False, cleared_at=now)
            h.daemon = m.get("daemon", h.daemon)
            self.version += 1
            listeners = list(self._listeners)
        data = {**m, "state": isa_state(d, now), "received": now}
        for fn in listeners:
            fn("alarm", data)

    def _on_event(self, m: dict) -> None:
        now = time.time()
        event, reason = m["event"], m.get("reason") or ""
        with self._lock:
            self.counters["events"] += 1
            if event == "unregistered":
                self._loops.pop(m["loop"], None)
            else:
                h = self._handle(m["loop"])
                h.events.append({**m, "received": now})
                named = reason.split(" until ")[0].split(",")
                tests = [t for t in named if t in TESTS or t in CUSUM_TESTS]
                for t in tests:
                    h.alarms.setdefault(t, dict(_NO_ALARM))
                if event == "acknowledged":
                    for t in tests:
                        h.alarms[t]["acknowledged"] = True
                elif event == "shelved":
                    until = float(reason.rpartition(" until ")[2]) if " until " in reason else None
                    for t in tests:
                        h.alarms[t]["shelved_until"] = until
                elif event == "unshelved":
                    for t in tests:
                        h.alarms[t]["shelved_until"] = None
            self.version += 1
            listeners = list(self._listeners)
        if event in (
            "acknowledged",
            "shelved",
            "unshelved",
            "trained",
            "training_extended",
            "retraining",
            "registered",
        ):
            self._refresh(m["loop"])
        for fn in listeners:
            fn("event", {**m, "received": now})

    def _on_health(self, m: dict) -> None:
        with self._lock:
            self.counters["health"] += 1
            self._handle(m["loop"]).health.append({**m, "received": time.time()})

    # -- the status queryable ------------------------------------------------------------------------

    def _refresh(self, loop: str) -> None:
        with self._lock:
            self._pending.add(loop)
        self._wake.set()

    def _poller(self) -> None:
        next_full = 0.0
        while not self._stopping.is_set():
            self._wake.wait(max(0.0, next_full - time.monotonic()))
            self._wake.clear()
            if self._stopping.is_set():
                return
            with self._lock:
                pending, self._pending = self._pending, set()
            if time.monotonic() >= next_full or "**" in pending:
                self._query(wire.ALL_STATUS, full=True)
                next_full = time.monotonic() + self.refresh
            else:
                for loop in pending:
                    self._query(wire.status_key(loop), full=False)

    def _query(self, selector: str, *, full: bool) -> None:
        session = self._bulk
        if session is None:
            return
        raw: list[bytes] = []
        # a channel that holds the whole plant's replies: the link's receiver never waits for us
        channel = zenoh.handlers.FifoChannel(max(1024, 2 * len(self._loops)))
        try:
            for reply in session.get(selector, channel, timeout=self.query_timeout):
                if reply.ok is None:
                    self.counters["status_errors"] += 1
                else:
                    raw.append(reply.ok.payload.to_bytes())
        except zenoh.ZError:
            self.counters["status_errors"] += 1
            return
        now = time.time()
        answered: set[str] = set()
        # decoded and applied in chunks, the GIL handed on between them: an alarm's callback
        # waits for one chunk at most, never for the whole plant's status
        for start in range(0, len(raw), self.APPLY_CHUNK):
            got = []
            for payload in raw[start : start + self.APPLY_CHUNK]:
                try:
                    got.append(wire.decode(payload))
                except wire.WireError:
                    self.counters["undecodable"] += 1
            with self._lock:
                for status in got:
                    self._apply_status(status, now)
                    answered.add(status["loop"])
                self.version += 1
            time.sleep(0)
        with self._lock:
            self.counters["status_replies"] += len(answered)
            if full:
                # a loop no daemon answered for and with no stats lately is gone
                for loop in [
                    k
                    for k, h in self._loops.items()
                    if k not in answered and now - h.seen > 3 * self.refresh
                ]:
                    del self._loops[loop]
                self.polled_at = now
            self.version += 1

    def _apply_status(self, status: dict, now: float) -> None:
        h = self._handle(status["loop"])
        h.status, h.seen = status, now
        h.daemon = status.get("daemon", h.daemon)
        if h.t is None or (status.get("t") is not None and status["t"] >= h.t):
            h.state = status.get("state")
        for test, d in (status.get("alarm_detail") or {}).items():
            if test in CUSUM_TESTS:
                h.alarms.setdefault(test, dict(_NO_ALARM))
            if test in h.alarms:
                h.alarms[test].update(
                    active=bool(d.get("active")),
                    acknowledged=bool(d.get("acknowledged")),
                    shelved_until=d.get("shelved_until"),
                )
        th = (status.get("params") or {}).get("thresholds") or {}
        if h.lower is None and "lower" in th:
            h.lower, h.upper = th["lower"], th["upper"]
