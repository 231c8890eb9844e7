"""loopwatch-registrar: register, replace, unregister and list loops on running daemons over Zenoh.

``register LOOP --entry FILE`` puts the entry (YAML or JSON, ``-`` for stdin) on
``loopwatch/registry/<loop>``; ``register [LOOP] --from-registry FILE`` pushes every entry (or
the one named) of a registry file; ``unregister LOOP`` deletes the key. Each first subscribes to
the loop's events and then waits for the daemon's outcome, and prints it.

Exit status: 0 registered, replaced, unchanged or unregistered; 1 rejected (the reason is
printed); 2 bad arguments; 3 no daemon answered within ``--timeout``.

``list [SELECTOR]`` queries ``loopwatch/registry/**`` (or the loops the selector names, e.g.
``area1/**``) and prints one line per loop, or one JSON object per line with ``--json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import yaml
import zenoh

from clients.common import command, positive, usage_error
from loopwatch import wire
from loopwatch.commands.args import add_zenoh_arguments, make_config
from loopwatch.spec import LoopSpec, is_loop_id
from loopwatch.spec.registry import RegistryError, parse_text

PROG = "loopwatch-registrar"

#: the events that end a registration or an unregistration
REGISTER_OUTCOMES = ("registered", "replaced", "rejected")
UNREGISTER_OUTCOMES = ("unregistered", "rejected")
# a put of the entry a loop already has changes nothing and the daemon says nothing: how long
# to wait for an event anyway when the registry query showed that entry already in place
UNCHANGED_GRACE = 1.0


class UsageError(ValueError):
    """A bad argument; the message names it."""


def registry_selector(selector: str | None) -> str:
    """``loopwatch/registry/**`` for None, a full key expression as is, else under the registry."""
    if not selector:
        return wire.ALL_REGISTRY
    if selector.startswith(f"{wire.PREFIX}/"):
        return selector
    return wire.registry_key(selector.strip("/"))


def _query(session: zenoh.Session, selector: str, timeout: float) -> tuple[list, list]:
    """(ok samples, error strings) of a get."""
    oks, errors = [], []
    for reply in session.get(selector, timeout=timeout):
        if reply.ok is not None:
            oks.append(reply.ok)
        else:
            errors.append(reply.err.payload.to_string())
    return oks, errors


def _already_registered(session: zenoh.Session, loop: str, text: str, timeout: float) -> bool:
    """Whether the daemons already hold exactly this entry for ``loop``, registered over Zenoh."""
    try:
        spec = parse_text(text, "entry", loop_id=loop)
    except (RegistryError, ValueError):
        return False  # the daemon will say what is wrong with it
    oks, _ = _query(session, wire.registry_key(loop), timeout)
    if not oks:
        return False
    for sample in oks:
        try:
            entry = json.loads(sample.payload.to_string())
            source = entry.pop("source", None)
            if source != "zenoh" or LoopSpec.model_validate(entry) != spec:
                return False
        except Exception:
            return False
    return True


def _describe(loop: str, event: dict) -> str:
    what = event.get("event")
    line = f"{loop}: {what} (daemon {event.get('daemon', '?')})"
    if event.get("reason"):
        line += f": {event['reason']}"
    return line


def _exchange(
    conf: zenoh.Config, items: list[tuple[str, str | None]], *, timeout: float, out
) -> int:
    """Put (text) or delete (None) each loop's registry key and wait for the outcomes."""
    outcomes: dict[str, dict] = {}
    lock = threading.Lock()
    done = threading.Condition(lock)
    wanted = {
        loop: (UNREGISTER_OUTCOMES if text is None else REGISTER_OUTCOMES) for loop, text in items
    }

    def listener(loop: str):
        def on_event(sample: zenoh.Sample) -> None:
            try:
                event = wire.decode(sample.payload.to_bytes())
            except wire.WireError:
                return
            if event.get("event") in wanted[loop]:
                with done:
                    outcomes.setdefault(loop, event)
                    done.notify_all()

        return on_event

    session = zenoh.open(conf)
    subscribers = []
    try:
        # subscribe first, so that the outcome cannot arrive before we listen
        for loop, _ in items:
            subscribers.append(session.declare_subscriber(wire.events_key(loop), listener(loop)))
        started = time.monotonic()
        deadlines = {}
        for loop, text in items:
            unchanged = text is not None and _already_registered(
                session, loop, text, min(timeout, 2.0)
            )
            deadlines[loop] = (
                (time.monotonic() + min(timeout, UNCHANGED_GRACE)) if unchanged else None
            )
            if text is None:
                session.delete(wire.registry_key(loop))
            else:
                session.put(wire.registry_key(loop), text.encode())
        final = started + timeout
        with done:
            while True:
                now = time.monotonic()
                pending = [
                    loop
                    for loop, _ in items
                    if loop not in outcomes and (deadlines[loop] or final) > now
                ]
                if not pending:
                    break
                done.wait(min((deadlines[loop] or final) for loop in pending) - now)
            results = dict(outcomes)
    finally:
        for sub in subscribers:
            try:
                sub.undeclare()
            except Exception:  # closing anyway
                pass
        session.close()
    status = 0
    timed_out = False
    for loop, _ in items:
        event = results.get(loop)
        if event is None and deadlines[loop] is not None:
            print(f"{loop}: unchanged (this entry is already registered)", file=out, flush=True)
        elif event is None:
            print(
                f"{PROG}: {loop}: no daemon answered within {timeout:g} s",
                file=sys.stderr,
                flush=True,
            )
            timed_out = True
        else:
            print(_describe(loop, event), file=out, flush=True)
            if event.get("event") == "rejected":
                status = 1
    return 3 if timed_out else status


def main_register(
    conf: zenoh.Config, entries: list[tuple[str, str]], *, timeout: float = 5.0, out=None
) -> int:
    """Register each ``(loop, entry text)``; returns the exit status."""
    out = sys.stdout if out is None else out
    return _exchange(conf, list(entries), timeout=timeout, out=out)


def main_unregister(conf: zenoh.Config, loops: list[str], *, timeout: float = 5.0, out=None) -> int:
    out = sys.stdout if out is None else out
    return _exchange(conf, [(loop, None) for loop in loops], timeout=timeout, out=out)


def _model_summary(model: dict) -> str:
    if "a" in model:
        return f"a={model.get('a')} b={model.get('b')} nk={model.get('nk', 1)}"
    return f"identified na={model.get('na')} nb={model.get('nb')} nk={model.get('nk', 1)}"


def main_list(
    conf: zenoh.Config,
    selector: str | None = None,
    *,
    timeout: float = 5.0,
    as_json: bool = False,
    out=None,
) -> int:
    out = sys.stdout if out is None else out
    session = zenoh.open(conf)
    try:
        oks, errors = _query(session, registry_selector(selector), timeout)
    finally:
        session.close()
    entries = []
    for sample in oks:
        try:
            entries.append(json.loads(sample.payload.to_string()))
        except ValueError as exc:
            errors.append(f"{sample.key_expr}: not JSON ({exc})")
    entries.sort(key=lambda e: str(e.get("id")))
    if as_json:
        for e in entries:
            print(json.dumps(e), file=out)
    else:
        rows = [
            (
                str(e.get("id")),
                str(e.get("source", "?")),
                str(e.get("samples", "?")),
                _model_summary(e.get("model") or {}),
            )
            for e in entries
        ]
        if rows:
            header = ("LOOP", "SOURCE", "SAMPLES", "MODEL")
            widths = [max(len(r[i]) for r in [header, *rows]) for i in range(3)]
            for r in [header, *rows]:
                print("  ".join(c.ljust(w) for c, w in zip(r, widths)) + "  " + r[3], file=out)
        else:
            print(f"{PROG}: no loops registered (or no daemon answered)", file=sys.stderr)
    out.flush()
    for err in errors:
        print(f"{PROG}: error reply: {err}", file=sys.stderr)
    return 1 if errors else 0


# -- command line --------------------------------------------------------------------------------------


def _read(path: str) -> str:
    if path == "-":
        return sys.stdin.read()
    try:
        with open(path, encoding="utf-8") as f:
            return f.read()
    except OSError as exc:
        raise UsageError(f"cannot read {path}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise UsageError(f"{path} is not UTF-8 text") from None


def _loop_arg(loop: str, where: str = "LOOP") -> str:
    if not is_loop_id(loop):
        raise UsageError(
            f"{where} {loop!r} is not a loop id ('/'-separated chunks of [A-Za-z0-9_-])"
        )
    return loop


def register_items(
    loop: str | None, entry: str | None, from_registry: str | None
) -> list[tuple[str, str]]:
    """The ``(loop, entry text)`` pairs that a register command sends."""
    if loop is not None:
        _loop_arg(loop)
    if entry is not None:
        text = _read(entry)
        if loop is None:
            try:
                doc = yaml.safe_load(text)
            except yaml.YAMLError:
                doc = None
            ident = doc.get("id") if isinstance(doc, dict) else None
            if not isinstance(ident, str):
                raise UsageError(f"--entry {entry}: the entry has no 'id': name the LOOP")
            loop = _loop_arg(ident, "the entry's id")
        return [(loop, text)]
    text = _read(from_registry)
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise UsageError(f"--from-registry {from_registry}: not valid YAML ({exc})") from None
    loops = doc.get("loops") if isinstance(doc, dict) else None
    if not isinstance(loops, list):
        raise UsageError(f"--from-registry {from_registry}: expected a mapping with a list 'loops'")
    items = []
    for i, e in enumerate(loops):
        ident = e.get("id") if isinstance(e, dict) else None
        if not isinstance(ident, str):
            raise UsageError(f"--from-registry {from_registry}: loops[{i}] has no 'id'")
        _loop_arg(ident, f"--from-registry {from_registry}: loops[{i}]: id")
        if loop is None or ident == loop:
            items.append((ident, json.dumps(e)))
    if not items:
        raise UsageError(
            f"--from-registry {from_registry}: "
            + (f"no entry with id {loop!r}" if loop else "no entries")
        )
    if len({ident for ident, _ in items}) != len(items):
        raise UsageError(f"--from-registry {from_registry}: duplicate loop ids")
    return items


def make_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--timeout",
        type=positive(float),
        default=5.0,
        metavar="SECONDS",
        help="how long to wait for the daemons (default %(default)s)",
    )
    add_zenoh_arguments(common)
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0].partition(": ")[2])
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    r = sub.add_parser("register", parents=[common], help="register or replace loops")
    r.add_argument(
        "loop", nargs="?", metavar="LOOP", help="the loop id (optional if the entry names it)"
    )
    src = r.add_mutually_exclusive_group(required=True)
    src.add_argument("--entry", metavar="FILE", help="the entry, YAML or JSON; '-' reads stdin")
    src.add_argument(
        "--from-registry", metavar="REGISTRY", help="push the entries of a registry file"
    )
    u = sub.add_parser("unregister", parents=[common], help="unregister loops")
    u.add_argument("loops", nargs="+", metavar="LOOP")
    ls = sub.add_parser("list", parents=[common], help="list the registered loops")
    ls.add_argument(
        "selector",
        nargs="?",
        metavar="SELECTOR",
        help="loops to list, e.g. 'area1/**' (default all)",
    )
    ls.add_argument("--json", action="store_true", help="one JSON object per line")
    return p


@command(make_parser)
def cli(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    try:
        if args.command == "register":
            items = register_items(args.loop, args.entry, args.from_registry)
        elif args.command == "unregister":
            items = [_loop_arg(loop) for loop in args.loops]
        else:
            selector = registry_selector(args.selector)
            try:
                zenoh.Selector(selector)
            except Exception as exc:
                raise UsageError(
                    f"SELECTOR {args.selector!r} is not a valid key expression: {exc}"
                ) from None
        conf = make_config(args)
    except UsageError as exc:
        return usage_error(parser, str(exc))
    except Exception as exc:
        print(f"{PROG}: error: bad zenoh configuration: {exc}", file=sys.stderr)
        return 2
    zenoh.init_log_from_env_or("error")
    try:
        if args.command == "register":
            return main_register(conf, items, timeout=args.timeout)
        if args.command == "unregister":
            return main_unregister(conf, items, timeout=args.timeout)
        return main_list(conf, args.selector, timeout=args.timeout, as_json=args.json)
    except zenoh.ZError as exc:
        print(f"{PROG}: zenoh: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(cli())
