"""Rendezvous hashing: deterministic, balanced, and minimal movement."""

from __future__ import annotations

import subprocess
import sys

from loopwatch.ownership import assign, owner

LOOPS = [f"site/area{i % 13}/fic{i}" for i in range(6000)]


def test_the_assignment_is_the_same_in_another_process():
    # hash() is salted per process; the weight must not be
    code = ("from loopwatch.ownership import assign; import json; "
            f"print(json.dumps(assign({LOOPS[:200]!r}, ['a', 'b', 'c'])))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    import json
    assert json.loads(out) == assign(LOOPS[:200], ["c", "b", "a"])


def test_loops_spread_evenly_over_the_daemons():
    counts = {}
    for d in assign(LOOPS, ["d1", "d2", "d3"]).values():
        counts[d] = counts.get(d, 0) + 1
    assert set(counts) == {"d1", "d2", "d3"}
    assert all(abs(c - 2000) < 150 for c in counts.values()), counts


def test_a_daemon_leaving_moves_only_its_loops_and_joining_moves_about_one_nth():
    three = assign(LOOPS, ["d1", "d2", "d3"])
    two = assign(LOOPS, ["d1", "d2"])
    assert all(two[loop] == three[loop] for loop in LOOPS if three[loop] != "d3")
    moved = [loop for loop in LOOPS if two[loop] != three[loop]]
    assert all(three[loop] == "d3" for loop in moved)
    assert 0.29 < len(moved) / len(LOOPS) < 0.38


def test_no_daemon_no_owner():
    assert owner("a/b", []) is None
