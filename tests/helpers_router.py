"""A stand-alone Zenoh router for the fault tests: ``python tests/helpers_router.py PORT``.

It opens a session in mode ``router`` listening on ``tcp/127.0.0.1:PORT`` (a Python session in
that mode is a full router; there is no zenohd binary here), prints ``ready <zid>`` on stdout
once the session is open, and runs until SIGTERM or SIGINT, when it closes the session and
exits 0. A test SIGKILLs it to play a router crash.

:func:`spawn` starts it from a test and waits for ``ready``.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
from pathlib import Path


def router_config(port: int):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def main(argv: list[str]) -> int:
    import zenoh

    port = int(argv[0])
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    session = zenoh.open(router_config(port))
    try:
        print(f"ready {session.zid()}", flush=True)
        while not stop.wait(0.2):
            pass
    finally:
        session.close()
    return 0


def spawn(port: int, *, timeout: float = 20.0) -> subprocess.Popen:
    """Start the router on ``port`` and return once it listens; raise if it does not."""
    proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    got: list[str] = []
    reader = threading.Thread(target=lambda: got.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout)
    if not got or not got[0].startswith("ready"):
        from conftest import (
            stop,  # here, not at the top: this file also runs as the router script
        )
        stop(proc)
        raise AssertionError(f"router on port {port} did not start within {timeout} s "
                             f"(exit code {proc.poll()})")
    return proc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
