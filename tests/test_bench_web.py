"""benchmarks/bench_web.py --quick runs end to end and reports every figure (it keeps the script
from rotting; its timings are not asserted: benchmarks measure, tests check)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("playwright", reason="the browser-test extra is not installed")

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]
SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "bench_web.py"


def test_bench_web_quick_reports_every_figure():
    proc = subprocess.run(
        [
            sys.executable,
            str(SCRIPT),
            "--quick",
            "--loops",
            "200",
            "--seconds",
            "15",
            "--alarms",
            "10",
            "--clients",
            "5",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    web = json.loads(proc.stdout)["web"]
    assert web["summary_at_end"]["loops"] == 200
    assert web["page"]["idle"]["dom_elements"] < 2000, "a page of rows, not the plant"
    latency = web["alarm_latency"]
    assert latency["received"] == latency["expected"] == 50, "every alarm reached every client"
    assert latency["zenoh_baseline"]["received"] == 10
    assert web["cpu"]["web_share"] > 0 and web["cpu"]["raw_subscriber_share"] >= 0
    assert web["api_idle"]["metrics_lines"] > 200 * 10
