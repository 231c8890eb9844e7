"""Rendezvous hashing: deterministic, balanced, and minimal movement."""

from __future__ import annotations

import subprocess
import sys

import pytest

from loopwatch.daemon.ownership import Membership, assign, check_shard, in_shard, owner

LOOPS = [f"site/area{i % 13}/fic{i}" for i in range(6000)]


@pytest.mark.slow
def test_the_assignment_is_the_same_in_another_process():
    # hash() is salted per process; the weight must not be
    code = (
        "from loopwatch.daemon.ownership import assign; import json; "
        f"print(json.dumps(assign({LOOPS[:200]!r}, ['a', 'b', 'c'])))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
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


# -- Membership: who is live, their shards ----------------------------------------------------------

AREA1 = [f"area1/fic{i}" for i in range(40)]
AREA2 = [f"area2/fic{i}" for i in range(40)]


def test_loops_of_a_shard_are_hashed_over_that_shards_daemons_only():
    m = Membership("me", None)
    m.joined("s1", "area1/**")
    m.joined("s2", "area1/**")
    m.joined("u2", None)
    for loop in AREA1:
        assert sorted(m.candidates(loop)) == ["s1", "s2"]
        assert m.owner(loop) == owner(loop, ["s1", "s2"])
    for loop in AREA2:
        assert sorted(m.candidates(loop)) == ["me", "u2"]
        assert m.owner(loop) == owner(loop, ["me", "u2"])
    # both sharded daemons get some of area1, both unsharded some of area2: a real split
    assert {m.owner(loop) for loop in AREA1} == {"s1", "s2"}
    assert {m.owner(loop) for loop in AREA2} == {"me", "u2"}
    assert not any(m.mine(loop) for loop in AREA1)
    assert [loop for loop in AREA2 if m.mine(loop)] == [
        loop for loop in AREA2 if owner(loop, ["me", "u2"]) == "me"
    ]


def test_a_sharded_daemon_owns_nothing_outside_its_shard_even_alone():
    m = Membership("me", "area1/**")
    assert all(m.owner(loop) == "me" for loop in AREA1)
    assert all(m.owner(loop) is None for loop in AREA2), "no unsharded daemon: nobody owns area2"
    m.joined("u", None)
    assert all(m.owner(loop) == "u" for loop in AREA2)
    assert all(m.owner(loop) == "me" for loop in AREA1)


def test_overlapping_shards_pool_their_daemons():
    m = Membership("me", None)
    m.joined("wide", "area1/**")
    m.joined("narrow", "area1/fic1")
    assert sorted(m.candidates("area1/fic1")) == ["narrow", "wide"]
    assert m.candidates("area1/fic2") == ["wide"]


def test_a_shards_loops_fall_back_to_the_unsharded_daemons_when_its_daemons_leave():
    m = Membership("me", None)
    m.joined("u2", None)
    m.joined("s1", "area1/**")
    m.joined("s2", "area1/**")
    assert all(m.owner(loop) in ("s1", "s2") for loop in AREA1)
    m.left("s1")
    assert all(m.owner(loop) == "s2" for loop in AREA1), "one daemon of the shard is enough"
    m.left("s2")
    for loop in AREA1:
        assert sorted(m.candidates(loop)) == ["me", "u2"]
        assert m.owner(loop) == owner(loop, ["me", "u2"])
    assert m.present == {"me", "u2"} and set(m.shards) == {"me", "u2"}
    # and back when a daemon of the shard returns
    m.joined("s1", "area1/**")
    assert all(m.owner(loop) == "s1" for loop in AREA1)


def test_with_neither_shard_nor_unsharded_daemons_a_loop_has_no_owner():
    m = Membership("me", "area1/**")
    m.joined("s2", "area2/**")
    assert m.owner("area3/x") is None and m.candidates("area3/x") == []
    m.left("s2")
    assert m.owner("area2/x") is None, "a sharded daemon does not take another shard's loops"


def test_pending_daemons_count_as_present_but_take_no_part_in_the_hash():
    m = Membership("me", None)
    before = {loop: m.owner(loop) for loop in AREA1 + AREA2}
    assert m.seen("p") is True, "its shard is still to be learned"
    assert m.present == {"me", "p"} and m.pending == {"p"}
    assert "p" not in m.shards
    assert {loop: m.owner(loop) for loop in AREA1 + AREA2} == before
    assert all(m.candidates(loop) == ["me"] for loop in AREA1)
    assert m.seen("p") is True, "seen again (a token replayed): still pending"
    m.joined("p", None)
    assert m.pending == set() and m.seen("p") is False, "known: nothing more to learn"
    assert {m.owner(loop) for loop in AREA1 + AREA2} == {"me", "p"}
    # a pending daemon that leaves before it was known is simply gone
    m.seen("q")
    m.left("q")
    assert m.pending == set() and "q" not in m.present


def test_left_of_self_is_ignored():
    m = Membership("me", "area1/**")
    m.joined("u", None)
    m.left("me")
    assert "me" in m.present and m.shards["me"] == "area1/**"
    assert all(m.mine(loop) for loop in AREA1)
    assert m.seen("me") is False, "itself is known from the start"


def test_a_daemon_rejoining_with_another_shard_is_hashed_by_its_new_shard():
    m = Membership("me", None)
    m.joined("x", "area1/**")
    assert all(m.owner(loop) == "x" for loop in AREA1)
    m.joined("x", None)
    assert all(sorted(m.candidates(loop)) == ["me", "x"] for loop in AREA1)
    assert {m.owner(loop) for loop in AREA1} == {"me", "x"}


# -- shards as key expressions ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "shard", ["area1/**", "site1/*/fic101", "**", "*", "a_b-C9/x", "**/fic101"]
)
def test_good_shards_are_returned_unchanged(shard):
    assert check_shard(shard) == shard


@pytest.mark.parametrize(
    "shard, chunk",
    [
        ("area1/", ""),
        ("/area1", ""),
        ("area1//x", ""),
        ("", ""),
        ("area 1/**", "area 1"),
        ("area1/fic*", "fic*"),
        ("a/***", "***"),
        ("a/b.c", "b.c"),
        ("site/$x", "$x"),
        ("area1/?", "?"),
    ],
)
def test_a_bad_chunk_raises_value_error_naming_it(shard, chunk):
    with pytest.raises(ValueError) as exc:
        check_shard(shard)
    assert f"chunk {chunk!r}" in str(exc.value) and repr(shard) in str(exc.value)


@pytest.mark.parametrize(
    "loop, shard, expected",
    [
        ("area1", "area1/**", True),  # ** matches zero chunks
        ("area1/x", "area1/**", True),
        ("area1/x/y/z", "area1/**", True),  # ... or several
        ("area10/x", "area1/**", False),  # a chunk, not a prefix of characters
        ("area2/x", "area1/**", False),
        ("a/b", "**", True),
        ("a", "**", True),
        ("a/x/b", "a/**/b", True),
        ("a/b", "a/**/b", True),
        ("a/x/y/b", "a/**/b", True),
        ("a/x/c", "a/**/b", False),
        ("x/fic1", "**/fic1", True),
        ("fic1", "**/fic1", True),
        ("x/fic2", "**/fic1", False),
        ("a/b", "*/b", True),
        ("b", "*/b", False),
        ("a/x/b", "*/b", False),  # * is exactly one chunk
        ("a/b", "a/*", True),
        ("a/b/c", "a/*", False),
        ("a", "a/*", False),
        ("a/b", "a/b", True),
        ("a/b", "a/b/c", False),
        ("a/b/c", "a/b", False),
        ("s/area1/fic1", "*/area1/**", True),
        ("s/area2/fic1", "*/area1/**", False),
    ],
)
def test_in_shard(loop, shard, expected):
    assert in_shard(loop, shard) is expected
