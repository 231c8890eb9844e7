"""``loopwatch router``: an embedded Zenoh router, for sites that have no ``zenohd``.

The official router, ``zenohd``, is the production choice wherever it can be installed: it takes
the same JSON5 configuration files (``deploy/zenoh/``) and loads plugins (storage manager, REST),
which a Python session cannot. ``eclipse-zenoh`` from PyPI ships no ``zenohd``, though, and a
zenoh session opened in mode ``router`` is a full router (routing, liveliness, TLS and mTLS,
user/password, access control), so a pip-only site runs this command instead.

* The ``--zenoh-config`` file is applied first, then ``--connect`` and ``--listen``; the mode is
  always ``router``.
* With no ``--listen`` (nor ``LOOPWATCH_ZENOH_LISTEN``) and no ``listen/endpoints`` in the file,
  it listens on ``tcp/127.0.0.1:7447`` only: accepting other hosts is a decision the command line
  or the file states.
* One JSON line on stderr at start (``router_started``: zid, endpoints) and one at stop
  (``router_stopped``); SIGINT and SIGTERM close the session and exit 0.
* Exit codes: 0 after a signal, 2 for a bad configuration (the message names the file and
  zenoh's error), 1 when the session cannot open (an endpoint taken, say).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

import zenoh

from loopwatch.commands.args import DEFAULT_ENDPOINT, add_zenoh_arguments, make_config
from loopwatch.daemon.logs import EventLog

PROG = "loopwatch router"

EPILOG = (
    "Production sites should run the official Zenoh router, zenohd (https://zenoh.io), where it is "
    "available: it reads the same JSON5 files (deploy/zenoh/) and loads plugins, which this command "
    "cannot. This command is for sites without zenohd, e.g. a pip-only install: a zenoh session in "
    "mode router, which routes, authenticates and enforces access control like zenohd. "
    "Without --listen, LOOPWATCH_ZENOH_LISTEN or listen/endpoints in the file it listens on "
    f"{DEFAULT_ENDPOINT} only (this host)."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        f"{p.description}. " if p.description else ""
    ) + "The official zenohd is the production router wherever it is available; see below."
    p.epilog = EPILOG
    add_zenoh_arguments(
        p,
        title="zenoh (the mode is always router)",
        mode=False,
        listen_help="endpoint to listen on, repeatable; without it, the file's listen endpoints, "
        f"else {DEFAULT_ENDPOINT} (loopback only: give e.g. tcp/0.0.0.0:7447 to accept "
        "other hosts)",
        connect_help="endpoint of another router to connect to (an area router to its site "
        "router), repeatable",
    )


def _mode_values(value) -> list[str]:
    """Endpoints as configured: a list, or zenoh's mode-dependent ``{router: [...], ...}``."""
    if isinstance(value, dict):
        value = value.get("router") or []
    return list(value or [])


def _file_sets_listen(conf: zenoh.Config) -> bool:
    return json.loads(conf.get_json("listen/endpoints")) != json.loads(
        zenoh.Config().get_json("listen/endpoints")
    )


def router_config(args: argparse.Namespace) -> zenoh.Config:
    """The router's Config: the file, then ``--connect``/``--listen``, mode router, and the
    loopback default listener when nothing says where to listen."""
    args.mode = "router"
    listen_given = bool(args.listen)
    conf = make_config(args, default_connect=False)
    if not listen_given and not (args.zenoh_config and _file_sets_listen(conf)):
        conf.insert_json5("listen/endpoints", json.dumps([DEFAULT_ENDPOINT]))
    return conf


def _locators(session: zenoh.Session, conf: zenoh.Config) -> list[str] | None:
    """The locators actually listened on, from the router's admin space when the configuration
    enables it (it is off by default); None otherwise."""
    if not json.loads(conf.get_json("adminspace/enabled") or "false"):
        return None
    try:
        for reply in session.get(f"@/{session.zid()}/router", timeout=2.0):
            if reply.ok is not None:
                return list(json.loads(reply.ok.payload.to_string()).get("locators") or [])
    except Exception:  # informative only: never a reason not to route
        return None
    return None


def run(args: argparse.Namespace) -> int:
    if args.zenoh_config:
        try:
            zenoh.Config.from_file(args.zenoh_config)
        except Exception as exc:
            print(
                f"{PROG}: bad zenoh configuration file {args.zenoh_config}: {exc}", file=sys.stderr
            )
            return 2
    try:
        conf = router_config(args)
    except Exception as exc:
        print(
            f"{PROG}: bad zenoh configuration (--listen/--connect or their environment variables): {exc}",
            file=sys.stderr,
        )
        return 2
    zenoh.init_log_from_env_or("error")
    log = EventLog("router")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = zenoh.open(conf)
    except Exception as exc:
        print(f"{PROG}: cannot start: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    started = time.monotonic()
    zid = str(session.zid())
    fields = {
        "zid": zid,
        "mode": "router",
        "config": args.zenoh_config,
        "listen": _mode_values(json.loads(conf.get_json("listen/endpoints"))),
        "connect": _mode_values(json.loads(conf.get_json("connect/endpoints"))),
    }
    locators = _locators(session, conf)
    if locators is not None:
        fields["locators"] = locators
    log.info("router_started", **fields)
    try:
        while not stop.wait(0.2):
            pass
    finally:
        session.close()
        log.info("router_stopped", zid=zid, uptime_s=round(time.monotonic() - started, 3))
    return 0
