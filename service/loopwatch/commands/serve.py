"""``loopwatch serve``: run the monitoring daemon over Zenoh until SIGINT or SIGTERM."""

from __future__ import annotations

import argparse
import os
import re
import signal
import sys
import threading
from pathlib import Path

import zenoh

from loopwatch.daemon.daemon import Daemon, default_daemon_id
from loopwatch.daemon.logs import EventLog
from loopwatch.daemon.ownership import check_shard
from loopwatch.daemon.zconfig import DEFAULT_ENDPOINT, add_zenoh_arguments, make_config
from loopwatch.spec.registry import RegistryError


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
    p.add_argument("--shard", default=env("LOOPWATCH_SHARD"), metavar="KEYEXPR",
                   help="run only loops whose ids match this key expression (area1/**); they then run only "
                        "on daemons of this shard while one is live [env LOOPWATCH_SHARD]")
    p.add_argument("--settle", type=float, default=float(env("LOOPWATCH_SETTLE", "0.5")), metavar="SECONDS",
                   help="how long a starting daemon lets the others see it before it takes unheld loops "
                        "[env LOOPWATCH_SETTLE]")
    p.add_argument("--ingest-workers", type=int, default=int(env("LOOPWATCH_INGEST_WORKERS", "0")), metavar="N",
                   help="0: a callback thread per loop (fastest for a few hundred loops); N > 0: N worker "
                        "threads for all loops (thousands of loops) [env LOOPWATCH_INGEST_WORKERS]")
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
    try:
        if args.shard:
            check_shard(args.shard)
        if args.ingest_workers < 0 or args.settle < 0:
            raise ValueError("--ingest-workers and --settle must not be negative")
    except ValueError as exc:
        print(f"loopwatch serve: {exc}", file=sys.stderr)
        return 2
    log = EventLog(args.daemon_id)
    try:
        conf = daemon_config(args)
    except Exception as exc:
        print(f"loopwatch serve: bad zenoh configuration: {exc}", file=sys.stderr)
        return 2
    daemon = Daemon(conf, registry=Path(args.registry) if args.registry else None, state_dir=Path(args.state_dir),
                    daemon_id=args.daemon_id, log=log, watch_interval=args.watch_interval,
                    flush_interval=args.flush_interval, shard=args.shard, settle=args.settle,
                    ingest_workers=args.ingest_workers)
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
