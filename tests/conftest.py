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
