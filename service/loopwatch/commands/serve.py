"""``loopwatch serve``: run the monitoring daemon over Zenoh until SIGINT or SIGTERM."""

from __future__ import annotations

import argparse
import json
import re
import secrets
import signal
import sys
import threading
from pathlib import Path

import zenoh
from threadpoolctl import threadpool_limits

from loopwatch.commands.args import (
    DEFAULT_ENDPOINT,
    EnvDefault,
    add_zenoh_arguments,
    make_config,
)
from loopwatch.daemon.daemon import Daemon, DaemonIdInUse, default_daemon_id
from loopwatch.daemon.logs import EventLog
from loopwatch.daemon.ownership import check_shard
from loopwatch.spec.registry import RegistryError


def add_arguments(p: argparse.ArgumentParser) -> None:
    def opt(flag: str, envvar: str, **kw) -> None:
        p.add_argument(flag, action=EnvDefault, envvar=envvar, **kw)

    opt(
        "--registry",
        "LOOPWATCH_REGISTRY",
        metavar="FILE",
        help="YAML registry of loops, watched for changes",
    )
    opt(
        "--state-dir",
        "LOOPWATCH_STATE_DIR",
        default="./loopwatch-state",
        metavar="DIR",
        help="where trained baselines and Zenoh registrations persist",
    )
    opt(
        "--daemon-id",
        "LOOPWATCH_DAEMON_ID",
        help="this daemon's id, [A-Za-z0-9_-]; default the host name and six hex digits of the "
        "Zenoh session id, unique per process",
    )
    opt(
        "--watch-interval",
        "LOOPWATCH_WATCH_INTERVAL",
        type=float,
        default=1.0,
        help="seconds between checks of the registry file",
    )
    opt(
        "--flush-interval",
        "LOOPWATCH_FLUSH_INTERVAL",
        type=float,
        default=5.0,
        help="seconds between flushes of every loop's state (saved and replicated)",
    )
    opt(
        "--flush-samples",
        "LOOPWATCH_FLUSH_SAMPLES",
        type=int,
        default=1000,
        metavar="N",
        help="a loop's state is also flushed at the tick after every N samples (0: only every "
        "--flush-interval); a take-over replays at most this much",
    )
    opt(
        "--history",
        "LOOPWATCH_HISTORY",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="seconds of samples asked of the publishers' caches when a loop is subscribed "
        "(zenoh's advanced subscriber); 0 (default): plain subscribers, as zenoh 1.10's history "
        "query can hold a loop's samples back (docs/guarantees.md)",
    )
    opt(
        "--recover-timeout",
        "LOOPWATCH_RECOVER_TIMEOUT",
        type=float,
        default=1.5,
        metavar="SECONDS",
        help="with plain subscribers, a hole that seq shows (a router restart) is asked of the "
        "publishers' caches (zenoh's advanced publishers), each get waiting this long, three "
        "tries; 0: holes are only counted as lost",
    )
    opt(
        "--shard",
        "LOOPWATCH_SHARD",
        metavar="KEYEXPR",
        help="run only loops whose ids match this key expression (area1/**); they then run only "
        "on daemons of this shard while one is live",
    )
    opt(
        "--settle",
        "LOOPWATCH_SETTLE",
        type=float,
        default=0.5,
        metavar="SECONDS",
        help="how long a starting daemon lets the others see it before it takes unheld loops",
    )
    opt(
        "--ingest-workers",
        "LOOPWATCH_INGEST_WORKERS",
        type=int,
        default=0,
        metavar="N",
        help="0: a callback thread per loop (fastest for a few hundred loops); N > 0: N worker "
        "threads for all loops (thousands of loops)",
    )
    add_zenoh_arguments(p, default_mode=None)


def daemon_config(args: argparse.Namespace) -> zenoh.Config:
    """The daemon embeds a router on :data:`DEFAULT_ENDPOINT` unless told to join others."""
    if args.mode is None and not args.zenoh_config:  # a config file's own mode stands
        args.mode = "client" if args.connect else "router"
    if args.mode != "client" and not args.listen and not args.zenoh_config:
        args.listen = [DEFAULT_ENDPOINT]
    conf = make_config(args)
    if args.mode == "client" and not args.zenoh_config:
        # zenoh's client defaults give up at once when the router is not up yet; a daemon
        # started with its router waits for it (and reconnects forever once connected)
        conf.insert_json5("connect/timeout_ms", "30000")
        conf.insert_json5("connect/exit_on_failure", "false")
    return conf


def one_blas_thread() -> threadpool_limits:
    """Limit numpy's and scipy's BLAS to one thread for the daemon's process (undone by the
    returned object's ``restore_original_limits``).

    The daemon's numerical work is small and runs beside the sample path: an assessment's least
    squares over 3,600 samples gains nothing from a second thread, and OpenBLAS's workers,
    spinning after it, took the other core from the sample path (p99 latency 2.8-4.3 ms with
    the assessments on, 1.1-1.6 ms with one thread: benchmarks/README.md, "Loop assessments").
    """
    return threadpool_limits(1, user_api="blas")


def run(args: argparse.Namespace) -> int:
    if args.daemon_id is not None and not re.fullmatch(r"[A-Za-z0-9_-]+", args.daemon_id):
        print(
            f"loopwatch serve: --daemon-id {args.daemon_id!r} must be [A-Za-z0-9_-]+",
            file=sys.stderr,
        )
        return 2
    try:
        if args.shard:
            check_shard(args.shard)
        if (
            min(
                args.ingest_workers,
                args.settle,
                args.flush_samples,
                args.history,
                args.recover_timeout,
            )
            < 0
        ):
            raise ValueError(
                "--ingest-workers, --settle, --flush-samples, --history and --recover-timeout "
                "must not be negative"
            )
    except ValueError as exc:
        print(f"loopwatch serve: {exc}", file=sys.stderr)
        return 2
    try:
        conf = daemon_config(args)
        zid = json.loads(conf.get_json("id"))  # a config file's own id stands
        if zid is None:
            # zenoh refuses an id with a leading 0, 1 in 16 of random ones: pick the first digit
            zid = secrets.choice("123456789abcdef") + secrets.token_hex(8)[1:]
            conf.insert_json5("id", json.dumps(zid))
    except Exception as exc:
        print(f"loopwatch serve: bad zenoh configuration: {exc}", file=sys.stderr)
        return 2
    if args.daemon_id is None:
        args.daemon_id = default_daemon_id(str(zid))
    log = EventLog(args.daemon_id)
    one_blas_thread()
    daemon = Daemon(
        conf,
        registry=Path(args.registry) if args.registry else None,
        state_dir=Path(args.state_dir),
        daemon_id=args.daemon_id,
        log=log,
        watch_interval=args.watch_interval,
        flush_interval=args.flush_interval,
        shard=args.shard,
        settle=args.settle,
        ingest_workers=args.ingest_workers,
        flush_samples=args.flush_samples,
        history=args.history,
        recover_timeout=args.recover_timeout,
    )
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        daemon.start()
    except RegistryError as exc:
        print(f"loopwatch serve: {exc}", file=sys.stderr)
        return 2
    except DaemonIdInUse as exc:
        print(f"loopwatch serve: {exc}", file=sys.stderr)
        daemon.stop()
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
