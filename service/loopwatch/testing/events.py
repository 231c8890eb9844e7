"""Checks of the alarm events a test saw, for delivery that is at least once."""

from __future__ import annotations


def distinct_events(alarms: list[dict]) -> list[dict]:
    """The alarm events once each: a re-send (at-least-once delivery) keeps its event id and must
    say exactly what the first sending said.

    >>> a = {"event_id": "l#1", "kind": "raised", "test": "variance", "t": 5.0}
    >>> distinct_events([a, dict(a)]) == [a]
    True
    """
    first: dict[str, dict] = {}
    for a in alarms:
        key = {k: a[k] for k in ("event_id", "kind", "test", "t")}
        if a["event_id"] in first:
            assert first[a["event_id"]] == key, f"event id {a['event_id']} reused for another event"
        else:
            first[a["event_id"]] = key
    return list(first.values())


def alarm_sequence_is_consistent(alarms: list[dict]) -> None:
    """Per test, the kinds alternate raised, cleared, raised, ...: never a second 'raised' (with a
    new event id) for an alarm that stands."""
    for test in ("variance", "mean"):
        kinds = [a["kind"] for a in alarms if a["test"] == test]
        assert kinds == [("raised", "cleared")[i % 2] for i in range(len(kinds))], (
            f"{test}: a second 'raised' without a 'cleared' between: {kinds}"
        )
