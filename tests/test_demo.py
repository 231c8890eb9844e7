"""`loopwatch demo` end to end: real processes, a real router, a real fault."""

import json
import re
import subprocess
import sys
import threading
import urllib.request

import pytest

from loopwatch.testing import wait_for
from loopwatch.testing.processes import stop_process as stop


@pytest.mark.zenoh
@pytest.mark.slow
def test_demo_detects_the_injected_fault_and_writes_its_png(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "loopwatch.commands.cli",
            "demo",
            "--out",
            str(out),
            "--speed",
            "800",
            "--samples",
            "6000",
            "--fault-at",
            "4500",
            "--timeout",
            "80",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "RAISED variance area1/dcmotor1" in proc.stdout  # printed by the watcher process
    assert "the fault at t=4500 s was detected" in proc.stdout
    summary = [
        line.split()
        for line in proc.stdout.splitlines()
        if line.strip().startswith(("1 ", "2 ", "3 "))
    ]
    assert summary[0][1] == "area1/dcmotor1" and summary[0][2] == "alarm"
    png = (out / "faulty-loop.png").read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n") and len(png) > 10_000


@pytest.mark.zenoh
@pytest.mark.slow
def test_demo_web_serves_the_pages_during_the_demo(tmp_path):
    pytest.importorskip("starlette", reason="the web extra is not installed")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "loopwatch.commands.cli",
            "demo",
            "--out",
            str(tmp_path / "demo"),
            "--speed",
            "800",
            "--samples",
            "6000",
            "--fault-at",
            "4500",
            "--timeout",
            "80",
            "--web",
            "127.0.0.1:0",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True).start()
    try:
        line = wait_for(
            lambda: next((x for x in lines if "the operator's pages: " in x), None),
            timeout=60,
            what="the address of the pages",
        )
        address = line.split("the operator's pages: ", 1)[1].split()[0]
        assert re.fullmatch(r"http://127\.0\.0\.1:\d+/", address), address
        loops = wait_for(
            lambda: (
                (
                    body := json.loads(
                        urllib.request.urlopen(address + "api/loops", timeout=5).read()
                    )
                )["total"]
                == 5
                and body
            ),
            timeout=30,
            what="the demo's five loops on the page's API",
        )
        assert {s["loop"] for s in loops["loops"]} >= {"area1/dcmotor1", "area2/fic101"}
        assert proc.wait(timeout=120) == 0, "".join(lines)
    finally:
        stop(proc)
    assert "the fault at t=4500 s was detected" in "".join(lines)
