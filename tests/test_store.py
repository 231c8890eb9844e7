"""The state directory: atomic single writes, and batches with one sync."""

from __future__ import annotations

import msgpack
import pytest

from loopwatch.daemon.store import StateStore


def test_a_batch_of_states_is_saved_whole(tmp_path):
    store = StateStore(tmp_path)
    store.save_loops((f"area1/l{i}", msgpack.packb({"i": i})) for i in range(50))
    assert [store.load_loop(f"area1/l{i}")["i"] for i in range(50)] == list(range(50))
    assert not list(store.loops_dir.glob(".*.tmp")), "temporary files left behind"


def test_a_batch_that_fails_midway_leaves_every_old_state_as_it_was(tmp_path):
    store = StateStore(tmp_path)
    store.save_loops((f"l{i}", msgpack.packb({"v": "old"})) for i in range(5))

    def states():
        for i in range(5):
            if i == 3:
                raise RuntimeError("the daemon failed to make a state")
            yield f"l{i}", msgpack.packb({"v": "new"})

    with pytest.raises(RuntimeError):
        store.save_loops(states())
    assert [store.load_loop(f"l{i}")["v"] for i in range(5)] == ["old"] * 5
    assert not list(store.loops_dir.glob(".*.tmp"))


def test_an_empty_batch_writes_nothing(tmp_path):
    store = StateStore(tmp_path)
    store.save_loops(iter(()))
    assert not list(store.loops_dir.iterdir())
