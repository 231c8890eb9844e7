"""`loopwatch demo` end to end: real processes, a real router, a real fault."""

import subprocess
import sys

import pytest


@pytest.mark.zenoh
@pytest.mark.slow
def test_demo_detects_the_injected_fault_and_writes_its_png(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "loopwatch.commands.cli", "demo", "--out", str(out), "--speed", "800",
                           "--samples", "6000", "--fault-at", "4500", "--timeout", "80"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "RAISED variance area1/dcmotor1" in proc.stdout          # printed by the watcher process
    assert "the fault at t=4500 s was detected" in proc.stdout
    summary = [line.split() for line in proc.stdout.splitlines() if line.strip().startswith(("1 ", "2 ", "3 "))]
    assert summary[0][1] == "area1/dcmotor1" and summary[0][2] == "alarm"
    png = (out / "faulty-loop.png").read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n") and len(png) > 10_000
