"""A training loop's saved state: its bytes and the time to pack and restore it.

A loop in training carries its training record in the state that the daemon writes to disk and
publishes to the other daemons every flush interval; an extended training (``training.max_samples``)
makes that record up to 8 times longer. For records of ``--lengths`` samples this times
``msgpack.packb(runner.to_state())`` and the restore of a runner from it, and, as the baseline
in the same run, the same state with the record as lists of floats (how it was saved before
session 13). Medians of ``--repeats`` runs.

Usage: ``python benchmarks/bench_state.py [--lengths 3000,12000,24000] [--repeats 30]``
(prints one JSON object).
"""

from __future__ import annotations

import argparse
import time

import msgpack
import numpy as np
from _common import emit, environment, load_average, median

from loopwatch.monitor.runner import LoopRunner
from loopwatch.spec.registry import parse_entry
from loopwatch.wire import SampleBlock


def timed(fn, repeats: int) -> float:
    """The median seconds of ``fn()``."""
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return median(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--lengths", default="3000,12000,24000")
    p.add_argument("--repeats", type=int, default=30)
    args = p.parse_args(argv)
    rows = []
    for n in map(int, args.lengths.split(",")):
        spec = parse_entry(
            {
                "id": "b/s",
                "samples": "p/b/s",
                "model": {"na": 1, "nb": 1},
                "training": {"samples": n + 1},
            },
            "bench",
        )
        rng = np.random.default_rng(n)
        r = LoopRunner(spec, "bench")
        r.feed(
            SampleBlock(
                np.arange(n, dtype=float), rng.normal(size=n), rng.normal(size=n), None, None, True
            )
        )
        state = r.to_state()
        lists = {
            **state,
            "training": {
                k: np.frombuffer(v, "<f8").tolist() if isinstance(v, bytes) else v
                for k, v in state["training"].items()
            },
        }
        packed, packed_lists = msgpack.packb(state), msgpack.packb(lists)
        row = {
            "samples": n,
            "bytes": len(packed),
            "bytes_lists": len(packed_lists),
            "pack_ms": 1e3 * timed(lambda: msgpack.packb(r.to_state()), args.repeats),
            "pack_lists_ms": 1e3 * timed(lambda: msgpack.packb(lists), args.repeats),
            "restore_ms": 1e3
            * timed(lambda: LoopRunner(spec, "bench", msgpack.unpackb(packed)), args.repeats),
            "restore_lists_ms": 1e3
            * timed(lambda: LoopRunner(spec, "bench", msgpack.unpackb(packed_lists)), args.repeats),
        }
        row["pack_ratio"] = row["pack_lists_ms"] / row["pack_ms"]
        rows.append(row)
    emit({"environment": environment(), "states": rows, "loadavg_end": load_average()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
