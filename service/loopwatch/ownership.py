"""Which live daemon owns a loop: rendezvous (highest-random-weight) hashing.

Every daemon computes the same answer from the same inputs (the loop id and the set of live
daemon ids, which each learns from the liveliness tokens ``loopwatch/daemons/*``), so the
assignment needs no coordination. When a daemon leaves, only its loops move; when one joins,
only the loops that now hash highest to it move, about 1/n of them.

>>> owner("area1/fic101", ["d1", "d2", "d3"]) == owner("area1/fic101", ["d3", "d1", "d2"])
True
>>> loops = [f"area{i % 7}/loop{i}" for i in range(3000)]
>>> before = assign(loops, ["d1", "d2"])
>>> after = assign(loops, ["d1", "d2", "d3"])
>>> moved = [loop for loop in loops if before[loop] != after[loop]]
>>> all(after[loop] == "d3" for loop in moved), round(len(moved) / len(loops), 1)
(True, 0.3)

Not yet used by the daemon: the scale-out issue wires it to the liveliness tokens.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable


def weight(loop: str, daemon: str) -> int:
    """The pair's pseudo-random weight: the same on every machine and Python version (a
    cryptographic digest, not ``hash()``, which is salted per process)."""
    digest = hashlib.blake2b(f"{daemon}\0{loop}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def owner(loop: str, daemons: Iterable[str]) -> str | None:
    """The daemon with the highest weight for ``loop`` (ties, impossible in practice, go to the
    larger id), or None when no daemon is live."""
    best = None
    for d in daemons:
        key = (weight(loop, d), d)
        if best is None or key > best:
            best = key
    return None if best is None else best[1]


def assign(loops: Iterable[str], daemons: Iterable[str]) -> dict[str, str | None]:
    """Every loop's owner."""
    daemons = sorted(set(daemons))
    return {loop: owner(loop, daemons) for loop in loops}
