"""loopwatch-plant: publish simulated control loops (the plants of loopwatch.sim.plants) over Zenoh.

Each loop publishes its samples, msgpack maps ``{"t", "u", "y", "seq", "r"}`` (and ``mode``
when a manual period is scheduled for it), on its own key, ``plant/<loop id>/samples`` by
default, with one publisher per loop. ``--batch N`` sends N samples per message in the batch
form of the protocol.

Time: sample ``k`` of every loop has ``t = t0 + k / rate``. In real time each loop sends
``--rate`` samples per wall-clock second; ``--speed X`` runs simulated time X times faster,
``--as-fast-as-possible`` does not wait at all. The plants themselves are discrete, one step
per sample, whatever the rate.

Examples::

    python clients/plant.py --speed 100 --duration 600 --fault area1/dcmotor1@300s:poles
    python clients/plant.py --loops area2/fic101=fopdt:gain=2.5 --loops area2/tic7=sopdt:seed=5
    python clients/plant.py --print-registry --training-samples 1000 --window 100 > registry.yaml
"""

from __future__ import annotations

import argparse
import inspect
import math
import re
import sys
import threading
import time
import zlib
from dataclasses import dataclass, field

import numpy as np
import yaml
import zenoh
from loopwatch import wire
from loopwatch.daemon.zconfig import add_zenoh_arguments, make_config
from loopwatch.sim import plants
from loopwatch.spec import is_loop_id

from clients.common import (
    level,
    non_negative_int,
    parse_args,
    positive,
    stop_on_signals,
    usage_error,
)

PROG = "loopwatch-plant"

#: The default set: the paper's DC motor, two variants of it, and the two plants of another kind.
DEFAULT_LOOPS = (
    "area1/dcmotor1=dc_motor",
    "area1/dcmotor2=dc_motor:gain=1.2,noise_std=0.02,time_scale=1.5",
    "area1/dcmotor3=dc_motor:gain=0.8,time_scale=0.75",
    "area2/fic101=fopdt",
    "area2/tic7=sopdt",
)
DEFAULT_KEY_PATTERN = "plant/{loop}/samples"

#: The paper's reduced model (13) of the DC motor-generator.
PAPER_MODEL = {"a": [-0.8930], "b": [0.1067], "nk": 1}

# plant keywords that a loop spec may not set: the controller is a pair, and the sample period
# is set by --rate for every loop alike
_NOT_SETTABLE = {"controller": "the controller is a pair (c0, c1) and cannot be given here",
                 "dt": "the sample period is 1/--rate for every loop"}


class UsageError(ValueError):
    """A bad command-line argument; the message names it."""


# -- loop specs ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LoopDef:
    """One ``ID=KIND[:key=value,...]`` loop spec, parsed."""

    id: str
    kind: str
    kwargs: dict = field(default_factory=dict)
    seed: int | None = None   # given in the spec; else derived from --seed and the id
    text: str = ""

    def plant(self, seed: int | None = None) -> plants.ClosedLoop:
        s = self.seed if self.seed is not None else (0 if seed is None else seed)
        return plants.make_plant(self.kind, seed=s, **self.kwargs)


def _parameters(kind: str) -> dict[str, inspect.Parameter]:
    sig = inspect.signature(plants.PLANTS[kind])
    return {name: p for name, p in sig.parameters.items() if name != "seed"}


def _number(text: str, what: str) -> float | int:
    text = text.strip()
    if re.fullmatch(r"[+-]?\d+", text):
        return int(text)
    try:
        value = float(text)
    except ValueError:
        raise UsageError(f"{what}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise UsageError(f"{what}: {text!r} is not a finite number")
    return value


def parse_loop(text: str) -> LoopDef:
    """Parse ``ID=KIND[:key=value,...]``, e.g. ``area2/tic7=sopdt:seed=5,delay=4``."""
    where = f"--loops {text!r}"
    ident, sep, rest = text.partition("=")
    ident = ident.strip()
    if not sep or not ident:
        raise UsageError(f"{where}: expected ID=KIND[:key=value,...], e.g. area1/dcmotor1=dc_motor")
    if not is_loop_id(ident):
        raise UsageError(f"{where}: loop id {ident!r} must be '/'-separated chunks of [A-Za-z0-9_-]")
    kind, _, params = rest.partition(":")
    kind = kind.strip()
    if kind not in plants.PLANTS:
        raise UsageError(f"{where}: unknown plant kind {kind!r}; expected one of {', '.join(sorted(plants.PLANTS))}")
    allowed = _parameters(kind)
    kwargs: dict = {}
    seed = None
    for item in (params.split(",") if params.strip() else []):
        name, eq, value = item.partition("=")
        name = name.strip()
        if not eq or not name:
            raise UsageError(f"{where}: expected key=value, got {item!r}")
        if name in _NOT_SETTABLE:
            raise UsageError(f"{where}: {name!r} cannot be set: {_NOT_SETTABLE[name]}")
        if name != "seed" and name not in allowed:
            names = sorted(["seed", *(n for n in allowed if n not in _NOT_SETTABLE)])
            raise UsageError(f"{where}: unknown parameter {name!r} of {kind}; expected one of {', '.join(names)}")
        number = _number(value, f"{where}: {name}")
        integer = name == "seed" or type(allowed[name].default) is int
        if integer and not isinstance(number, int):
            raise UsageError(f"{where}: {name} must be an integer, got {value.strip()!r}")
        if name == "seed":
            if number < 0:
                raise UsageError(f"{where}: seed must be >= 0, got {number}")
            seed = number
        else:
            kwargs[name] = number
    loop = LoopDef(ident, kind, kwargs, seed, text)
    try:
        loop.plant()   # the plant's own checks (time_scale > 0, ...), now rather than mid-run
    except (ValueError, TypeError) as exc:
        raise UsageError(f"{where}: {exc}") from None
    return loop


def parse_loops(texts) -> list[LoopDef]:
    loops = [t if isinstance(t, LoopDef) else parse_loop(t) for t in texts]
    seen: set[str] = set()
    for loop in loops:
        if loop.id in seen:
            raise UsageError(f"--loops {loop.text!r}: duplicate loop id {loop.id!r}")
        seen.add(loop.id)
    return loops


def loop_seed(base: int, loop_id: str) -> int:
    """The noise seed of a loop whose spec gives none: stable across runs and platforms."""
    return zlib.crc32(f"{base}:{loop_id}".encode())


def _sample_index(text: str, rate: float, where: str) -> int:
    """``120s`` (seconds, converted with the rate) or ``1200`` (a sample index)."""
    text = text.strip()
    try:
        if text.endswith("s"):
            seconds = float(text[:-1])
            if not math.isfinite(seconds) or seconds < 0:
                raise ValueError
            return int(round(seconds * rate))
        index = int(text)
        if index < 0:
            raise ValueError
        return index
    except ValueError:
        raise UsageError(f"{where}: {text!r} is neither seconds ('120s') nor a sample index ('1200'), "
                         "both >= 0") from None


def _known_loop(loop: str, loop_ids, where: str) -> str:
    if loop not in loop_ids:
        raise UsageError(f"{where}: unknown loop id {loop!r}; the loops are {', '.join(loop_ids)}")
    return loop


def parse_fault(text: str, rate: float, loop_ids) -> tuple[str, plants.Fault]:
    """``LOOP@WHEN:KIND[:magnitude[:jump]]``, WHEN ``120s`` or a sample index ``1200``."""
    where = f"--fault {text!r}"
    loop, sep, rest = text.partition("@")
    when, sep2, spec = rest.partition(":")
    if not sep or not sep2 or not spec.strip():
        raise UsageError(f"{where}: expected LOOP@WHEN:KIND[:magnitude], e.g. area1/dcmotor1@120s:poles")
    _known_loop(loop.strip(), loop_ids, where)
    if "@" in spec:
        raise UsageError(f"{where}: give the time once, after the loop id")
    at = _sample_index(when, rate, where)
    try:
        fault = plants.Fault.parse(spec, at=at)
    except ValueError as exc:
        raise UsageError(f"{where}: {exc}") from None
    return loop.strip(), fault


def parse_manual(text: str, rate: float, loop_ids) -> tuple[str, int, int]:
    """``LOOP@START-END`` in seconds (a trailing ``s`` is allowed): samples [start, end) are manual."""
    where = f"--manual {text!r}"
    loop, sep, rest = text.partition("@")
    m = re.fullmatch(r"\s*([0-9.eE+]+)s?\s*-\s*([0-9.eE+]+)s?\s*", rest)
    if not sep or m is None:
        raise UsageError(f"{where}: expected LOOP@START-END in seconds, e.g. area1/dcmotor1@300-360")
    _known_loop(loop.strip(), loop_ids, where)
    try:
        start, end = float(m.group(1)), float(m.group(2))
    except ValueError:
        raise UsageError(f"{where}: {rest!r} is not START-END in seconds") from None
    if not (math.isfinite(start) and math.isfinite(end) and 0 <= start < end):
        raise UsageError(f"{where}: need 0 <= START < END, got {start:g}-{end:g}")
    return loop.strip(), int(round(start * rate)), int(round(end * rate))


# -- registry entries ------------------------------------------------------------------------------

def _delay_nk(plant: plants.ClosedLoop) -> int:
    """The ``nk`` that fits the plant: its dead time plus the hold's one sample."""
    nonzero = np.flatnonzero(np.abs(plant.process_b) > 0)
    return int(nonzero[0]) + 1 if nonzero.size else 1


def model_for(loop: LoopDef) -> dict:
    """The model section for a loop: the paper's (13) for the nominal DC motor, else identified."""
    plant = loop.plant()
    if (loop.kind == "dc_motor" and np.allclose(plant.process_a, plants.DC_MOTOR_A)
            and np.allclose(plant.process_b, plants.DC_MOTOR_B)):
        return {**PAPER_MODEL, "a": list(PAPER_MODEL["a"]), "b": list(PAPER_MODEL["b"])}
    return {"na": 1, "nb": 1, "nk": _delay_nk(plant)}


def liveliness_key(key: str) -> str:
    """The liveliness token of the publisher of ``key``: ``<key>/alive``, the daemon's cue that
    a publisher died (``quality.liveliness``)."""
    return f"{key}/alive"


def registry_entries(loops, *, key_pattern: str = DEFAULT_KEY_PATTERN, training_samples: int = 3000,
                     window: int = 500, level: float = 0.001, lags: int = 20) -> list[dict]:
    """Registry entries matching what :func:`main` publishes for ``loops`` (specs or strings)."""
    entries = []
    for loop in parse_loops(loops):
        entries.append({
            "id": loop.id,
            "samples": key_pattern.format(loop=loop.id),
            "model": model_for(loop),
            "undermodelling": {"lags": lags},
            "training": {"samples": training_samples},
            "test": {"window": window, "level": level},
            "quality": {"liveliness": liveliness_key(key_pattern.format(loop=loop.id))},
        })
    return entries


def registry_yaml(entries: list[dict]) -> str:
    head = "# loopwatch registry, generated by loopwatch-plant --print-registry\n"
    return head + yaml.safe_dump({"loops": entries}, sort_keys=False, default_flow_style=None)


#: how long the publisher waits for a subscriber before it starts publishing anyway
MATCH_TIMEOUT_S = 5.0


# -- simulation ------------------------------------------------------------------------------------

class Simulation:
    """One simulated loop and what it has sent."""

    def __init__(self, loop: LoopDef, *, seed: int, key: str, rate: float, t0: float = 0.0,
                 faults=(), manual=()):
        self.loop = loop
        self.seed = loop.seed if loop.seed is not None else seed
        self.key = key
        self.rate = float(rate)
        self.t0 = float(t0)
        self.plant = loop.plant(self.seed)
        self.faults = [self.plant.schedule(f) for f in faults]
        self.manual = sorted(manual)        # [start, end) sample ranges
        self.publisher = None
        self.sent = 0
        self.messages = 0

    def _mode(self, k: int) -> str:
        for start, end in self.manual:
            if start <= k < end:
                return "manual"
        return "auto"

    def message(self, n: int, batch: bool) -> dict:
        """The next ``n`` samples as one message (the batch form if ``batch``)."""
        rows = [self.plant.step() for _ in range(n)]
        k0 = self.sent
        seq = list(range(k0, k0 + n))
        t = [self.t0 + k / self.rate for k in seq]
        msg: dict = {"t": t, "u": [r[1] for r in rows], "y": [r[2] for r in rows], "seq": seq,
                     "r": [r[3] for r in rows]}
        if self.manual:
            modes = [self._mode(k) for k in seq]
            msg["mode"] = modes[0] if len(set(modes)) == 1 else modes
        if not batch:
            msg = {name: (v[0] if isinstance(v, list) else v) for name, v in msg.items()}
        self.sent += n
        return msg

    def summary(self) -> str:
        faults = ", ".join(f"{f.kind}:{f.magnitude:g}@{f.at}" if f.magnitude is not None else f"{f.kind}@{f.at}"
                           for f in self.faults)
        manual = ", ".join(f"{a}-{b}" for a, b in self.manual)
        extra = (f"; faults {faults}" if faults else "") + (f"; manual samples {manual}" if manual else "")
        return (f"{self.loop.id} ({self.loop.kind}, seed {self.seed}): {self.sent} samples "
                f"in {self.messages} messages on {self.key}{extra}")


def build(loops, *, seed: int = 0, rate: float = 10.0, t0: float = 0.0, key_pattern: str = DEFAULT_KEY_PATTERN,
          faults=(), manual=()) -> list[Simulation]:
    """Simulations for the loop specs, with the parsed ``(loop, Fault)`` and ``(loop, start, end)``."""
    loops = parse_loops(loops)
    sims = []
    for loop in loops:
        mine = [f for lid, f in faults if lid == loop.id]
        try:
            sims.append(Simulation(loop, seed=loop_seed(seed, loop.id), key=key_pattern.format(loop=loop.id),
                                   rate=rate, t0=t0, faults=mine,
                                   manual=[(a, b) for lid, a, b in manual if lid == loop.id]))
        except ValueError as exc:   # e.g. a poles fault that this plant cannot take
            raise UsageError(f"--fault for {loop.id}: {exc}") from None
    return sims


def main(conf: zenoh.Config, sims: list[Simulation], *, rate: float = 10.0, speed: float | None = 1.0,
         batch: int = 1, samples: int | None = None, stop: threading.Event | None = None,
         out=None) -> list[Simulation]:
    """Publish ``samples`` samples of every loop (None: until ``stop``), then print a summary.

    ``speed`` None publishes as fast as possible.
    """
    out = sys.stdout if out is None else out
    stop = stop or threading.Event()
    session = zenoh.open(conf)
    tokens = []
    try:
        for sim in sims:
            # BLOCK: a slow daemon pushes back on the plant rather than losing its samples
            sim.publisher = session.declare_publisher(sim.key, congestion_control=zenoh.CongestionControl.BLOCK)
            # the token dies with this process, however it dies: the daemon hears it at once
            tokens.append(session.liveliness().declare_token(liveliness_key(sim.key)))
        # Samples put before the route to a subscriber exists are not delivered: give the
        # daemon's subscriptions a moment to arrive (bounded: a plant may run with no daemon).
        deadline = time.monotonic() + MATCH_TIMEOUT_S
        while not all(sim.publisher.matching_status.matching for sim in sims) and time.monotonic() < deadline:
            if stop.wait(0.02):
                break
        started = time.monotonic()
        k = 0
        while (samples is None or k < samples) and not stop.is_set():
            n = batch if samples is None else min(batch, samples - k)
            if speed is not None:
                # a message leaves when its last sample has been "measured"
                delay = started + (k + n - 1) / (rate * speed) - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    break
            for sim in sims:
                sim.publisher.put(wire.encode(sim.message(n, batch > 1)))
                sim.messages += 1
            k += n
    finally:
        for token in tokens:
            try:
                token.undeclare()
            except Exception:   # closing anyway
                pass
        for sim in sims:
            if sim.publisher is not None:
                try:
                    sim.publisher.undeclare()
                except Exception:   # closing anyway
                    pass
                sim.publisher = None
        session.close()
    for sim in sims:
        print(sim.summary(), file=out, flush=True)
    return sims


# -- command line ------------------------------------------------------------------------------------

def make_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0].partition(": ")[2],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="default loops:\n  " + "\n  ".join(DEFAULT_LOOPS))
    p.add_argument("--loops", action="append", metavar="ID=KIND[:key=value,...]",
                   help=f"a loop to simulate, repeatable; KIND one of {', '.join(sorted(plants.PLANTS))}, "
                        "keys the plant's numeric parameters and seed (default: the set below)")
    p.add_argument("--key-pattern", default=DEFAULT_KEY_PATTERN, metavar="PATTERN",
                   help="samples key of each loop, {loop} is its id (default %(default)s)")
    p.add_argument("--seed", type=non_negative_int, default=0,
                   help="base seed; each loop's seed is derived from it and the loop id unless its spec "
                        "gives one (default %(default)s)")
    p.add_argument("--rate", type=positive(float), default=10.0, metavar="HZ",
                   help="samples per simulated second per loop (default %(default)s)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=positive(float), default=1.0, metavar="X",
                      help="simulated time runs X times faster than the wall clock (default %(default)s)")
    pace.add_argument("--as-fast-as-possible", action="store_true", help="do not wait between messages")
    p.add_argument("--batch", type=positive(int), default=1, metavar="N",
                   help="samples per message; N > 1 uses the batch form (default %(default)s)")
    end = p.add_mutually_exclusive_group()
    end.add_argument("--duration", type=positive(float), metavar="SECONDS",
                     help="simulated seconds to publish, then exit (default: until interrupted)")
    end.add_argument("--samples", type=positive(int), metavar="N", help="samples per loop to publish, then exit")
    p.add_argument("--t0", type=float, default=0.0, metavar="SECONDS",
                   help="time of sample 0 (default %(default)s)")
    p.add_argument("--fault", action="append", default=[], metavar="LOOP@WHEN:KIND[:MAGNITUDE]",
                   help=f"schedule a fault, repeatable; WHEN is seconds ('120s') or a sample index ('1200'), "
                        f"KIND one of {', '.join(plants.FAULT_KINDS)}")
    p.add_argument("--manual", action="append", default=[], metavar="LOOP@START-END",
                   help="publish mode manual from START to END seconds, repeatable")
    reg = p.add_argument_group("registry (with --print-registry)")
    reg.add_argument("--print-registry", action="store_true",
                     help="print a YAML registry matching these loops and exit, without publishing")
    reg.add_argument("--training-samples", type=positive(int), default=3000, metavar="N",
                     help="training.samples of each entry (default %(default)s)")
    reg.add_argument("--window", type=positive(int), default=500, metavar="N",
                     help="test.window of each entry (default %(default)s)")
    reg.add_argument("--level", type=level, default=0.001, help="test.level of each entry (default %(default)s)")
    reg.add_argument("--lags", type=non_negative_int, default=20,
                     help="undermodelling.lags of each entry (default %(default)s)")
    add_zenoh_arguments(p)
    return p


def cli(argv: list[str] | None = None) -> int:
    parser = make_parser()
    args = parse_args(parser, argv)
    if isinstance(args, int):
        return args
    if "{loop}" not in args.key_pattern:
        return usage_error(parser, f"--key-pattern {args.key_pattern!r} must contain {{loop}}")
    try:
        loops = parse_loops(args.loops or DEFAULT_LOOPS)
        if args.print_registry:
            sys.stdout.write(registry_yaml(registry_entries(
                loops, key_pattern=args.key_pattern, training_samples=args.training_samples,
                window=args.window, level=args.level, lags=args.lags)))
            return 0
        ids = [loop.id for loop in loops]
        faults = [parse_fault(text, args.rate, ids) for text in args.fault]
        manual = [parse_manual(text, args.rate, ids) for text in args.manual]
        sims = build(loops, seed=args.seed, rate=args.rate, t0=args.t0, key_pattern=args.key_pattern,
                     faults=faults, manual=manual)
    except UsageError as exc:
        return usage_error(parser, str(exc))
    samples = args.samples if args.samples is not None else (
        max(1, int(round(args.duration * args.rate))) if args.duration is not None else None)
    try:
        conf = make_config(args)
    except Exception as exc:
        return usage_error(parser, f"bad zenoh configuration: {exc}")
    zenoh.init_log_from_env_or("error")
    with stop_on_signals() as stop:
        try:
            main(conf, sims, rate=args.rate, speed=None if args.as_fast_as_possible else args.speed,
                 batch=args.batch, samples=samples, stop=stop)
        except zenoh.ZError as exc:
            print(f"{PROG}: zenoh: {exc}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(cli())
