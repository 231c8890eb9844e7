"""Real processes for the tests: ``loopwatch serve`` and a bare router, their logs, their end."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

from loopwatch.testing.waits import wait_for


def stop_process(proc: subprocess.Popen | None, timeout: float = 10.0) -> int | None:
    """Terminate, wait up to ``timeout`` s, then kill; always reap and close its pipes; returns
    the exit code."""
    if proc is None:
        return None
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                pass
    for stream in (proc.stdin, proc.stdout, proc.stderr):
        if stream is not None:
            stream.close()
    return proc.returncode


def serve(log: Path, *args: object) -> subprocess.Popen:
    """``python -m loopwatch.commands.cli serve ARGS``, its stderr (the JSON log) into ``log``."""
    with open(log, "w") as err:
        return subprocess.Popen(
            [sys.executable, "-m", "loopwatch.commands.cli", "serve", *map(str, args)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=err,
        )


def client_daemon(
    log: Path, port: int, name: str, registry: Path, state_dir: Path, *args: object
) -> subprocess.Popen:
    """:func:`serve` as the client ``name`` of the router at ``port`` on loopback."""
    return serve(
        log,
        "--registry",
        registry,
        "--state-dir",
        state_dir,
        "--mode",
        "client",
        "--connect",
        f"tcp/127.0.0.1:{port}",
        "--daemon-id",
        name,
        *args,
    )


def plant_command(port: int, loops: list[str], *, rate: float, batch: int, seed: int) -> list[str]:
    """``python -m clients.plant`` as a client of the router at ``port``: one DC motor a loop."""
    return [
        sys.executable,
        "-m",
        "clients.plant",
        *[a for loop in loops for a in ("--loops", f"{loop}=dc_motor")],
        *("--rate", str(rate), "--batch", str(batch), "--seed", str(seed)),
        *("--mode", "client", "--connect", f"tcp/127.0.0.1:{port}"),
    ]


def plant_registry(plant: list[str], *, training_samples: int, window: int) -> str:
    """The registry the plant command ``plant`` prints for its loops."""
    return subprocess.run(
        [*plant, "--print-registry", "--training-samples", str(training_samples)]
        + ["--window", str(window)],
        capture_output=True,
        text=True,
        check=True,
    ).stdout


def log_events(log: Path) -> list[dict]:
    """The JSON lines of a log file written so far."""
    events = []
    for line in log.read_text().splitlines():
        if line.startswith("{"):
            try:
                events.append(json.loads(line))
            except ValueError:  # a line being written
                pass
    return events


def wait_log(log: Path, event: str, proc: subprocess.Popen, timeout: float = 20.0) -> dict:
    """The first ``event`` in ``log``; fails at once if ``proc`` exits first."""

    def found():
        if proc.poll() is not None:
            raise AssertionError(
                f"the process exited ({proc.returncode}) before {event!r}:\n{log.read_text()}"
            )
        return next((e for e in log_events(log) if e["event"] == event), None)

    return wait_for(found, timeout=timeout, what=f"{event!r} in {log.name}")


class Lines:
    """The lines a process writes on stdout, read by a thread."""

    def __init__(self, proc: subprocess.Popen):
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(proc.stdout,), daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            self.lines.append(line.strip())

    def find(self, prefix: str) -> str | None:
        return next((line for line in self.lines if line.startswith(prefix)), None)


def spawn_router(port: int, *, timeout: float = 20.0) -> subprocess.Popen:
    """A bare router process (:mod:`loopwatch.testing.router`) on ``port``, returned once it
    listens; raises if it does not within ``timeout`` s."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "loopwatch.testing.router", str(port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    got: list[str] = []
    reader = threading.Thread(target=lambda: got.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout)
    if not got or not got[0].startswith("ready"):
        stop_process(proc)
        raise AssertionError(
            f"router on port {port} did not start within {timeout} s (exit code {proc.poll()})"
        )
    return proc
