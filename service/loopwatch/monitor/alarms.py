"""Alarm events from test decisions: transitions only, with an on-delay and an off-delay.

>>> a = AlarmTracker("area1/fic101", on_delay=2, off_delay=3)
>>> [a.observe("variance", rejected, t=float(t), statistic=9.0, lower=1.0, upper=5.0)
...  for t, rejected in enumerate([True, False, True, True, False, False, False])]
... # doctest: +NORMALIZE_WHITESPACE
[None, None, None, {'loop': 'area1/fic101', 'event_id': 'area1/fic101#1', 'kind': 'raised',
 'test': 'variance', 't': 3.0, 'statistic': 9.0, 'lower': 1.0, 'upper': 5.0}, None, None,
 {'loop': 'area1/fic101', 'event_id': 'area1/fic101#2', 'kind': 'cleared', 'test': 'variance',
 't': 6.0, 'statistic': 9.0, 'lower': 1.0, 'upper': 5.0}]
"""

from __future__ import annotations

TESTS = ("variance", "mean")


class AlarmTracker:
    """Per-loop alarm state for the variance and mean tests.

    ``event_id`` is ``<loop>#<n>`` with ``n`` counting the loop's events from 1. The counter is
    part of :meth:`to_state`, so that ids stay unique and stable across restarts when the state
    is persisted with each event.

    ``calm`` is ``(variance active, mean active)`` while no run towards a transition is under
    way, else None: a decision that agrees with it changes nothing, so the sample path compares
    with it instead of calling :meth:`observe`.
    """

    # a daemon holds one tracker per loop: slots and two-item lists, not dicts (about 0.4 KB less)
    __slots__ = ("loop", "on_delay", "off_delay", "_active", "_run", "_events", "calm")

    def __init__(self, loop: str, *, on_delay: int = 1, off_delay: int = 1, state: dict | None = None):
        self.loop = loop
        self.on_delay = on_delay
        self.off_delay = off_delay
        state = state or {}
        active, run = state.get("active", {}), state.get("run", {})
        self._active = [bool(active.get("variance", False)), bool(active.get("mean", False))]   # as TESTS
        # consecutive decisions against the current alarm state
        self._run = [int(run.get("variance", 0)), int(run.get("mean", 0))]
        self._events = int(state.get("events", 0))
        self._changed()

    def _changed(self) -> None:
        self.calm = None if any(self._run) else _CALM[tuple(self._active)]

    @property
    def active(self) -> dict[str, bool]:
        return dict(zip(TESTS, self._active))

    @property
    def events(self) -> int:
        return self._events

    def _event(self, kind: str, test: str, t, statistic, lower, upper) -> dict:
        self._events += 1
        return {"loop": self.loop, "event_id": f"{self.loop}#{self._events}", "kind": kind, "test": test,
                "t": t, "statistic": statistic, "lower": lower, "upper": upper}

    def observe(self, test: str, rejected: bool, *, t: float, statistic, lower, upper) -> dict | None:
        """Account one decision; returns the alarm event if this one makes a transition."""
        i = _INDEX[test]
        if rejected != self._active[i]:
            run = self._run[i] + 1
            if run >= (self.on_delay if rejected else self.off_delay):
                self._active[i] = rejected
                self._run[i] = 0
                self._changed()
                return self._event("raised" if rejected else "cleared", test, t, statistic, lower, upper)
            self._run[i] = run
            self._changed()
        elif self._run[i]:
            self._run[i] = 0
            self._changed()
        return None

    def observe_many(self, test: str, rejected, tested, t, statistic, *, lower, upper) -> list[dict]:
        """:meth:`observe` for arrays of decisions; ``tested`` masks the samples that count."""
        import numpy as np

        i = _INDEX[test]
        if not self._run[i]:
            # the common case: every decision that counts agrees with the alarm state (one
            # operation: no rejection that counts, or, while active, no acceptance that counts)
            against = np.logical_and(tested, np.logical_not(rejected) if self._active[i] else rejected)
            if not against.any():
                return []
        events = []
        for i in np.flatnonzero(tested):
            event = self.observe(test, bool(rejected[i]), t=float(t[i]), statistic=float(statistic[i]),
                                 lower=lower, upper=upper)
            if event is not None:
                events.append(event)
        return events

    def restate(self, test: str, *, t, statistic, lower, upper) -> dict:
        """A fresh event stating the current state (after a shelving hid the transitions)."""
        return self._event("raised" if self._active[_INDEX[test]] else "cleared", test, t, statistic, lower, upper)

    def clear(self, test: str, *, t) -> dict | None:
        """Clear an active alarm whatever the statistic (the loop is retrained or removed)."""
        i = _INDEX[test]
        if not self._active[i]:
            return None
        self._active[i] = False
        self._run[i] = 0
        self._changed()
        return self._event("cleared", test, t, None, None, None)

    def to_state(self) -> dict:
        return {"active": self.active, "run": dict(zip(TESTS, self._run)), "events": self._events}


_INDEX = {t: i for i, t in enumerate(TESTS)}
_CALM = {(a, m): (a, m) for a in (False, True) for m in (False, True)}   # shared, not one per loop
