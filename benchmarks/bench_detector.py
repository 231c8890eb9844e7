"""Benchmark of the detector core: ``update()``, ``process()`` and ``fit()``.

Targets (from the issue):

* ``Detector.update(u, y)`` (the public API: it returns the detector, whose attributes hold
  the results): at most 2 us per sample, and no slower than river's
  ``drift.PageHinkley.update`` measured in the same run over the same Python loop;
* ``Detector.step(u, y)`` (the bare kernel, the daemon's hot path): reported beside it, to be
  compared with the ``update()`` figures of earlier runs (``benchmarks/README.md``);
* ``Detector.process(u, y)``: at most 100 ns per sample (1e6 samples);
* ``Detector.fit`` on 5000 training samples with L=30 (diagonal estimator): under 100 ms.

Our loop and the baseline's are interleaved repeat by repeat (in alternating order), so that
the noise of a shared machine hits both alike; every figure is the median over the repeats.

    python benchmarks/bench_detector.py            # ~30 s
    python benchmarks/bench_detector.py --quick    # ~10 s smoke run

Prints one JSON object on stdout; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import emit, environment, load_average, log, median, package_version, ratio  # noqa: E402

from loopwatch.sim.plants import PAPER_MODEL  # noqa: E402

UPDATE_TARGET_NS = 2000.0
PROCESS_TARGET_NS = 100.0
FIT_TARGET_MS = 100.0
MODEL = PAPER_MODEL  # the paper's model (13)
WINDOW = 500


def make_spec(lags: int, estimator: str = "diagonal", training: int = 5000):
    from loopwatch import LoopSpec

    return LoopSpec.model_validate(
        {
            "model": MODEL,
            "undermodelling": {"lags": lags, "estimator": estimator},
            "training": {"samples": training},
            "test": {"window": WINDOW, "level": 0.001},
        }
    )


def fitted_detector(lags: int, seed: int):
    from loopwatch import Detector
    from loopwatch.sim import plants

    train = plants.dc_motor(seed=seed).run(5000)
    return Detector(make_spec(lags)).fit(train.u, train.y)


def time_loop(fn, pairs, first_only: bool) -> float:
    """ns per sample of calling ``fn`` over ``pairs``; the loop is the same for both callers."""
    gc_was = gc.isenabled()
    gc.disable()
    try:
        if first_only:
            t0 = time.perf_counter_ns()
            for a, _b in pairs:
                fn(a)
            t1 = time.perf_counter_ns()
        else:
            t0 = time.perf_counter_ns()
            for a, b in pairs:
                fn(a, b)
            t1 = time.perf_counter_ns()
    finally:
        if gc_was:
            gc.enable()
    return (t1 - t0) / len(pairs)


def time_empty(pairs) -> float:
    t0 = time.perf_counter_ns()
    for _a, _b in pairs:
        pass
    return (time.perf_counter_ns() - t0) / len(pairs)


def pagehinkley():
    """river's PageHinkley().update, or None when river (the ``bench`` extra) is missing."""
    try:
        from river.drift import PageHinkley
    except ImportError:
        return None
    return PageHinkley().update


def bench_update(lags: int, pairs, repeats: int) -> dict:
    det = fitted_detector(lags, seed=1)
    update = det.update  # the public API: a method that returns the detector
    step = det.step  # the bare kernel closure
    ph = pagehinkley()
    if ph is None:
        log("river is not installed: update() is measured without its baseline")
        ph = lambda x: None  # noqa: E731  (stands in so that the loop is the same)
    # warm both (first calls build caches, page memory in)
    time_loop(update, pairs[:5000], False)
    time_loop(step, pairs[:5000], False)
    time_loop(ph, pairs[:5000], True)
    ours, steps, theirs, empty, paired, step_paired = [], [], [], [], [], []
    for r in range(repeats):
        if r % 2 == 0:
            a = time_loop(update, pairs, False)
            c = time_loop(step, pairs, False)
            b = time_loop(ph, pairs, True)
        else:
            b = time_loop(ph, pairs, True)
            c = time_loop(step, pairs, False)
            a = time_loop(update, pairs, False)
        ours.append(a)
        steps.append(c)
        theirs.append(b)
        paired.append(a / b)
        step_paired.append(c / b)
        empty.append(time_empty(pairs))
        log(
            f"update L={lags} repeat {r + 1}/{repeats}: update {a:.0f} ns, step {c:.0f} ns, "
            f"PageHinkley {b:.0f} ns"
        )
    med, ph_med = median(ours), median(theirs)
    ratio_med = median(paired)
    if pagehinkley() is None:
        return {
            "ns_per_sample": med,
            "target_ns": UPDATE_TARGET_NS,
            "meets_absolute": med <= UPDATE_TARGET_NS,
            "meets_baseline": None,
            "meets_target": None,
            "pagehinkley_ns_per_sample": None,
            "error": "river is not installed (pip install -e .[bench])",
            "repeats_ns": ours,
        }
    return {
        "ns_per_sample": med,
        "step_ns_per_sample": median(steps),
        "ratio_step_to_pagehinkley": median(step_paired),
        "target_ns": UPDATE_TARGET_NS,
        "pagehinkley_ns_per_sample": ph_med,
        "ratio_ours_to_pagehinkley": ratio_med,
        "ratio_of_medians": ratio(med, ph_med),
        "target_ratio": 1.0,
        "meets_absolute": med <= UPDATE_TARGET_NS,
        "meets_baseline": ratio_med <= 1.0,
        "meets_target": med <= UPDATE_TARGET_NS and ratio_med <= 1.0,
        "loop_overhead_ns": median(empty),
        "repeats_ns": ours,
        "step_repeats_ns": steps,
        "pagehinkley_repeats_ns": theirs,
        "paired_ratios": paired,
    }


def bench_process(n: int, repeats: int) -> dict:
    from loopwatch.sim import plants

    det = fitted_detector(20, seed=1)
    log(f"process: simulating {n} samples")
    trace = plants.dc_motor(seed=3).run(n)
    u, y = trace.u, trace.y
    det.process(u[:10000], y[:10000])  # warm
    times = []
    for r in range(repeats):
        t0 = time.perf_counter_ns()
        det.process(u, y)
        times.append((time.perf_counter_ns() - t0) / n)
        log(f"process repeat {r + 1}/{repeats}: {times[-1]:.1f} ns/sample")
    med = median(times)
    return {
        "ns_per_sample": med,
        "target_ns": PROCESS_TARGET_NS,
        "meets_target": med <= PROCESS_TARGET_NS,
        "samples": n,
        "lags": 20,
        "window": WINDOW,
        "repeats_ns": times,
    }


def bench_fit(estimator: str, repeats: int, target: bool) -> dict:
    from loopwatch import Detector
    from loopwatch.sim import plants

    spec = make_spec(30, estimator)
    traces = [plants.dc_motor(seed=100 + r).run(5000) for r in range(repeats + 1)]
    times = []
    for r, tr in enumerate(traces):
        t0 = time.perf_counter()
        Detector(spec).fit(tr.u, tr.y)
        times.append((time.perf_counter() - t0) * 1e3)
        log(
            f"fit {estimator} {'(first, not counted) ' if r == 0 else ''}{r}/{repeats}: {times[-1]:.1f} ms"
        )
    first, warm = times[0], times[1:]
    med = median(warm)
    # the first fit of a series is slower (OpenBLAS's threads wake up, caches fill): reported apart
    out = {
        "ms": med,
        "first_ms": first,
        "min_ms": min(warm),
        "max_ms": max(warm),
        "repeats_ms": warm,
        "samples": 5000,
        "lags": 30,
        "estimator": estimator,
    }
    if target:
        out.update(target_ms=FIT_TARGET_MS, meets_target=med < FIT_TARGET_MS)
    else:
        out["note"] = "for information; the target is for the diagonal estimator"
    return out


def fit_single_thread_blas(repeats: int) -> dict:
    """The same fit in a child process with OpenBLAS limited to one thread (the variable must
    be set before numpy loads): on a shared 2-core machine OpenBLAS's worker threads can spin
    against other processes and make the fit's matrix-vector products erratic."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    cmd = [sys.executable, os.path.abspath(__file__), "--fit-only", "--repeats", str(repeats)]
    try:
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
        if out.returncode != 0:
            return {"error": out.stderr.strip().splitlines()[-1:] or f"exit {out.returncode}"}
        res = json.loads(out.stdout)
        res["note"] = "for information: OPENBLAS_NUM_THREADS=1 in a child process"
        return res
    except (subprocess.TimeoutExpired, ValueError, OSError) as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--quick", action="store_true", help="a ~10 s smoke run with fewer, smaller repeats"
    )
    p.add_argument(
        "--repeats",
        type=int,
        help="interleaved repeats of update() (default 15, quick 7); "
        "process() and fit() take 7 (quick 3)",
    )
    p.add_argument(
        "--samples", type=int, help="samples per update() repeat (default 100000, quick 30000)"
    )
    p.add_argument(
        "--process-samples", type=int, help="samples per process() call (default 1e6, quick 2e5)"
    )
    p.add_argument("--fit-only", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    repeats = args.repeats or (7 if args.quick else 15)
    n_update = args.samples or (30_000 if args.quick else 100_000)
    fits = 3 if args.quick else 7
    if args.fit_only:
        emit(bench_fit("diagonal", args.repeats or fits, target=True))
        return 0
    n_process = args.process_samples or (200_000 if args.quick else 1_000_000)

    from loopwatch.sim import plants

    started = time.perf_counter()
    env = environment()
    env.update(river=package_version("river"), loopwatch=package_version("loopwatch"))
    log(f"simulating {n_update} test samples for update()")
    trace = plants.dc_motor(seed=2).run(n_update)
    pairs = list(zip(trace.u.tolist(), trace.y.tolist()))

    result: dict = {
        "benchmark": "detector",
        "quick": args.quick,
        "update_repeats": repeats,
        "update_samples_per_repeat": n_update,
        "model": MODEL,
        "window": WINDOW,
        "environment": env,
    }
    result["update"] = {f"L{lags}": bench_update(lags, pairs, repeats) for lags in (20, 30)}
    result["process"] = bench_process(n_process, fits)
    result["fit"] = {
        "diagonal": bench_fit("diagonal", fits, target=True),
        "marginal": bench_fit("marginal", max(1, fits // 2), target=False),
    }
    log("fit again with one OpenBLAS thread, in a child process")
    result["fit"]["diagonal_one_blas_thread"] = fit_single_thread_blas(fits)
    checks = {
        "update_L20": result["update"]["L20"]["meets_target"],
        "update_L30": result["update"]["L30"]["meets_target"],
        "process": result["process"]["meets_target"],
        "fit_diagonal": result["fit"]["diagonal"]["meets_target"],
    }
    result["meets_targets"] = checks
    result["all_targets_met"] = all(v is True for v in checks.values())
    env["loadavg_end"] = load_average()
    result["seconds"] = time.perf_counter() - started
    emit(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
