"""Seeded detection experiments: false alarms and detection delays on the simulated plants.

Prints one JSON object. For each plant, calibration, window and level it reports, over several
seeds (training record and test record from different seeds):

* ``h0_window_rejection``: the fraction of full fault-free windows that reject H0 (11);
* ``episodes_per_1e5``: alarm episodes (``raised`` events, with the loop's on- and off-delays)
  per 10^5 fault-free samples, which is what an operator sees;
* ``delay``: samples from each fault to the first ``raised`` after it (null: not detected
  within the record).

Usage: ``python benchmarks/detection.py [--quick] [--seeds K] [--samples N]``.

The comparison of this window test with the whitened-innovation tests (CUSUMs, the local
approach's score test) on the loop in regulation and the Tennessee Eastman records is
``benchmarks/detection_tests.py`` (issue 11; table in ``docs/method.md``).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from loopwatch import Detector, LoopSpec
from loopwatch.monitor.alarms import AlarmTracker
from loopwatch.sim import plants

MODELS = {
    # the paper's model (13) for its plant; identified first-order models for the others
    "dc_motor": {"a": [-0.8930], "b": [0.1067], "nk": 1},
    "fopdt": {"na": 1, "nb": 1, "nk": 6},
    "sopdt": {"na": 1, "nb": 1, "nk": 4},
}
FAULTS = ("poles", "gain", "bias", "drift", "noise", "stiction", "deadband")


def spec(
    kind: str, window: int, level: float, calibration: str, train: int, on_delay: int
) -> LoopSpec:
    return LoopSpec.model_validate(
        {
            "model": MODELS[kind],
            "undermodelling": {"lags": 20},
            "training": {"samples": train},
            "test": {"window": window, "level": level, "calibration": calibration},
            "alarm": {"on_delay": on_delay},
        }
    )


def episodes(det: Detector, out, on_delay: int, off_delay: int) -> list[int]:
    """Sample indices of the ``raised`` events of the variance test over a processed record."""
    tracker = AlarmTracker("x", on_delay=on_delay, off_delay=off_delay)
    tested = ~np.isnan(out.statistic)
    th = det.thresholds
    decisions = [("variance", out.alarm, out.statistic, th.lower, th.upper)]
    events = tracker.observe_many(decisions, tested, np.arange(len(out.alarm)))
    return [int(e["t"]) for e in events if e["kind"] == "raised"]


def experiment(kind, window, level, calibration, seeds, n, train, on_delay, faults):
    s = spec(kind, window, level, calibration, train, on_delay)
    off_delay = window
    rej, eps, delays = [], [], {f: [] for f in faults}
    for seed in seeds:
        tr = plants.make_plant(kind, seed=1000 + seed).run(train)
        det = Detector(s).fit(tr.u, tr.y)
        state = det.to_state()
        test = plants.make_plant(kind, seed=2000 + seed).run(n)
        out = det.process(test.u, test.y)
        full = ~np.isnan(out.statistic)
        rej.append(float(out.alarm[full].mean()))
        eps.append(len(episodes(det, out, on_delay, off_delay)) / (full.sum() / 1e5))
        for f in faults:
            at = 2 * window
            loop = plants.make_plant(kind, seed=3000 + seed)
            loop.schedule(plants.Fault(f, at=at))
            tr_f = loop.run(at + 3000)
            det_f = Detector.from_state(state)
            out_f = det_f.process(tr_f.u, tr_f.y)
            after = [k - at for k in episodes(det_f, out_f, on_delay, off_delay) if k >= at]
            # a raise already standing at the fault counts as no detection of it
            delays[f].append(after[0] if after else None)
    return {
        "plant": kind,
        "calibration": calibration,
        "window": window,
        "level": level,
        "on_delay": on_delay,
        "h0_window_rejection": {"median": float(np.median(rej)), "min": min(rej), "max": max(rej)},
        "episodes_per_1e5": {"median": float(np.median(eps)), "min": min(eps), "max": max(eps)},
        "delay": {f: d for f, d in delays.items()},
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="one seed, short records")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--samples", type=int, default=100_000, help="fault-free test samples per seed")
    p.add_argument("--train", type=int, default=3000)
    args = p.parse_args(argv)
    seeds = range(1 if args.quick else args.seeds)
    n = 20_000 if args.quick else args.samples
    grid = [
        (k, w, lv, c, d)
        for k in MODELS
        for c in ("chi2", "scaled")
        for (w, lv, d) in ((500, 0.05, 1), (500, 0.001, 1), (500, 0.001, 100), (500, 1e-4, 100))
    ]
    if args.quick:
        grid = grid[:2]
    results = []
    for k, w, lv, c, d in grid:
        print(f"{k} {c} N={w} level={lv} on_delay={d}", file=sys.stderr, flush=True)
        with_faults = (lv, d) in (
            (0.001, 1),
            (1e-4, 100),
        )  # the paper-like setting and the defaults
        results.append(
            experiment(k, w, lv, c, seeds, n, args.train, d, FAULTS if with_faults else ())
        )
    print(
        json.dumps(
            {
                "seeds": len(seeds),
                "samples_per_seed": n,
                "train": args.train,
                "lags": 20,
                "results": results,
            },
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
