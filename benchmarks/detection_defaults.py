"""Issue 11's new user: the loop in regulation registered with a model entry and nothing else.

The user of issue 11's first measurement registers the regulating FOPDT
(:func:`loopwatch.sim.regulation.regulating_fopdt`) with ``model: {na: 1, nb: 1, nk: 5}`` (its
dead time) and keeps every other registry default, among them ``training.samples`` (3,000). This
counts the ``raised`` events of that entry with the window test and with the CUSUMs
(``test.method`` given, nothing else changed; the entry as given, without a method, is
``default_method``: ``cusum`` since session 12, named in the output), both through the
:class:`~loopwatch.monitor.runner.LoopRunner` path of ``detection_tests.py``, over fault-free
test records of ``--samples`` samples (training seed ``1000 + s``, test seed ``2000 + s``, as
there).

Usage: ``python benchmarks/detection_defaults.py [--seeds K] [--samples N] [--entry JSON]``
(prints one JSON object; a line a seed on stderr).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys

from detection_tests import runner_raised, runner_trained, window_raised

from loopwatch import Detector, LoopSpec
from loopwatch.sim.regulation import regulating_fopdt

METHODS = ("window", "cusum")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=50)
    p.add_argument("--samples", type=int, default=200_000, help="fault-free test samples a seed")
    p.add_argument("--entry", default='{"na": 1, "nb": 1, "nk": 5}', help="the model entry")
    args = p.parse_args(argv)
    entry = json.loads(args.entry)
    specs = {
        m: LoopSpec.model_validate({"id": "bench/user", "model": entry, "test": {"method": m}})
        for m in METHODS
    }
    train = specs["window"].training.samples  # the registry's default
    default = LoopSpec.model_validate({"id": "bench/user", "model": entry}).test.method
    counts: dict[str, list[int]] = {m: [] for m in METHODS}
    failed, not_alarming, trained_on = [], [], []
    for seed in range(args.seeds):
        tr = regulating_fopdt(seed=1000 + seed).run(specs["cusum"].training.most())
        try:
            state = runner_trained(specs["cusum"], tr)
        except RuntimeError as exc:  # training_failed: reported, not counted
            failed.append({"seed": seed, "reason": str(exc)})
            continue
        trained_on.append(int(state["last"]["t"]) + 1)  # samples: extended where refused
        if str(state.get("reason") or "").startswith("not alarming"):
            # counted (as 0 raised, which it is), and listed with its reason
            not_alarming.append({"seed": seed, "reason": state["reason"]})
        det = Detector(specs["window"]).fit(tr.u[:train], tr.y[:train])
        test = regulating_fopdt(seed=2000 + seed).run(args.samples)
        counts["window"].append(len(window_raised(det, test.u, test.y)))
        counts["cusum"].append(len(runner_raised(specs["cusum"], state, test)))
        print(seed, {m: c[-1] for m, c in counts.items()}, file=sys.stderr, flush=True)
    total = args.samples * len(counts["window"])
    out = {
        "entry": entry,
        "default_method": default,
        "training_samples": train,
        "samples": total,
        "raised_per_1e6": {m: sum(c) * 1e6 / total if total else None for m, c in counts.items()},
        "median_per_seed": {m: statistics.median(c) if c else None for m, c in counts.items()},
        "seeds_without": {m: sum(x == 0 for x in c) for m, c in counts.items()},
        "raised_per_seed": counts,
        "training_failed": failed,
        "cusum_not_alarming": not_alarming,
        "cusum_trained_on": trained_on,
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
