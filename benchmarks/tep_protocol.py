"""The TEP's single-loop CUSUMs against PCA, both under the PCA reference's own protocol.

Issue 11 compares the loops with PCA's published rates (Russell, Chiang and Braatz 2000,
Table 4: ``a = 11`` components, thresholds "adjusted to the tenth highest value for the normal
operating condition of the testing set"), which flag about 1 % of ``d00_te`` by construction,
where loopwatch's default ARL0 is one false alarm a loop a week. This puts both on that
protocol, in the same run (docs/method.md, "The TEP under PCA's protocol"):

- **PCA**, fitted here on ``d00`` (autoscaled, 11 components): ``T2`` and ``Q`` per sample.
- **The CUSUMs**, each pair of ``detection_tests.TEP_LOOPS`` with its whitened-innovation
  monitor fitted on ``d00`` as ``detection_tests.py`` fits it. The any-loop statistic of a
  sample is the largest of the loops' four CUSUMs over their own thresholds (no restart), so
  that at the threshold 1 a sample is flagged exactly where ``InnovationMonitor.flags`` flags
  it in some loop. Three forms: ``defaults`` (the loops that alarm: every TEP loop is refused
  by its gain check on 500 samples), ``all_loops`` (every loop, with the hold outside the
  training's range) and ``all_loops_no_hold``.

Each statistic's threshold is then set to its tenth highest value on ``d00_te``; the rates are
the fraction of each fault run's samples from the onset (row 160) above it. The defaults' own
threshold (1) is reported beside it, and ``arl0_sweep`` gives every loop without the hold at its
own thresholds for shorter ARL0s: what a CUSUM's delay costs in false flags.

    python benchmarks/tep_protocol.py > tep_protocol.json     # about twenty seconds

Prints one JSON object on stdout.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from detection_tests import WEEK_S, _tep, tep_monitors  # noqa: E402

from loopwatch.core import sequential  # noqa: E402
from loopwatch.core.innovation import InnovationMonitor  # noqa: E402

FAULTS = ("d01_te", "d04_te", "d14_te")
ONSET = 160
#: Russell et al.'s settings
COMPONENTS = 11
RANK = 10  # the tenth highest value of the normal testing run
#: the ARL0s (samples) of the sweep, below the default's 3,360 (a week at 3 minutes)
SWEEP = (1000, 300, 100, 30)


def cusum_ratios(mon: InnovationMonitor, u: np.ndarray, y: np.ndarray) -> dict[bool, np.ndarray]:
    """Per sample, the largest of the monitor's CUSUMs over their thresholds (0 before the
    model's lag), with the hold outside the training's range (True) and without (False): above
    1 exactly where :meth:`InnovationMonitor.flags` flags a test."""
    reads, outside, lag = mon.readings(u, y), mon.outside(u), mon.model.lag
    out = {}
    for hold in (True, False):
        ratio = np.zeros(len(y))
        for t in mon.calibration.tests:
            s = t.increments(reads[t.name])
            if hold:
                s = np.where(outside, 0.0, s)
            ratio[lag:] = np.maximum(ratio[lag:], sequential.cusum_path(s) / t.h)
        out[hold] = ratio
    return out


def pca(train: np.ndarray, runs: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    """``T2`` and ``Q`` of each run under PCA fitted on ``train`` (autoscaled)."""
    mean, sd = train.mean(0), train.std(0, ddof=1)
    x = (train - mean) / sd
    _, sv, vt = np.linalg.svd(x, full_matrices=False)
    p = vt[:COMPONENTS].T
    lam = sv[:COMPONENTS] ** 2 / (len(x) - 1)
    out = {}
    for name, d in runs.items():
        xs = (d - mean) / sd
        t = xs @ p
        residual = xs - t @ p.T
        out[name] = {"T2": (t * t / lam).sum(1), "Q": (residual * residual).sum(1)}
    return out


def rates(stat: dict[str, np.ndarray], threshold: float) -> dict[str, float]:
    return {
        "d00_te_flagged": float((stat["d00_te"] > threshold).mean()),
        **{f"{r}_detection": float((stat[r][ONSET:] > threshold).mean()) for r in FAULTS},
    }


def protocol(stat: dict[str, np.ndarray]) -> dict:
    threshold = float(np.sort(stat["d00_te"])[-RANK])
    # "above the tenth highest": the nine higher values of the normal run are its flags
    return {"threshold": threshold, **rates(stat, threshold)}


def cusum_forms(
    train: np.ndarray, runs: dict[str, np.ndarray], arl0: float
) -> tuple[dict[str, dict[str, np.ndarray]], dict]:
    """The any-loop statistic of each form on each run, with the loops fitted at ``arl0``."""
    forms = {
        f: {r: np.zeros(len(d)) for r, d in runs.items()}
        for f in ("defaults", "all_loops", "all_loops_no_hold")
    }
    loops = {}
    for loop, (cu, cy, mon) in tep_monitors(train, arl0).items():
        loops[loop] = {"supported": mon.supported, "reason": mon.reason}
        for r, d in runs.items():
            ratio = cusum_ratios(mon, d[:, cu], d[:, cy])
            for form, hold in (("all_loops", True), ("all_loops_no_hold", False)):
                forms[form][r] = np.maximum(forms[form][r], ratio[hold])
            if mon.supported:
                forms["defaults"][r] = np.maximum(forms["defaults"][r], ratio[True])
    return forms, loops


def main() -> int:
    arl0 = WEEK_S / 180.0
    train = _tep("d00.dat.gz")
    runs = {r: _tep(f"{r}.dat.gz") for r in ("d00_te", *FAULTS)}
    forms, loops = cusum_forms(train, runs, arl0)
    out: dict = {
        "arl0": arl0,
        "components": COMPONENTS,
        "rank": RANK,
        "samples_from_onset": len(runs[FAULTS[0]]) - ONSET,
        "loops": loops,
    }
    for form, stat in forms.items():
        out[f"cusum_{form}"] = {
            "at_own_thresholds": rates(stat, 1.0),
            "at_protocol": protocol(stat),
        }
    # a higher false-flag rate for a shorter delay: every loop, no hold, at its own thresholds
    out["arl0_sweep"] = {
        f"{a:g}": rates(cusum_forms(train, runs, a)[0]["all_loops_no_hold"], 1.0) for a in SWEEP
    }
    by_stat = pca(train, runs)
    for s in ("T2", "Q"):
        out[f"pca_{s}"] = {"at_protocol": protocol({r: by_stat[r][s] for r in runs})}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
