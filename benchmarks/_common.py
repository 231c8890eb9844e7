"""Helpers shared by the benchmark scripts: statistics, JSON output, processes (ports and zenoh
configs come from ``loopwatch.testing``, shared with the tests).

The benchmarks are scripts, not tests. Each prints one JSON object on stdout and its progress on
stderr, so that ``python benchmarks/bench_x.py > result.json`` keeps only the figures.
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import time

# ports, loopback configs and ending a process are shared with the tests (loopwatch.testing)
from loopwatch.testing import HOST, client_config, endpoint, free_port, router_config, zenoh_config  # noqa: F401
from loopwatch.testing.processes import stop_process  # noqa: F401


def log(*parts) -> None:
    """Progress on stderr, with the seconds since the script started."""
    print(f"[{time.perf_counter() - _T0:7.2f}s]", *parts, file=sys.stderr, flush=True)


_T0 = time.perf_counter()


# -- statistics ------------------------------------------------------------------------------------


def median(xs):
    xs = sorted(x for x in xs if x is not None and x == x)
    if not xs:
        return None
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


def percentile(xs, q: float):
    """The q-th percentile (0..100) by linear interpolation between order statistics."""
    xs = sorted(xs)
    if not xs:
        return None
    pos = (len(xs) - 1) * q / 100.0
    lo, hi = math.floor(pos), math.ceil(pos)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


def ratio(a, b):
    if a is None or b is None or b == 0:
        return None
    return a / b


def rounded(x, digits: int = 3):
    """Round floats (recursively) for readable JSON; NaN and inf become null."""
    if isinstance(x, bool) or x is None:
        return x
    if isinstance(x, float):
        if not math.isfinite(x):
            return None
        return round(x, digits) if abs(x) >= 1 else float(f"{x:.{digits + 1}g}")
    if isinstance(x, dict):
        return {k: rounded(v, digits) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [rounded(v, digits) for v in x]
    return x


def emit(result: dict) -> None:
    """The one JSON object on stdout."""
    sys.stdout.write(json.dumps(rounded(result), indent=2, allow_nan=False) + "\n")
    sys.stdout.flush()


def environment() -> dict:
    """What the figures depend on: interpreter, libraries, machine and its load."""
    info = {
        "python": platform.python_version(),
        "implementation": platform.python_implementation(),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "OPENBLAS_CORETYPE_set": "OPENBLAS_CORETYPE" in os.environ,
        "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE"),
        "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
    }
    try:
        import numpy

        info["numpy"] = numpy.__version__
    except ImportError:
        info["numpy"] = None
    info["loadavg_start"] = load_average()
    return info


def load_average():
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


def package_version(name: str):
    try:
        from importlib.metadata import version

        return version(name)
    except Exception:
        return None


# -- processes ---------------------------------------------------------------------------------------


def die_with_parent() -> None:
    """A ``preexec_fn``: the child gets SIGTERM when the benchmark dies, even by SIGKILL, so that
    no daemon or router is left behind (Linux only; elsewhere a no-op)."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:
        pass


def wait_until(condition, timeout: float, interval: float = 0.05):
    """Poll ``condition`` until it returns something truthy, at most ``timeout`` s; returns
    its last value (falsy on time-out)."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value or time.monotonic() >= deadline:
            return value
        time.sleep(interval)
