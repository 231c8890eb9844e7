"""Time of all assessments of one loop over 3,600 samples, against numpy's FFT of that length.

Prints one JSON object: the median (and quartiles) over ``--repeats`` calls of
:func:`loopwatch.assess.assess` on simulated records (a healthy loop, an oscillating one and a
sticking valve, whose work differs: the shape methods only run on an oscillation), next to the
median of one ``numpy.fft.rfft`` of 3,600 samples measured in the same run, and their ratio
(of the wall times, and of the CPU times: on a loaded machine the CPU ratio is the steadier).
The issue's target is 20 ms a loop. BLAS is held to one thread (the assessments of many loops
are meant to share one core, and the AR fit's least squares would otherwise spread a 3,600-row
problem over threads that other work needs); ``cpu_ms`` is the process CPU time a call, which
the machine's other load disturbs less than the wall time.

Usage: ``python benchmarks/bench_assess.py [--repeats N] > result.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402  (after the thread limits, which numpy reads on import)

from loopwatch.assess import assess  # noqa: E402
from loopwatch.sim.assess_cases import SAMPLES, simulate_case  # noqa: E402

CASES = ("healthy_coloured", "external_60", "stiction_S3_J1")
TARGET_MS = 20.0


def timings(fn, repeats: int) -> tuple[list[float], list[float]]:
    """Wall and CPU milliseconds of each of ``repeats`` calls."""
    fn()  # warm caches and imports
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    return wall, cpu


def stats(ms: tuple[list[float], list[float]]) -> dict:
    wall, cpu = ms
    q1, med, q3 = np.percentile(wall, [25, 50, 75])
    return {
        "median_ms": float(med),
        "q1_ms": float(q1),
        "q3_ms": float(q3),
        "cpu_median_ms": float(np.median(cpu)),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args(argv)
    x = np.random.default_rng(0).standard_normal(SAMPLES)
    fft = stats(timings(lambda: np.fft.rfft(x), args.repeats * 10))
    result = {
        "samples": SAMPLES,
        "repeats": args.repeats,
        "target_ms": TARGET_MS,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "baseline_rfft": fft,
        "cases": {},
    }
    for name in CASES:
        c = simulate_case(name, 0)
        s = stats(
            timings(
                lambda: assess(
                    c.u,
                    c.y,
                    c.r,
                    sample_time=c.sample_time,
                    dead_time=c.dead_time,
                    u_limits=(0.0, 100.0),
                ),
                args.repeats,
            )
        )
        s["ratio_to_rfft"] = s["median_ms"] / fft["median_ms"]
        s["cpu_ratio_to_rfft"] = s["cpu_median_ms"] / fft["cpu_median_ms"]
        s["within_target"] = s["median_ms"] <= TARGET_MS
        s["cpu_within_target"] = s["cpu_median_ms"] <= TARGET_MS
        result["cases"][name] = s
    json.dump(result, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
