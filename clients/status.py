"""loopwatch-status: the "bad actors" table of the monitored loops, retrain commands, live daemons.

``loopwatch-status [SELECTOR]`` queries ``loopwatch/status/**`` (or the loops the selector names,
e.g. ``area1/**``) and prints one row per loop, worst first (by ``rank``): rank, loop, state,
severity, statistic, band, active alarms, the assessments' findings (``osc:<period>s``,
``stiction:<index>``, ``harris:<index>``, for loops with ``assess.enabled``), samples and rejected
messages. ``--json`` prints the
raw status maps, one JSON object per line.

``--retrain LOOP`` asks the daemon to drop the loop's baseline and commission it again.
``--daemons`` lists the live daemons (their liveliness tokens) with their own status.

Exit status: 0 success, 1 an error reply, 2 bad arguments, 3 nothing answered (``--retrain``,
``--daemons``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from datetime import datetime, timezone

import zenoh

from clients.common import command, positive, usage_error
from loopwatch import wire
from loopwatch.commands.args import add_zenoh_arguments, make_config
from loopwatch.spec import is_loop_id

PROG = "loopwatch-status"
COLUMNS = (
    "RANK",
    "LOOP",
    "STATE",
    "SEVERITY",
    "STATISTIC",
    "BAND",
    "ALARMS",
    "ASSESSED",
    "SAMPLES",
    "REJECTED",
)


def status_selector(selector: str | None) -> str:
    """``loopwatch/status/**`` for None, a full key expression as is, else under ``loopwatch/status``."""
    if not selector:
        return wire.ALL_STATUS
    if selector.startswith(f"{wire.PREFIX}/"):
        return selector
    return wire.status_key(selector.strip("/"))


def _num(v, fmt: str = ".2f") -> str:
    if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
        return format(v, fmt)
    return "-"


def _sort_key(s: dict):
    sev = s.get("severity")
    sev = sev if isinstance(sev, (int, float)) and math.isfinite(sev) else -math.inf
    rank = s.get("rank")
    return (rank if isinstance(rank, int) else 1 << 30, -sev, str(s.get("loop")))


def assessed(a: dict | None) -> str:
    """The status's ``assessments`` in one cell without blanks: what was found, or ``-``.

    >>> assessed({"oscillating": True, "period_s": 61.2, "stiction": True, "stiction_index": 0.667,
    ...           "harris_index": 0.31})
    'osc:61s,stiction:0.67,harris:0.31'
    >>> assessed(None), assessed({"oscillating": False, "stiction": False, "harris_index": None})
    ('-', 'ok')
    """
    if not a:
        return "-"
    found = []
    if a.get("oscillating") and isinstance(a.get("period_s"), (int, float)):
        found.append(f"osc:{a['period_s']:.0f}s")
    if a.get("stiction"):
        found.append(f"stiction:{_num(a.get('stiction_index'))}")
    if isinstance(a.get("harris_index"), (int, float)):
        found.append(f"harris:{_num(a['harris_index'])}")
    return ",".join(found) or "ok"


def row(s: dict) -> tuple[str, ...]:
    """The table row of one status map."""
    counters = s.get("counters") or {}
    th = (s.get("params") or {}).get("thresholds") or {}
    state = str(s.get("state", "?"))
    if state == "training" and "training_needed" in counters:
        state += f" {counters.get('training_collected', 0)}/{counters['training_needed']}"
    elif state == "failed" and s.get("reason"):
        state += f" ({s['reason']})"
    band = f"[{_num(th['lower'])}, {_num(th['upper'])}]" if "lower" in th and "upper" in th else "-"
    alarms = (
        ",".join(test for test, active in sorted((s.get("alarms") or {}).items()) if active) or "-"
    )
    rejected = counters.get("rejected") or {}
    return (
        str(s.get("rank", "-")),
        str(s.get("loop", "?")),
        state,
        _num(s.get("severity")),
        _num(s.get("statistic")),
        band,
        alarms,
        assessed(s.get("assessments")),
        str(counters.get("samples", "-")),
        str(sum(v for v in rejected.values() if isinstance(v, int))),
    )


def table(rows: list[tuple[str, ...]], header=COLUMNS) -> str:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    return "\n".join(
        "  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in [header, *rows]
    )


def _get(session: zenoh.Session, selector: str, timeout: float) -> tuple[list, list[str]]:
    """(decoded ok replies, error strings)."""
    oks, errors = [], []
    for reply in session.get(selector, timeout=timeout):
        if reply.ok is not None:
            try:
                oks.append(wire.decode(reply.ok.payload.to_bytes()))
            except wire.WireError as exc:
                errors.append(f"{reply.ok.key_expr}: {exc}")
        else:
            errors.append(reply.err.payload.to_string())
    return oks, errors


def query_status(
    conf: zenoh.Config, selector: str | None = None, *, timeout: float = 5.0
) -> tuple[list, list]:
    """The status maps, sorted by rank, and the error replies."""
    session = zenoh.open(conf)
    try:
        oks, errors = _get(session, status_selector(selector), timeout)
    finally:
        session.close()
    return sorted(oks, key=_sort_key), errors


def main(
    conf: zenoh.Config,
    selector: str | None = None,
    *,
    timeout: float = 5.0,
    as_json: bool = False,
    out=None,
) -> int:
    out = sys.stdout if out is None else out
    statuses, errors = query_status(conf, selector, timeout=timeout)
    if as_json:
        for s in statuses:
            print(json.dumps(s), file=out)
    elif statuses:
        print(table([row(s) for s in statuses]), file=out)
    else:
        print(f"{PROG}: no loop answered (no daemon, or no loop matches)", file=sys.stderr)
    out.flush()
    for err in errors:
        print(f"{PROG}: error reply: {err}", file=sys.stderr)
    return 1 if errors else 0


def main_retrain(conf: zenoh.Config, loop: str, *, timeout: float = 5.0, out=None) -> int:
    out = sys.stdout if out is None else out
    session = zenoh.open(conf)
    try:
        oks, errors = _get(session, wire.command_key(loop, "retrain"), timeout)
    finally:
        session.close()
    for reply in oks:
        print(
            f"{reply.get('loop', loop)}: {reply.get('command', 'retrain')} {reply.get('result', '?')} "
            f"(daemon {reply.get('daemon', '?')})",
            file=out,
            flush=True,
        )
    for err in errors:
        print(f"{PROG}: {loop}: retrain refused: {err}", file=sys.stderr, flush=True)
    if not oks and not errors:
        print(
            f"{PROG}: {loop}: no daemon answered within {timeout:g} s", file=sys.stderr, flush=True
        )
        return 3
    return 1 if errors and not oks else 0


def _daemon_line(d: dict) -> str:
    states = ",".join(f"{k}:{v}" for k, v in sorted((d.get("states") or {}).items())) or "-"
    counters = " ".join(f"{k}={v}" for k, v in sorted((d.get("counters") or {}).items()))
    started = d.get("started")
    if isinstance(started, (int, float)):
        started = datetime.fromtimestamp(started, timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    line = (
        f"{d.get('daemon', '?')}  loops={d.get('loops', '?')}  states={states}  {counters}  "
        f"started={started}  registry={d.get('registry')}"
    )
    if d.get("registry_error"):
        line += f"  registry_error={d['registry_error']}"
    return line


def main_daemons(
    conf: zenoh.Config, *, timeout: float = 5.0, as_json: bool = False, out=None
) -> int:
    out = sys.stdout if out is None else out
    session = zenoh.open(conf)
    try:
        tokens = sorted(
            {
                str(reply.ok.key_expr)
                for reply in session.liveliness().get(wire.ALL_DAEMONS, timeout=timeout)
                if reply.ok is not None
            }
        )
        answers, errors = [], []
        for key in tokens:
            oks, errs = _get(session, f"{key}/status", timeout)
            answers += oks or [{"daemon": key.rpartition("/")[2], "alive": True, "status": None}]
            errors += errs
    finally:
        session.close()
    if not tokens:
        print(f"{PROG}: no live daemon found on {wire.ALL_DAEMONS}", file=sys.stderr)
        return 3
    for d in answers:
        print(json.dumps(d) if as_json else _daemon_line(d), file=out)
    out.flush()
    for err in errors:
        print(f"{PROG}: error reply: {err}", file=sys.stderr)
    return 1 if errors else 0


def make_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0].partition(": ")[2])
    p.add_argument(
        "selector",
        nargs="?",
        metavar="SELECTOR",
        help="loops to show, e.g. 'area1/**' (default all)",
    )
    what = p.add_mutually_exclusive_group()
    what.add_argument(
        "--retrain", metavar="LOOP", help="drop LOOP's baseline and commission it again"
    )
    what.add_argument(
        "--daemons", action="store_true", help="list the live daemons and their status"
    )
    p.add_argument("--json", action="store_true", help="raw maps, one JSON object per line")
    p.add_argument(
        "--timeout",
        type=positive(float),
        default=5.0,
        metavar="SECONDS",
        help="how long to wait for replies (default %(default)s)",
    )
    add_zenoh_arguments(p)
    return p


@command(make_parser)
def cli(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    if args.selector and (args.retrain or args.daemons):
        return usage_error(parser, "SELECTOR goes with neither --retrain nor --daemons")
    if args.retrain is not None and not is_loop_id(args.retrain):
        return usage_error(parser, f"--retrain {args.retrain!r} is not a loop id")
    if args.selector:
        try:
            zenoh.Selector(status_selector(args.selector))
        except Exception as exc:
            return usage_error(
                parser, f"SELECTOR {args.selector!r} is not a valid key expression: {exc}"
            )
    try:
        conf = make_config(args)
    except Exception as exc:
        return usage_error(parser, f"bad zenoh configuration: {exc}")
    zenoh.init_log_from_env_or("error")
    try:
        if args.retrain is not None:
            return main_retrain(conf, args.retrain, timeout=args.timeout)
        if args.daemons:
            return main_daemons(conf, timeout=args.timeout, as_json=args.json)
        return main(conf, args.selector, timeout=args.timeout, as_json=args.json)
    except zenoh.ZError as exc:
        print(f"{PROG}: zenoh: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(cli())
