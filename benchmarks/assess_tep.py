"""The assessments on the single-loop pairs of the Tennessee Eastman test runs (Braatz data).

Prints one JSON object: for each of ``d00_te`` (normal), ``d01_te``, ``d04_te`` and ``d14_te``
(IDV(14): the reactor cooling-water valve sticks, and loop 10 limit-cycles) and each loop below,
the oscillation and stiction verdicts over the 800 rows after the fault's start (row 160). The
set points of these loops are not in the files, so the error is ``y`` less its trend. The
thresholds are those committed with the methods; these records were assessed after them.

Usage: ``python benchmarks/assess_tep.py > result.json``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from loopwatch.assess import assess

DATA = Path(__file__).resolve().parent / "data" / "tep"
RUNS = ("d00_te", "d01_te", "d04_te", "d14_te")
SAMPLE_TIME = 180.0
FAULT_ROW = 160
#: loop -> (column of u = XMV(k), column of y = XMEAS(j)); 0-based, XMV(k) is column 40 + k and
#: XMEAS(j) column j - 1
LOOPS = {
    "loop5 XMV(5) to XMEAS(5) recycle flow": (45, 4),
    "loop10 XMV(10) to XMEAS(21) cooling-water outlet temperature": (50, 20),
    "loop10 XMV(10) to XMEAS(9) reactor temperature": (50, 8),
    "loop11 XMV(11) to XMEAS(17) stripper underflow": (51, 16),
}


def main() -> int:
    rows = []
    for run in RUNS:
        x = np.loadtxt(DATA / f"{run}.dat.gz")[FAULT_ROW:]
        for loop, (ui, yi) in LOOPS.items():
            a = assess(x[:, ui], x[:, yi], sample_time=SAMPLE_TIME)
            osc, st = a["oscillation"], a["stiction"]
            rows.append(
                {
                    "run": run,
                    "loop": loop,
                    "samples": len(x),
                    "oscillating": osc["detected"],
                    "period_s": osc["period_s"],
                    "regularity": osc["regularity"],
                    "stiction": st["detected"],
                    "methods": {m: [v["verdict"], v["figure"]] for m, v in st["methods"].items()},
                }
            )
    json.dump({"rows": rows}, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
