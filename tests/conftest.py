"""Fixtures of the tests; the helpers they use are in ``loopwatch.testing``.

Every session, collector and daemon a fixture makes is closed at teardown, whatever the test did.
"""

from __future__ import annotations

import io
import sys
from pathlib import Path

import pytest
import zenoh

from loopwatch.daemon import Daemon
from loopwatch.daemon.logs import EventLog
from loopwatch.testing import Collector, client_config, free_port, router_config
from loopwatch.testing.secure import Site, make_pki

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def port() -> int:
    """A free loopback port: the test's router (or daemon with an embedded router) listens on it."""
    return free_port()


@pytest.fixture
def client_session():
    """A factory of client sessions of a router on a port, all closed at teardown."""
    sessions: list[zenoh.Session] = []

    def open_client(port: int) -> zenoh.Session:
        s = zenoh.open(client_config(port))
        sessions.append(s)
        return s

    yield open_client
    for s in reversed(sessions):
        s.close()


@pytest.fixture
def router(port):
    """A bare router session (nothing else on it) listening on ``port``."""
    session = zenoh.open(router_config(port))
    yield session
    session.close()


@pytest.fixture
def collect(client_session):
    """A factory of :class:`Collector` subscribers, all undeclared at teardown (before the client
    sessions close)."""
    made: list[Collector] = []

    def collector(session: zenoh.Session, key: str, **kw) -> Collector:
        c = Collector(session, key, **kw)
        made.append(c)
        return c

    yield collector
    for c in reversed(made):
        c.close()


@pytest.fixture
def make_daemon(tmp_path, port):
    """A factory of started daemons, all stopped at teardown. By default a daemon embeds a router
    on ``port``, keeps its state in ``tmp_path/state`` and reads ``tmp_path/registry.yaml`` when
    given its ``text``; ``registry`` names another file, ``conf`` another Zenoh config. Its JSON
    log is kept in memory (unless ``log`` is given) and written out at teardown, so that pytest
    shows it with a failure and a stopping daemon never writes to a capture already closed."""
    made: list[Daemon] = []
    logs: list[io.StringIO] = []

    def start(
        text: str | None = None,
        *,
        registry: Path | None = None,
        conf: zenoh.Config | None = None,
        listen: int | None = None,
        daemon_id: str = "t1",
        **kw,
    ) -> Daemon:
        if text is not None:
            registry = tmp_path / "registry.yaml"
            registry.write_text(text)
        kw.setdefault("state_dir", tmp_path / "state")
        if "log" not in kw:
            logs.append(io.StringIO())
            kw["log"] = EventLog(daemon_id, stream=logs[-1])
        d = Daemon(
            conf or router_config(listen or port), registry=registry, daemon_id=daemon_id, **kw
        )
        made.append(d)
        d.start()
        return d

    yield start
    for d in reversed(made):
        d.stop()
    for log in logs:
        sys.stderr.write(log.getvalue())


@pytest.fixture(scope="session")
def pki(tmp_path_factory) -> dict:
    """The secured site's throw-away PKI and passwords (made once: openssl takes a while)."""
    return make_pki(tmp_path_factory.mktemp("pki"))


@pytest.fixture
def site(pki, tmp_path):
    """The secured site of ``deploy/security``: its router runs in this process, on a free port."""
    s = Site(pki, tmp_path, ROOT / "deploy" / "security")
    router = zenoh.open(s.config("router"))
    try:
        yield s
    finally:
        s.close()
        router.close()
