"""The TEP's single-loop pairs monitored together: a Hotelling T2 of their normalised innovations.

Tried in session 14 for issue 11's TEP target (docs/method.md, "The TEP's loops together"): each
pair of ``detection_tests.TEP_LOOPS`` gets its whitened-innovation monitor fitted on ``d00``
(structure selection, dead time up to 20); the loops' ``z`` at each sample form a vector whose
covariance is estimated on the same training record, and a sample is flagged where
``T2 = z' S^-1 z`` exceeds ``chi2_d(1 - 1/ARL0)``, ARL0 a week of 3-minute samples (the
detection benchmark's), fixed before the test runs were looked at. Also an MEWMA of ``z``
(lambda 0.2) against the same threshold, undesigned, to see whether smoothing finds a shift.
Rates as ``detection_tests.py``'s: the fraction of ``d00_te`` flagged, and of each fault run's
samples from the fault's onset (row 160).

    python benchmarks/tep_together.py > tep_together.json     # a few seconds

Prints one JSON object on stdout.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np
from scipy import stats

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from detection_tests import WEEK_S, _tep, tep_monitors  # noqa: E402

RUNS = ("d00_te", "d01_te", "d04_te", "d14_te")
ONSET = 160
MEWMA_LAMBDA = 0.2


def main() -> int:
    arl0 = WEEK_S / 180.0
    train = _tep("d00.dat.gz")
    monitors = tep_monitors(train, arl0)

    def innovations(d: np.ndarray) -> tuple[np.ndarray, int]:
        """The loops' z side by side, from the first sample every loop has one for."""
        cols = [m.normalised(d[:, cu], d[:, cy]) for cu, cy, m in monitors.values()]
        n = min(len(c) for c in cols)
        return np.column_stack([c[len(c) - n :] for c in cols]), len(d) - n

    z_train, _ = innovations(train)
    inverse = np.linalg.inv(np.cov(z_train.T))
    dims = z_train.shape[1]
    threshold = float(stats.chi2.ppf(1.0 - 1.0 / arl0, dims))

    def rate(flags: np.ndarray, first: int, run: str) -> float:
        full = np.zeros(first + len(flags), bool)
        full[first:] = flags
        return float(full.mean() if run == "d00_te" else full[ONSET:].mean())

    out: dict = {"arl0": arl0, "loops": list(monitors), "threshold": threshold, "runs": {}}
    for run in RUNS:
        z, first = innovations(_tep(f"{run}.dat.gz"))
        t2 = np.einsum("ij,jk,ik->i", z, inverse, z)
        w, mewma = np.zeros(dims), np.empty(len(z))
        for i, row in enumerate(z):
            w = MEWMA_LAMBDA * row + (1.0 - MEWMA_LAMBDA) * w
            mewma[i] = w @ inverse @ w * (2.0 - MEWMA_LAMBDA) / MEWMA_LAMBDA
        out["runs"][run] = {
            "t2": rate(t2 > threshold, first, run),
            "mewma": rate(mewma > threshold, first, run),
        }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
