"""Loopback endpoints and Zenoh configs: a router and its clients, no multicast scouting."""

from __future__ import annotations

import json
import socket
from typing import TYPE_CHECKING

from loopwatch.testing.waits import wait_for

if TYPE_CHECKING:
    import zenoh

#: every endpoint of the tests, benchmarks and demo is on loopback
HOST = "127.0.0.1"


def free_port() -> int:
    """A TCP port on loopback that was free a moment ago."""
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    """The zenoh endpoint of a loopback TCP port.

    >>> endpoint(7447)
    'tcp/127.0.0.1:7447'
    """
    return f"tcp/{HOST}:{port}"


def zenoh_config(
    mode: str, *, listen: int | None = None, connect: int | None = None
) -> zenoh.Config:
    """A Config in ``mode`` on loopback (listening, connecting or both), no multicast scouting."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps([endpoint(listen)]))
    if connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps([endpoint(connect)]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def router_config(port: int) -> zenoh.Config:
    return zenoh_config("router", listen=port)


def client_config(port: int) -> zenoh.Config:
    return zenoh_config("client", connect=port)


def wait_routed(session: zenoh.Session, key: str, timeout: float = 10.0) -> None:
    """Wait until ``session`` knows of a subscriber on ``key`` (a concrete key): a publisher of its
    own matches. Asked on the router (or on another client of it), this says that a client's new
    subscription has reached the router, so what is put on ``key`` from now on is delivered.
    (Asked on the subscriber's own session it proves nothing: its own subscriber matches at once.)
    """
    pub = session.declare_publisher(key)
    try:
        wait_for(
            lambda: pub.matching_status.matching,
            timeout,
            what=f"a subscriber of {key} at the router",
        )
    finally:
        pub.undeclare()
