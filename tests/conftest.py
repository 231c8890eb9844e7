"""Shared helpers for the tests that use real Zenoh sessions on loopback."""

from __future__ import annotations

import json
import socket
import subprocess
import threading
import time

import msgpack
import pytest
import zenoh


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zconf(mode: str, *, listen: int | None = None, connect: int | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{listen}"]))
    if connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{connect}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def wait_for(condition, timeout: float = 10.0, what: str = "condition", interval: float = 0.02):
    """Poll ``condition`` until it returns something truthy; fail after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(interval)


def stop(proc: subprocess.Popen | None, timeout: float = 5.0) -> None:
    """Terminate, then kill if it lingers; always reap and close its pipes."""
    if proc is None:
        return
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=timeout)
    for stream in (proc.stdout, proc.stderr):
        if stream is not None:
            stream.close()


class Collector:
    """A subscriber that keeps every decoded msgpack message with its key."""

    def __init__(self, session: zenoh.Session, key: str):
        self.items: list[tuple[str, dict]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), msgpack.unpackb(sample.payload.to_bytes())))

    def messages(self, **match) -> list[dict]:
        with self._lock:
            return [m for _, m in self.items if all(m.get(k) == v for k, v in match.items())]

    def close(self) -> None:
        self._sub.undeclare()


class StatsLog:
    """Every message on ``loopwatch/loops/**/stats``: (arrival time, loop, daemon, sample times,
    state), for the tests where loops move between daemons."""

    def __init__(self, session: zenoh.Session):
        self.rows: list[tuple[float, str, str, list, str]] = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber("loopwatch/loops/**/stats", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        m = msgpack.unpackb(sample.payload.to_bytes())
        t = m["t"] if isinstance(m["t"], list) else [m["t"]]
        with self.lock:
            self.rows.append((time.monotonic(), m["loop"], m["daemon"], t, m["state"]))

    def of(self, loop: str | None = None, daemon: str | None = None) -> list[tuple]:
        with self.lock:
            return [r for r in self.rows if (loop is None or r[1] == loop) and (daemon is None or r[2] == daemon)]

    def since(self, t0: float) -> list[tuple]:
        with self.lock:
            return [r for r in self.rows if r[0] >= t0]

    def times(self, loop: str) -> list[float]:
        return [t for r in self.of(loop) for t in r[3]]

    def owners(self, t0: float) -> dict[str, set[str]]:
        """The daemons whose stats each loop had since ``t0``."""
        out: dict[str, set[str]] = {}
        for _, loop, daemon, _, _ in self.since(t0):
            out.setdefault(loop, set()).add(daemon)
        return out

    def monitoring(self, t0: float) -> set[str]:
        return {r[1] for r in self.since(t0) if r[4] in ("monitoring", "alarm")}

    def no_sample_twice(self) -> None:
        """Each sample time of each loop is in the stats once: no sample processed by two
        daemons (nor twice by one)."""
        seen: dict[str, dict[float, str]] = {}
        with self.lock:
            rows = list(self.rows)
        for _, loop, daemon, ts, _ in rows:
            mine = seen.setdefault(loop, {})
            for t in ts:
                assert t not in mine, f"{loop}: sample t={t} processed by {mine[t]} and by {daemon}"
                mine[t] = daemon

    def close(self) -> None:
        self.sub.undeclare()


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture
def client_session(request):
    """A factory of client sessions, all closed at teardown."""
    sessions = []

    def open_client(port: int) -> zenoh.Session:
        s = zenoh.open(zconf("client", connect=port))
        sessions.append(s)
        return s

    yield open_client
    for s in sessions:
        s.close()
