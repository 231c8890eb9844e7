"""Daemon ids, with real processes: unique per process by default, and a daemon whose id is
already alive refuses to start (exit status 2, naming the id and ``--daemon-id``)."""

from __future__ import annotations

import socket
import subprocess
from pathlib import Path

import pytest

from loopwatch.testing import free_port
from loopwatch.testing.processes import serve as serve_logged
from loopwatch.testing.processes import stop_process, wait_log

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]


def serve(tmp_path: Path, name: str, *args: str) -> tuple[subprocess.Popen, Path]:
    log = tmp_path / f"{name}.log"
    proc = serve_logged(log, "--state-dir", tmp_path / f"state-{name}", "--settle", "0.2", *args)
    return proc, log


def started(log: Path, proc: subprocess.Popen, timeout: float = 60.0) -> dict:
    """The daemon's ``daemon_started`` log line, waited for (bounded; the process must live)."""
    return wait_log(log, "daemon_started", proc, timeout=timeout)


def stop_all(procs: list[subprocess.Popen]) -> None:
    for p in procs:  # all told first, so that they stop side by side
        if p.poll() is None:
            p.terminate()
    for p in procs:
        stop_process(p)


def test_daemons_on_one_host_get_distinct_ids_by_default(tmp_path):
    port = free_port()
    procs: list[subprocess.Popen] = []
    try:
        first, log = serve(tmp_path, "a", "--listen", f"tcp/127.0.0.1:{port}")
        procs.append(first)
        ids = [started(log, first)["daemon"]]
        for name in ("b", "c"):
            proc, log = serve(
                tmp_path, name, "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}"
            )
            procs.append(proc)
            ids.append(started(log, proc)["daemon"])
        host = socket.gethostname()
        assert len(set(ids)) == 3, ids
        assert all(
            i.rsplit("-", 1)[0] == host.replace(".", "-") and len(i.rsplit("-", 1)[1]) == 6
            for i in ids
        ), ids
    finally:
        stop_all(procs)


def test_a_daemon_whose_id_is_alive_refuses_to_start(tmp_path):
    port = free_port()
    procs: list[subprocess.Popen] = []
    try:
        first, log = serve(
            tmp_path, "a", "--listen", f"tcp/127.0.0.1:{port}", "--daemon-id", "twin"
        )
        procs.append(first)
        started(log, first)
        second, log2 = serve(
            tmp_path,
            "b",
            "--mode",
            "client",
            "--connect",
            f"tcp/127.0.0.1:{port}",
            "--daemon-id",
            "twin",
        )
        procs.append(second)
        assert second.wait(timeout=60) == 2
        err = log2.read_text()
        assert "daemon id 'twin' is already alive" in err and "--daemon-id" in err, err
        assert '"daemon_started"' not in err
        assert first.poll() is None, "the daemon that was there first goes on"
        # once the first is gone, the id is free again (a new port: the old one may linger)
        stop_all([first])
        third, log3 = serve(
            tmp_path, "c", "--listen", f"tcp/127.0.0.1:{free_port()}", "--daemon-id", "twin"
        )
        procs.append(third)
        assert started(log3, third)["daemon"] == "twin"
    finally:
        stop_all(procs)
