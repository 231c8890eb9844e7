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
    """

    def __init__(self, loop: str, *, on_delay: int = 1, off_delay: int = 1, state: dict | None = None):
        self.loop = loop
        self.on_delay = on_delay
        self.off_delay = off_delay
        state = state or {}
        self._active = {t: bool(state.get("active", {}).get(t, False)) for t in TESTS}
        # consecutive decisions against the current alarm state
        self._run = {t: int(state.get("run", {}).get(t, 0)) for t in TESTS}
        self._events = int(state.get("events", 0))

    @property
    def active(self) -> dict[str, bool]:
        return dict(self._active)

    @property
    def events(self) -> int:
        return self._events

    def observe(self, test: str, rejected: bool, *, t: float, statistic, lower, upper) -> dict | None:
        """Account one decision; returns the alarm event if this one makes a transition."""
        active = self._active[test]
        if rejected != active:
            run = self._run[test] + 1
            if run >= (self.on_delay if rejected else self.off_delay):
                self._active[test] = rejected
                self._run[test] = 0
                self._events += 1
                return {"loop": self.loop, "event_id": f"{self.loop}#{self._events}",
                        "kind": "raised" if rejected else "cleared", "test": test, "t": t,
                        "statistic": statistic, "lower": lower, "upper": upper}
            self._run[test] = run
        elif self._run[test]:
            self._run[test] = 0
        return None

    def settled(self, test: str, rejected: bool) -> bool:
        """True when this decision can change nothing: it agrees with the alarm state and no
        run towards a transition is under way (then :meth:`observe` need not be called)."""
        return rejected == self._active[test] and not self._run[test]

    def observe_many(self, test: str, rejected, tested, t, statistic, *, lower, upper) -> list[dict]:
        """:meth:`observe` for arrays of decisions; ``tested`` masks the samples that count."""
        import numpy as np

        decisions = np.asarray(rejected)[tested]
        if not self._run[test] and (decisions == self._active[test]).all():
            return []   # the common case: every decision agrees with the alarm state
        events = []
        for i in np.flatnonzero(tested):
            event = self.observe(test, bool(rejected[i]), t=t[i], statistic=float(statistic[i]),
                                 lower=lower, upper=upper)
            if event is not None:
                events.append(event)
        return events

    def restate(self, test: str, *, t, statistic, lower, upper) -> dict:
        """A fresh event stating the current state (after a shelving hid the transitions)."""
        self._events += 1
        return {"loop": self.loop, "event_id": f"{self.loop}#{self._events}",
                "kind": "raised" if self._active[test] else "cleared", "test": test, "t": t,
                "statistic": statistic, "lower": lower, "upper": upper}

    def clear(self, test: str, *, t) -> dict | None:
        """Clear an active alarm whatever the statistic (the loop is retrained or removed)."""
        if not self._active[test]:
            return None
        self._active[test] = False
        self._run[test] = 0
        self._events += 1
        return {"loop": self.loop, "event_id": f"{self.loop}#{self._events}", "kind": "cleared",
                "test": test, "t": t, "statistic": None, "lower": None, "upper": None}

    def to_state(self) -> dict:
        return {"active": dict(self._active), "run": dict(self._run), "events": self._events}
