"""The simulated plant's loops, described in one line each, and their registry entries.

A loop is ``ID=KIND[:key=value,...]`` (``area2/tic7=sopdt:seed=5,delay=4``), a kind of
:data:`loopwatch.sim.plants.PLANTS` and its keyword arguments; a fault is
``LOOP@WHEN:KIND[:magnitude]`` and a manual period ``LOOP@START-END``. ``loopwatch-plant`` and
``loopwatch demo`` both describe their loops so.

>>> loop = parse_loop("area2/tic7=sopdt:seed=5")
>>> loop.kind, loop.seed, model_for(loop)
('sopdt', 5, {'na': 1, 'nb': 1, 'nk': 4})
"""

from __future__ import annotations

import inspect
import math
import re
import zlib
from dataclasses import dataclass, field

import numpy as np
import yaml

from loopwatch.sim import plants
from loopwatch.spec import is_loop_id

#: The default set: the paper's DC motor, two variants of it, and the two plants of another kind.
DEFAULT_LOOPS = (
    "area1/dcmotor1=dc_motor",
    "area1/dcmotor2=dc_motor:gain=1.2,noise_std=0.02,time_scale=1.5",
    "area1/dcmotor3=dc_motor:gain=0.8,time_scale=0.75",
    "area2/fic101=fopdt",
    "area2/tic7=sopdt",
)
DEFAULT_KEY_PATTERN = "plant/{loop}/samples"

PAPER_MODEL = plants.PAPER_MODEL

# plant keywords that a loop spec may not set: the controller is a pair, and the sample period
# is set by --rate for every loop alike
_NOT_SETTABLE = {
    "controller": "the controller is a pair (c0, c1) and cannot be given here",
    "dt": "the sample period is 1/--rate for every loop",
}


class UsageError(ValueError):
    """A bad command-line argument; the message names it."""


# -- loop specs ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LoopDef:
    """One ``ID=KIND[:key=value,...]`` loop spec, parsed."""

    id: str
    kind: str
    kwargs: dict = field(default_factory=dict)
    seed: int | None = None  # given in the spec; else derived from --seed and the id
    text: str = ""

    def plant(self, seed: int | None = None) -> plants.ClosedLoop:
        s = self.seed if self.seed is not None else (0 if seed is None else seed)
        return plants.make_plant(self.kind, seed=s, **self.kwargs)


def _parameters(kind: str) -> dict[str, inspect.Parameter]:
    """The keywords a plant kind takes (its ``**options`` spelled out from SIMC_OPTIONS)."""
    params = {}
    for name, p in inspect.signature(plants.PLANTS[kind]).parameters.items():
        if p.kind is inspect.Parameter.VAR_KEYWORD:
            params.update(
                {
                    k: inspect.Parameter(k, inspect.Parameter.KEYWORD_ONLY, default=v)
                    for k, v in plants.SIMC_OPTIONS.items()
                }
            )
        elif name != "seed":
            params[name] = p
    return params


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
        raise UsageError(
            f"{where}: loop id {ident!r} must be '/'-separated chunks of [A-Za-z0-9_-]"
        )
    kind, _, params = rest.partition(":")
    kind = kind.strip()
    if kind not in plants.PLANTS:
        raise UsageError(
            f"{where}: unknown plant kind {kind!r}; expected one of {', '.join(sorted(plants.PLANTS))}"
        )
    allowed = _parameters(kind)
    kwargs: dict = {}
    seed = None
    for item in params.split(",") if params.strip() else []:
        name, eq, value = item.partition("=")
        name = name.strip()
        if not eq or not name:
            raise UsageError(f"{where}: expected key=value, got {item!r}")
        if name in _NOT_SETTABLE:
            raise UsageError(f"{where}: {name!r} cannot be set: {_NOT_SETTABLE[name]}")
        if name != "seed" and name not in allowed:
            names = sorted(["seed", *(n for n in allowed if n not in _NOT_SETTABLE)])
            raise UsageError(
                f"{where}: unknown parameter {name!r} of {kind}; expected one of {', '.join(names)}"
            )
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
        loop.plant()  # the plant's own checks (time_scale > 0, ...), now rather than mid-run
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
        raise UsageError(
            f"{where}: {text!r} is neither seconds ('120s') nor a sample index ('1200'), both >= 0"
        ) from None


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
        raise UsageError(
            f"{where}: expected LOOP@WHEN:KIND[:magnitude], e.g. area1/dcmotor1@120s:poles"
        )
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
        raise UsageError(
            f"{where}: expected LOOP@START-END in seconds, e.g. area1/dcmotor1@300-360"
        )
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
    if (
        loop.kind == "dc_motor"
        and np.allclose(plant.process_a, plants.DC_MOTOR_A)
        and np.allclose(plant.process_b, plants.DC_MOTOR_B)
    ):
        return {**PAPER_MODEL, "a": list(PAPER_MODEL["a"]), "b": list(PAPER_MODEL["b"])}
    return {"na": 1, "nb": 1, "nk": _delay_nk(plant)}


def liveliness_key(key: str) -> str:
    """The liveliness token of the publisher of ``key``: ``<key>/alive``, the daemon's cue that
    a publisher died (``quality.liveliness``)."""
    return f"{key}/alive"


def registry_entries(
    loops,
    *,
    key_pattern: str = DEFAULT_KEY_PATTERN,
    training_samples: int = 3000,
    window: int = 500,
    level: float = 0.001,
    lags: int = 20,
) -> list[dict]:
    """Registry entries matching what :func:`main` publishes for ``loops`` (specs or strings)."""
    entries = []
    for loop in parse_loops(loops):
        entries.append(
            {
                "id": loop.id,
                "samples": key_pattern.format(loop=loop.id),
                "model": model_for(loop),
                "undermodelling": {"lags": lags},
                "training": {"samples": training_samples},
                "test": {"window": window, "level": level},
                "quality": {"liveliness": liveliness_key(key_pattern.format(loop=loop.id))},
            }
        )
    return entries


def registry_yaml(entries: list[dict]) -> str:
    head = "# loopwatch registry, generated by loopwatch-plant --print-registry\n"
    return head + yaml.safe_dump({"loops": entries}, sort_keys=False, default_flow_style=None)
