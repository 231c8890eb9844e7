"""What the CUSUMs cost at commissioning against the window test: one loop's fit, and with
``--after`` its false alarms.

An entry with the model's orders (``{na: 1, nb: 1, nk: <dead time>}``, the default 3,000
training samples at 1 s, so the default ARL0 of 604,800 samples) is fitted through
``LoopRunner.train`` as the daemon's fit thread does, once with ``test: {method: cusum}`` and
once with ``test: {method: window}``, alternating, on the simulated plant kinds of issue 11's
benchmark and of ``loopwatch-plant``. The daemon fits one loop at a time (``daemon.fitter``: one
thread), so a registration of many such loops needs their sum before the last is monitoring.
With ``--after N``, each fitted runner then takes N fault-free samples of the same record (in
blocks of 1,000) and its ``raised`` events are counted by test.

    OPENBLAS_NUM_THREADS=1 nice -n 10 python benchmarks/bench_cusum_fit.py [--seeds 3] \
        [--after 100000] > fit.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
import tracemalloc

import numpy as np

from loopwatch.monitor.runner import LoopRunner
from loopwatch.sim import plants
from loopwatch.sim.regulation import regulating_fopdt
from loopwatch.spec.registry import parse_entry
from loopwatch.wire import SampleBlock

TRAIN = 3000
METHODS = ("cusum", "window")
#: plant kind -> (record maker by seed, the model entry a user would give)
PLANTS = {
    "fopdt_regulation": (lambda s, n: regulating_fopdt(seed=s).run(n), {"na": 1, "nb": 1, "nk": 6}),
    "fopdt": (lambda s, n: plants.make_plant("fopdt", seed=s).run(n), {"na": 1, "nb": 1, "nk": 6}),
    "sopdt": (lambda s, n: plants.make_plant("sopdt", seed=s).run(n), {"na": 1, "nb": 1, "nk": 4}),
}


def fit_seconds(record, model: dict, method: str) -> tuple[float, LoopRunner]:
    entry = {"id": "bench/x", "samples": "bench/x", "model": model, "test": {"method": method}}
    r = LoopRunner(parse_entry(entry, "bench"), "bench")
    r.feed(block(record, 0, TRAIN))
    t0 = time.perf_counter()
    r.commission(r.train())
    return time.perf_counter() - t0, r


def block(record, a: int, b: int) -> SampleBlock:
    t = np.arange(a, b, dtype=float)  # 1 s sample period
    return SampleBlock(t, record.u[a:b].copy(), record.y[a:b].copy(), None, None, True)


def raised_after(r: LoopRunner, record) -> dict[str, int]:
    """The runner's ``raised`` events by test over the record after its training samples."""
    counts: dict[str, int] = {}
    for a in range(TRAIN, len(record.y), 1000):
        for e in r.feed(block(record, a, min(len(record.y), a + 1000))).alarms:
            if e["kind"] == "raised":
                counts[e["test"]] = counts.get(e["test"], 0) + 1
    return counts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--after", type=int, default=0, help="fault-free samples after training")
    args = ap.parse_args()
    out: dict = {"load_start": os.getloadavg(), "plants": {}}
    for kind, (make, model) in PLANTS.items():
        times: dict[str, list[float]] = {m: [] for m in METHODS}
        raised: dict[str, list[dict]] = {m: [] for m in METHODS}
        for seed in range(args.seeds):
            rec = make(seed, TRAIN + args.after)
            for method in METHODS:
                s, r = fit_seconds(rec, model, method)
                assert r.state == "monitoring", (kind, seed, method, r.reason)
                times[method].append(s)
                if args.after:
                    raised[method].append(raised_after(r, rec))
        rec = make(0, TRAIN)
        tracemalloc.start()
        fit_seconds(rec, model, "cusum")
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        out["plants"][kind] = {
            "fit_s": {k: [round(x, 3) for x in v] for k, v in times.items()},
            "median_s": {k: round(statistics.median(v), 3) for k, v in times.items()},
            "cusum_peak_traced_mb": round(peak / 2**20, 1),
        }
        if args.after:
            out["plants"][kind]["raised_per_seed"] = raised
    out["load_end"] = os.getloadavg()
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
