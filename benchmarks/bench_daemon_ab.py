"""Paired comparison of daemons' sample paths: several daemons up at once, their runs interleaved.

``bench_daemon.py`` measures one daemon a run; on a shared machine two runs a minute apart differ
by more than most changes do. This script starts one daemon per ``--config`` (each with its
own load generator and baseline router, as ``bench_daemon.Bench`` sets them up), trains them,
then in each round runs every daemon once (the order rotated round by round), single-sample
messages and batches of 1000, with a pause after each run so that one daemon's once-a-second
assessing pass does not fall in another's run. Each round starts with the raw echo baseline of
the first config's router. The paired ratios of round-by-round figures are what to read.

    python benchmarks/bench_daemon_ab.py --config main:.:off --config on:.:on
    python benchmarks/bench_daemon_ab.py --config base:../wt-base:off --config main:.:off \\
        --kinds batched
    python benchmarks/bench_daemon_ab.py --method cusum --config c:.:off \\
        --config py:.:off:LOOPWATCH_KERNEL=python

A config is ``LABEL:TREE:ASSESS[:NAME=VALUE...]``: TREE a source tree (its ``service`` goes on
the daemon's ``PYTHONPATH``), ASSESS ``off``, ``on`` (``assess: {enabled: true}``) or ``ring``
(enabled, but ``every`` a million samples: the ring without a refresh), and environment
variables for the daemon (``LOOPWATCH_RECOVER_TIMEOUT=0``, say). Prints one JSON object on
stdout (each round's figures and a summary of the paired ratios); progress, each round's line
among it, on stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from statistics import median

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import bench_daemon as bd  # noqa: E402
from _common import log  # noqa: E402


def ring_entry(samples: str, assess: bool = False, _entry=bd.loop_entry) -> dict:
    """A loop entry whose assessments are on but never due: the ring's cost alone."""
    entry = _entry(samples, assess)
    if assess:
        entry["assess"] = {"enabled": True, "every": 1_000_000}
    return entry


#: the environment variables the configs set, cleared before the next config's daemon starts
_SET = {"LOOPWATCH_RECOVER_TIMEOUT"}


def start(config: str, method: str = "window") -> tuple[str, bd.Bench]:
    label, tree, assess, *env = config.split(":")
    if assess not in ("off", "on", "ring"):
        raise SystemExit(f"--config {config}: ASSESS is off, on or ring, not {assess!r}")
    tree = os.path.abspath(tree)
    os.environ["PYTHONPATH"] = f"{tree}/service:{tree}"
    for name in _SET:  # a config's variables are its own daemon's
        os.environ.pop(name, None)
    for kv in env:
        name, _, value = kv.partition("=")
        os.environ[name] = value
        _SET.add(name)
    args = argparse.Namespace(assess=assess != "off", method=method, quick=True)
    bd.use_method(method)
    bench = bd.Bench(args, tempfile.mkdtemp(prefix=f"loopwatch-ab-{label}-"))
    entry = bd.loop_entry
    if assess == "ring":
        bd.loop_entry = ring_entry  # the registry is written in start()
    try:
        bench.start()
    finally:
        bd.loop_entry = entry
    bench.train()
    bench.run_daemon([0], 5000)  # warm-up
    bench.run_daemon([1], 50, 1000)
    log(f"{label} up ({tree}, assessments {assess})")
    return label, bench


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", action="append", required=True, help="LABEL:TREE:ASSESS[:N=V...]")
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--single", type=int, default=50_000, help="single-sample messages a run")
    p.add_argument("--batches", type=int, default=500, help="batches of 1000 a run")
    p.add_argument("--pause", type=float, default=1.5, help="seconds after each run")
    p.add_argument("--kinds", default="single,batched")
    p.add_argument("--method", choices=("window", "cusum"), default="window", help="test.method")
    a = p.parse_args()
    kinds = a.kinds.split(",")
    benches: list[tuple[str, bd.Bench]] = []
    rows = []
    try:
        for config in a.config:
            benches.append(start(config, a.method))
        for r in range(a.rounds):
            k = r % len(benches)
            row: dict = {"round": r, "loadavg": os.getloadavg()[0]}
            row["echo"] = benches[0][1].run_echo(a.single)["messages_per_s"]
            for label, bench in benches[k:] + benches[:k]:
                for kind in kinds:
                    if kind == "single":
                        x = bench.run_daemon([0], a.single)
                        row[f"{label}.single"] = x["messages_per_s"]
                    else:
                        x = bench.run_daemon([1], a.batches, 1000)
                        row[f"{label}.batched"] = x["samples_per_s"]
                    if not x["complete"]:
                        row.setdefault("incomplete", []).append(f"{label}.{kind}")
                    time.sleep(a.pause)
            row["loadavg_end"] = os.getloadavg()[0]
            log(json.dumps(row))
            rows.append(row)
        labels = [label for label, _ in benches]
        summary: dict = {"rounds": len(rows), "echo_median": median(r["echo"] for r in rows)}
        for kind in kinds:
            for label in labels:
                v = [r[f"{label}.{kind}"] for r in rows]
                summary[f"{label}.{kind}"] = {"median": median(v), "min": min(v), "max": max(v)}
                if kind == "single":
                    summary[f"{label}.{kind}"]["to_echo_median"] = median(
                        r[f"{label}.single"] / r["echo"] for r in rows
                    )
            for i, x in enumerate(labels):
                for y in labels[i + 1 :]:
                    ratios = [r[f"{y}.{kind}"] / r[f"{x}.{kind}"] for r in rows]
                    summary[f"{y}/{x}.{kind}"] = {
                        "median": median(ratios),
                        "min": min(ratios),
                        "max": max(ratios),
                        "lower_in": sum(q < 1 for q in ratios),
                    }
        print(
            json.dumps(
                {"benchmark": "daemon_ab", "configs": a.config, "summary": summary, "rounds": rows}
            )
        )
    finally:
        for _, bench in benches:
            bench.stop()
            shutil.rmtree(bench.tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
