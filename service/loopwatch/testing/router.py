"""A stand-alone Zenoh router for the tests: ``python -m loopwatch.testing.router PORT``.

It opens a session in mode ``router`` listening on ``tcp/127.0.0.1:PORT`` (a Python session in
that mode is a full router; there is no zenohd binary here), prints ``ready <zid>`` on stdout
once the session is open, and runs until SIGTERM or SIGINT, when it closes the session and
exits 0. A test SIGKILLs it to play a router crash; :func:`loopwatch.testing.processes.spawn_router`
starts it and waits for ``ready``.
"""

from __future__ import annotations

import signal
import sys
import threading

import zenoh

from loopwatch.testing.net import router_config


def main(argv: list[str]) -> int:
    port = int(argv[0])
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    session = zenoh.open(router_config(port))
    try:
        print(f"ready {session.zid()}", flush=True)
        while not stop.wait(0.2):  # a timed wait: the signal handler runs between two
            pass
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
