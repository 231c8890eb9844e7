"""False ``raised`` per 10^6 fault-free samples on the plant kinds and their variants, through the
daemon's runner at ``detection_tests.runner_spec`` (structure ``auto``, the CUSUMs, 5,000
training samples, extended as the runner asks).

The variants are the ones the false-alarm tables of ``docs/method.md`` quote beside
``detection_tests.PLANTS``: the loop in regulation with slower loads (``pole0.98`` to
``wander``, the pole 0.998), a slow and a fast reverse-acting loop, and the loop with a sticking
valve (``sticky_S``: stiction of ``S`` in units of the input, jump ``S / 2``) in training and
test alike, a loop that sticks from the start and is monitored as it is; and two conditions of
real loops: an external oscillation in the load (``external_P``, a sinusoid of ``P`` samples,
amplitude 0.05), and a measurement stored at a coarse resolution (``quantized_Q``).

For seed ``s`` the training record is seed ``1000 + s``, the test record seed ``2000 + s``
(``--samples`` samples, 200,000 by default), as in ``detection_tests.py``.

    python benchmarks/false_alarms.py pole0.99 --first 90 --last 120 > pole099.json

Prints one JSON object on stdout (a line a seed on stderr).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from collections import Counter
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from detection_tests import PLANTS, runner_events, runner_spec, runner_trained  # noqa: E402

from loopwatch.sim import plants  # noqa: E402
from loopwatch.sim.regulation import LoadDisturbedLoop, regulating_fopdt  # noqa: E402

#: regulating_fopdt's keyword arguments of each variant
REGULATING = {
    **{
        f"pole{p:g}": {"load_pole": p, "load_std": 0.032 * (1 - p * p) ** 0.5}
        for p in (0.98, 0.99, 0.995)
    },
    "wander": {"load_pole": 0.998, "load_std": 0.003},
    "slow": {
        "gain": 0.5,
        "tau": 60.0,
        "delay": 12,
        "noise_std": 0.01,
        "load_pole": 0.99,
        "load_std": 0.005,
        "mean_hold": 5000,
    },
    "fast_reverse": {
        "gain": -1.5,
        "tau": 5.0,
        "delay": 2,
        "noise_std": 0.05,
        "load_pole": 0.8,
        "load_std": 0.03,
        "mean_hold": 1000,
    },
}
#: the sticking valves' stiction, in units of the input (the regulating loop's default is 0.01)
STICKY = (0.01, 0.02, 0.04, 0.1, 0.2)
#: the periods (samples) of an external oscillation added to the regulating loop's load
EXTERNAL = (60, 200)
EXTERNAL_AMPLITUDE = 0.05  # about the load's own standard deviation (0.032) and more
#: the resolutions the measurement is stored at (the loop's noise is 0.02)
QUANTIZED = (0.01, 0.05)


class _External(LoadDisturbedLoop):
    """The loop in regulation with a sinusoid of ``period`` samples added to its load (a
    neighbouring loop's cycle), its phase from the seed."""

    def __init__(self, seed: int, period: float):
        base = regulating_fopdt(seed=seed)
        super().__init__(
            base.process_b,
            base.process_a,
            base.c0,
            base.c1,
            reference=base.reference,
            noise_std=base.noise_std,
            seed=seed,
            load_pole=base.load_pole,
            load_std=base.load_std,
            load_seed=seed + 9_000_011,
        )
        self._omega = 2.0 * math.pi / period
        self._phase = float(np.random.default_rng(seed + 5_000_003).uniform(0, 2 * math.pi))
        self._k, self._wave = 0, 0.0

    def step(self) -> tuple[float, float, float, float]:
        new = EXTERNAL_AMPLITUDE * math.sin(self._omega * self._k + self._phase)
        self._bias += new - self._wave  # an output offset, as the load is
        self._k, self._wave = self._k + 1, new
        return super().step()


class _Quantized:
    """A loop whose measurement is stored at the resolution ``q`` (a historian's or a
    transmitter's), the controller acting on the measurement itself."""

    def __init__(self, loop, q: float):
        self.loop, self.q = loop, q

    def run(self, n: int):
        tr = self.loop.run(n)
        return dataclasses.replace(tr, y=np.round(tr.y / self.q) * self.q)


def plant(kind: str):
    """A constructor ``seed -> loop`` of the plant kind ``kind``."""
    if kind in PLANTS:
        return PLANTS[kind][0]
    if kind in REGULATING:
        return lambda seed: regulating_fopdt(seed=seed, **REGULATING[kind])
    period = _number(kind[9:]) if kind.startswith("external_") else None
    if period in EXTERNAL:
        return lambda seed: _External(seed, period)
    q = _number(kind[10:]) if kind.startswith("quantized_") else None
    if q in QUANTIZED:
        return lambda seed: _Quantized(regulating_fopdt(seed=seed), q)
    s = _number(kind[7:]) if kind.startswith("sticky_") else None
    if s in STICKY:

        def sticky(seed: int):
            loop = regulating_fopdt(seed=seed)
            loop.schedule(plants.Fault("stiction", at=0, magnitude=s))
            return loop

        return sticky
    known = [
        *PLANTS,
        *REGULATING,
        *(f"sticky_{s:g}" for s in STICKY),
        *(f"external_{p:g}" for p in EXTERNAL),
        *(f"quantized_{q:g}" for q in QUANTIZED),
    ]
    raise SystemExit(f"unknown plant kind {kind!r}; expected one of {', '.join(known)}")


def _number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("kind", help="a plant kind (detection_tests.PLANTS) or a variant")
    p.add_argument("--first", type=int, default=0, help="the first seed")
    p.add_argument("--last", type=int, default=30, help="one past the last seed")
    p.add_argument("--samples", type=int, default=200_000, help="fault-free test samples a seed")
    args = p.parse_args(argv)
    make = plant(args.kind)
    spec = runner_spec(20)
    seeds: list[dict[str, Any]] = []
    for seed in range(args.first, args.last):
        tr = make(1000 + seed).run(spec.training.most())
        try:
            state = runner_trained(spec, tr)
        except RuntimeError as exc:  # training_failed: reported, not counted
            seeds.append({"seed": seed, "failed": str(exc)})
            continue
        events = runner_events(spec, state, make(2000 + seed).run(args.samples))
        seeds.append(
            {
                "seed": seed,
                "trained_on": int(state["last"]["t"]) + 1,
                # a loop its training cannot support says why instead of alarming
                "not_alarming": state.get("reason") or None,
                "raised": [test for _, test in events],
            }
        )
        print(json.dumps(seeds[-1]), file=sys.stderr, flush=True)
    counted = [s for s in seeds if "failed" not in s]
    raised = sum(len(s["raised"]) for s in counted)
    total = args.samples * len(counted)
    out = {
        "kind": args.kind,
        "seeds": [args.first, args.last],
        "samples": total,
        "raised": raised,
        "raised_per_1e6": raised * 1e6 / total if total else None,
        "by_test": dict(Counter(t for s in counted for t in s["raised"])),
        "trained_on": dict(Counter(s["trained_on"] for s in counted)),
        "not_alarming": sum(bool(s["not_alarming"]) for s in counted),
        "failed": [s for s in seeds if "failed" in s],
        "per_seed": {s["seed"]: len(s["raised"]) for s in counted},
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
