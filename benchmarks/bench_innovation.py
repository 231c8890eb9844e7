"""Speed of issue 11's whitened-innovation monitor: streaming update, whole-record pass, fit.

Targets (issue 11):

* ``update(u, y)`` with whitening and the four CUSUMs (``core.innovation_kernel``, compiled; the
  generated Python it replaced timed beside it as ``python_ns_per_sample``): at most
  1.5 us a sample and at most 1.3 x river's ``drift.PageHinkley.update`` timed in the same run
  over the same Python loop (paired, alternating order, median of the per-repeat ratios);
* the whole-record pass (``InnovationMonitor.alarms``: innovations, CUSUMs and the score test,
  numpy): at most 150 ns a sample on 10^6 samples;
* ``InnovationMonitor.fit`` with structure selection (dead time up to 60) on 5,000 samples: at
  most 300 ms (median over fits on different seeds).

All on the loop in regulation (``sim.regulation.regulating_fopdt``), whose selected structure is
reported, and the fit also on ``loopwatch-plant``'s FOPDT under its square wave
(``sim.plants.fopdt``, ``fit_plain_fopdt``), whose poorly whitened innovations make the
calibration's bootstrap alarm often, and on the loop with a slow load (pole 0.99,
``fit_slow_load``), whose noise order is long; ``update`` also on a model with a 40-sample dead
time (the kernel's ring path) and one with a noise order of 40.
``--input`` gives the undermodelling term's form (default ``level``, the spec's).

    python benchmarks/bench_innovation.py            # ~1 min
    python benchmarks/bench_innovation.py --quick    # smoke run

Prints one JSON object on stdout; progress on stderr.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import emit, environment, load_average, log, median  # noqa: E402
from bench_detector import pagehinkley, time_empty, time_loop  # noqa: E402

UPDATE_TARGET_NS = 1500.0
UPDATE_RATIO_TARGET = 1.3
PROCESS_TARGET_NS = 150.0
FIT_TARGET_MS = 300.0


def fitted(seed: int, structure=None, change: bool = False):
    from loopwatch.core.innovation import InnovationMonitor
    from loopwatch.sim.regulation import regulating_fopdt

    loop = regulating_fopdt(seed=seed)
    tr = loop.run(5000)
    mon = InnovationMonitor.fit(tr.u, tr.y, arl0=604_800, structure=structure, input_change=change)
    return mon, loop


def bench_update(structure, n: int, repeats: int, change: bool) -> dict:
    from loopwatch.core.innovation_kernel import build

    mon, loop = fitted(1, structure, change)
    test = loop.run(n)
    pairs = list(zip(test.u.tolist(), test.y.tolist()))
    update = build(mon, compiled=True)
    generated = build(mon, compiled=False)  # the reference kernel: what the C one replaced
    ph = pagehinkley()
    if ph is None:
        raise SystemExit("river is not installed: pip install -e '.[bench]'")
    time_loop(update, pairs[:5000], False)
    time_loop(generated, pairs[:5000], False)
    time_loop(ph, pairs[:5000], True)
    ours, theirs, python, paired, python_paired, empty = [], [], [], [], [], []
    for r in range(repeats):
        if r % 2 == 0:
            a, b = time_loop(update, pairs, False), time_loop(ph, pairs, True)
            c = time_loop(generated, pairs, False)
        else:
            c = time_loop(generated, pairs, False)
            b, a = time_loop(ph, pairs, True), time_loop(update, pairs, False)
        ours.append(a)
        theirs.append(b)
        python.append(c)
        paired.append(a / b)
        python_paired.append(c / b)
        empty.append(time_empty(pairs))
        log(
            f"update {structure or 'auto'} {r + 1}/{repeats}: ours {a:.0f} ns, "
            f"generated Python {c:.0f} ns, PageHinkley {b:.0f} ns"
        )
    s = mon.structure
    med, ratio_med = median(ours), median(paired)
    return {
        "structure": {"na": s.na, "nb": s.nb, "nk": s.nk, "nd": s.nd},
        "ns_per_sample": med,
        "target_ns": UPDATE_TARGET_NS,
        "pagehinkley_ns_per_sample": median(theirs),
        "ratio_ours_to_pagehinkley": ratio_med,
        "ratio_target": UPDATE_RATIO_TARGET,
        "python_ns_per_sample": median(python),
        "python_ratio_to_pagehinkley": median(python_paired),
        "loop_overhead_ns": median(empty),
        "meets_target": med <= UPDATE_TARGET_NS and ratio_med <= UPDATE_RATIO_TARGET,
        "repeats_ns": ours,
        "repeats_pagehinkley_ns": theirs,
    }


def bench_process(n: int, repeats: int, change: bool) -> dict:
    mon, loop = fitted(2, change=change)
    test = loop.run(n)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        mon.alarms(test.u, test.y)
        times.append((time.perf_counter_ns() - t0) / n)
    med = median(times)
    return {
        "samples": n,
        "ns_per_sample": med,
        "target_ns": PROCESS_TARGET_NS,
        "meets_target": med <= PROCESS_TARGET_NS,
        "repeats_ns": times,
    }


def bench_fit(repeats: int, change: bool, plant: str = "regulating") -> dict:
    from loopwatch.core.innovation import InnovationMonitor
    from loopwatch.sim.plants import fopdt
    from loopwatch.sim.regulation import regulating_fopdt

    makers = {
        "regulating": regulating_fopdt,
        "plain": fopdt,
        # the load pole 0.99: a noise order of 20-60 (core.noise.select_noise_order)
        "slow_load": lambda seed: regulating_fopdt(
            seed=seed, load_pole=0.99, load_std=0.032 * 0.0199**0.5
        ),
    }
    make = makers[plant]
    records = [make(seed=100 + r).run(5000) for r in range(repeats)]
    times = []
    for tr in records:
        t0 = time.perf_counter()
        InnovationMonitor.fit(tr.u, tr.y, arl0=604_800, input_change=change)
        times.append((time.perf_counter() - t0) * 1e3)
        log(f"fit {plant} {len(times)}/{repeats}: {times[-1]:.0f} ms")
    med = median(times)
    return {
        "training_samples": 5000,
        "ms": med,
        "max_ms": max(times),
        "target_ms": FIT_TARGET_MS,
        "meets_target": med <= FIT_TARGET_MS,
        "repeats_ms": times,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument(
        "--input",
        choices=("level", "change"),
        default="level",
        help="undermodelling.input (default level, the spec's)",
    )
    args = p.parse_args(argv)
    change = args.input == "change"
    started = time.perf_counter()
    n_up, r_up = (20_000, 3) if args.quick else (100_000, 9)
    n_pr, r_pr = (100_000, 2) if args.quick else (1_000_000, 5)
    r_fit = 3 if args.quick else 9
    result = {
        "environment": environment(),
        "load_average_start": load_average(),
        "undermodelling_input": args.input,
        "update": {
            "auto": bench_update(None, n_up, r_up, change),
            "dead_time_40": bench_update({"na": 1, "nb": 2, "nk": 40, "nd": 4}, n_up, r_up, change),
            # a slow load's whitening: 40 lags in the innovation and in u_f
            "noise_order_40": bench_update(
                {"na": 1, "nb": 1, "nk": 5, "nd": 40}, n_up, r_up, change
            ),
        },
        "process": bench_process(n_pr, r_pr, change),
        "fit": bench_fit(r_fit, change),
        # loopwatch-plant's FOPDT under a square wave: innovations that cross often
        "fit_plain_fopdt": bench_fit(r_fit, change, "plain"),
        "fit_slow_load": bench_fit(r_fit, change, "slow_load"),
    }
    result["load_average_end"] = load_average()
    result["seconds"] = time.perf_counter() - started
    emit(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
