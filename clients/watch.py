"""loopwatch-watch: print the daemon's alarm transitions (and, with --events, loop events and health).

One line per event, for example::

    2026-12-13T12:00:01Z RAISED variance area1/dcmotor1 t=8023.0 S=614.07 band=[402.45, 610.65] id=area1/dcmotor1#1

or one JSON object per line with ``--json`` (the message, plus ``received`` and ``key``).
Alarms are deduplicated by ``event_id``, since the protocol delivers them at least once.
``--count N`` exits after N printed lines, ``--timeout S`` after S seconds; the exit status is 0
when at least ``--count`` lines were printed (or no count was asked for), else 1.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import sys
import threading
import time
from collections import OrderedDict
from datetime import datetime, timezone

import zenoh

from clients.common import command, positive, stop_on_signals, usage_error
from loopwatch import wire
from loopwatch.commands.args import add_zenoh_arguments, make_config

PROG = "loopwatch-watch"
ALL_HEALTH = wire.health_key("**")

# how many event ids are remembered for deduplication
_SEEN_MAX = 100_000


def _now() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def _num(v, fmt: str = ".2f") -> str:
    if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
        return format(v, fmt)
    return "-"


def _t(v) -> str:
    if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
        return repr(round(float(v), 6))
    return "-"


def format_line(key: str, msg: dict, received: str) -> str:
    """The human-readable line of one alarm, event or health message."""
    loop = msg.get("loop", "?")
    if key.endswith("/alarms"):
        return (
            f"{received} {str(msg.get('kind', '?')).upper()} {msg.get('test', '?')} {loop} "
            f"t={_t(msg.get('t'))} S={_num(msg.get('statistic'))} "
            f"band=[{_num(msg.get('lower'))}, {_num(msg.get('upper'))}] id={msg.get('event_id', '?')}"
        )
    if key.endswith("/events"):
        line = f"{received} EVENT {msg.get('event', '?')} {loop} daemon={msg.get('daemon', '?')}"
        return line + (f" reason={msg['reason']}" if msg.get("reason") else "")
    if key.endswith("/health"):
        line = (
            f"{received} HEALTH {msg.get('event', '?')} {loop} reason={msg.get('reason', '?')} "
            f"count={msg.get('count', '?')}"
        )
        return line + (f" detail={msg['detail']}" if msg.get("detail") else "")
    return f"{received} {key} {json.dumps(msg, default=str)}"


def main(
    conf: zenoh.Config,
    keys: list[str],
    *,
    count: int | None = None,
    timeout: float | None = None,
    as_json: bool = False,
    out=None,
    stop: threading.Event | None = None,
) -> int:
    """Print what arrives on ``keys`` until ``count`` lines, ``timeout`` seconds or ``stop``.

    Returns the number of lines printed.
    """
    out = sys.stdout if out is None else out
    stop = stop or threading.Event()
    inbox: queue.Queue = queue.Queue()
    seen: OrderedDict[str, None] = OrderedDict()
    printed = 0
    deadline = None if timeout is None else time.monotonic() + timeout

    def on_sample(sample: zenoh.Sample) -> None:
        inbox.put((str(sample.key_expr), sample.payload.to_bytes()))

    session = zenoh.open(conf)
    subscribers = []
    try:
        for key in keys:
            subscribers.append(session.declare_subscriber(key, on_sample))
        print(f"{PROG}: watching {', '.join(keys)}", file=sys.stderr, flush=True)
        while (count is None or printed < count) and not stop.is_set():
            wait = 0.2
            if deadline is not None:
                wait = min(wait, deadline - time.monotonic())
                if wait <= 0:
                    break
            try:
                key, payload = inbox.get(timeout=wait)
            except queue.Empty:
                continue
            try:
                msg = wire.decode(payload)
            except wire.WireError as exc:
                print(f"{PROG}: undecodable message on {key}: {exc}", file=sys.stderr, flush=True)
                continue
            event_id = msg.get("event_id")
            if isinstance(event_id, str):
                if event_id in seen:
                    continue
                seen[event_id] = None
                if len(seen) > _SEEN_MAX:
                    seen.popitem(last=False)
            received = _now()
            if as_json:
                line = json.dumps({"received": received, "key": key, **msg}, default=str)
            else:
                line = format_line(key, msg, received)
            print(line, file=out, flush=True)
            printed += 1
    finally:
        for sub in subscribers:
            try:
                sub.undeclare()
            except Exception:  # closing anyway
                pass
        session.close()
    return printed


def make_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0].partition(": ")[2])
    p.add_argument(
        "--key",
        action="append",
        metavar="KEYEXPR",
        help=f"key expression to watch, repeatable (default {wire.ALL_ALARMS})",
    )
    p.add_argument(
        "--events", action="store_true", help=f"also watch {wire.ALL_EVENTS} and {ALL_HEALTH}"
    )
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.add_argument("--count", type=positive(int), metavar="N", help="exit after N printed lines")
    p.add_argument("--timeout", type=positive(float), metavar="SECONDS", help="exit after SECONDS")
    add_zenoh_arguments(p)
    return p


@command(make_parser)
def cli(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    keys = list(args.key or [wire.ALL_ALARMS])
    if args.events:
        keys += [k for k in (wire.ALL_EVENTS, ALL_HEALTH) if k not in keys]
    for key in keys:
        try:
            zenoh.KeyExpr(key)
        except Exception as exc:
            return usage_error(parser, f"--key {key!r} is not a valid key expression: {exc}")
    try:
        conf = make_config(args)
    except Exception as exc:
        return usage_error(parser, f"bad zenoh configuration: {exc}")
    zenoh.init_log_from_env_or("error")
    with stop_on_signals() as stop:
        try:
            printed = main(
                conf, keys, count=args.count, timeout=args.timeout, as_json=args.json, stop=stop
            )
        except zenoh.ZError as exc:
            print(f"{PROG}: zenoh: {exc}", file=sys.stderr)
            return 1
    return 0 if args.count is None or printed >= args.count else 1


if __name__ == "__main__":
    sys.exit(cli())
