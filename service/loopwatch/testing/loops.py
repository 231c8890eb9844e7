"""The loops of the tests: registry entries with the paper's DC motor model, seeded traces of it,
and their samples published in the protocol's batch form."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import yaml

from loopwatch import wire
from loopwatch.sim import plants
from loopwatch.sim.faults import Fault
from loopwatch.testing.waits import wait_for

if TYPE_CHECKING:
    import zenoh


def entry(loop: str, *, train: int = 3000, window: int = 500, quality: dict | None = None) -> dict:
    """A registry entry for ``loop``: the paper's model of the DC motor, samples on
    ``plant/<loop>/samples``."""
    e = {
        "id": loop,
        "samples": f"plant/{loop}/samples",
        "model": {"a": [-0.8930], "b": [0.1067], "nk": 1},
        "undermodelling": {"lags": 20},
        "training": {"samples": train},
        "test": {"window": window, "level": 0.001},
    }
    if quality:
        e["quality"] = quality
    return e


def write_registry(path: Path, *entries: dict) -> Path:
    path.write_text(yaml.safe_dump({"loops": list(entries)}, sort_keys=False))
    return path


def fault_trace(seed: int, n: int, at: int | None = None, kind: str = "poles") -> plants.Trace:
    """``n`` samples of the seeded DC motor loop, with a ``kind`` fault from sample ``at`` if given.

    >>> tr = fault_trace(1, 50, at=20)
    >>> len(tr), float(tr.t[0]), float(tr.t[-1])
    (50, 0.0, 49.0)
    """
    loop = plants.dc_motor(seed=seed)
    if at is not None:
        loop.schedule(Fault(kind, at=at))
    return loop.run(n)


def batch(trace: plants.Trace, start: int, stop: int, *, seq: bool = False) -> bytes:
    """Samples [start, stop) of ``trace`` as one batch message (with ``seq`` numbers if asked)."""
    message = {
        "t": trace.t[start:stop].tolist(),
        "u": trace.u[start:stop].tolist(),
        "y": trace.y[start:stop].tolist(),
    }
    if seq:
        message["seq"] = list(range(start, stop))
    return wire.encode(message)


def put_batches(
    pub: zenoh.Publisher,
    trace: plants.Trace,
    start: int,
    stop: int,
    batch_size: int = 100,
    *,
    seq: bool = True,
) -> int:
    """Publish samples [start, stop) of ``trace`` in batches (with ``seq`` unless told not to);
    returns the messages sent."""
    messages = 0
    for k in range(start, stop, batch_size):
        pub.put(batch(trace, k, min(k + batch_size, stop), seq=seq))
        messages += 1
    return messages


def publish(
    session: zenoh.Session,
    loop: str,
    trace: plants.Trace,
    start: int = 0,
    stop: int | None = None,
    batch_size: int = 100,
    *,
    seq: bool = False,
    timeout: float = 10.0,
) -> int:
    """Publish samples [start, stop) of ``trace`` to ``loop`` once its daemon's subscriber is seen;
    returns the messages sent."""
    import zenoh

    pub = session.declare_publisher(
        f"plant/{loop}/samples", congestion_control=zenoh.CongestionControl.BLOCK
    )
    try:
        wait_for(
            lambda: pub.matching_status.matching, timeout, what=f"a subscriber of {loop}'s samples"
        )
        return put_batches(
            pub, trace, start, len(trace) if stop is None else stop, batch_size, seq=seq
        )
    finally:
        pub.undeclare()
