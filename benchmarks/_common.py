"""Helpers shared by the benchmark scripts: ports, zenoh configs, statistics, JSON output.

The benchmarks are scripts, not tests. Each prints one JSON object on stdout and its progress on
stderr, so that ``python benchmarks/bench_x.py > result.json`` keeps only the figures.
"""

from __future__ import annotations

import json
import math
import os
import platform
import socket
import subprocess
import sys
import time

#: every zenoh endpoint of the benchmarks is on loopback
HOST = "127.0.0.1"


def log(*parts) -> None:
    """Progress on stderr, with the seconds since the script started."""
    print(f"[{time.perf_counter() - _T0:7.2f}s]", *parts, file=sys.stderr, flush=True)


_T0 = time.perf_counter()


def free_port() -> int:
    """A TCP port on loopback that was free a moment ago."""
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    return f"tcp/{HOST}:{port}"


def zenoh_config(mode: str, *, listen: int | None = None, connect: int | None = None):
    """A zenoh Config on loopback with multicast scouting off (zenoh imported only when used)."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps([endpoint(listen)]))
    if connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps([endpoint(connect)]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def router_config(port: int):
    return zenoh_config("router", listen=port)


def client_config(port: int):
    return zenoh_config("client", connect=port)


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

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    except Exception:
        pass


def stop_process(proc: subprocess.Popen | None, timeout: float = 10.0) -> int | None:
    """Terminate, wait up to ``timeout`` s, then kill; returns the exit code."""
    if proc is None:
        return None
    if proc.poll() is None:
        try:
            proc.terminate()
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                pass
    return proc.returncode


def wait_until(condition, timeout: float, interval: float = 0.05):
    """Poll ``condition`` until it returns something truthy, at most ``timeout`` s; returns
    its last value (falsy on time-out)."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value or time.monotonic() >= deadline:
            return value
        time.sleep(interval)
