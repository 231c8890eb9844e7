"""Alarms: events from test decisions (transitions only, with an on-delay and an off-delay), and
their ISA-18.2 life cycle as an operator sees it (annunciation, acknowledgement, shelving).

:class:`AlarmTracker` turns decisions into transitions; :class:`Annunciator` adds what
operators do with them: a raised alarm is unacknowledged until acknowledged, a shelved test's
transitions are not annunciated (at the end of the shelving the current state is, if operators
have not heard it), and every annunciated event passes through an outbox that the caller
persists before it publishes, so that a crash in between re-publishes it (with the same
``event_id``) rather than losing it.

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

import functools
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from loopwatch.core import sequential
from loopwatch.core.arrays import Flags, Floats
from loopwatch.wire.messages import AlarmMessage, AlarmTransition

TESTS = ("variance", "mean")
#: the tests of ``test.method: cusum``: the CUSUMs of ``core.sequential``, in its (the
#: kernel's bit) order: mean_up, mean_down, variance_up, variance_down
SEQUENTIAL_TESTS = tuple(name for name, _, _ in sequential.TESTS)
#: one test's decisions over a batch: ``(test, rejected, statistic, lower, upper)``
Decisions = tuple[str, Flags, Floats, float | None, float | None]
MAX_SHELVE_S = 24 * 3600.0


class AlarmTracker:
    """Per-loop alarm state for the tests ``tests``: the window method's variance and mean
    tests (:data:`TESTS`, the default), or the cusum method's four (:data:`SEQUENTIAL_TESTS`).

    ``event_id`` is ``<loop>#<n>`` with ``n`` counting the loop's events from 1. The counter is
    part of :meth:`to_state`, so that ids stay unique and stable across restarts when the state
    is persisted with each event.

    ``calm`` is the tests' activity (``(variance active, mean active)``) while no run towards a
    transition is under way, else None: a decision that agrees with it changes nothing, so the
    sample path compares with it instead of calling :meth:`observe`.
    """

    # one per loop: slots and short lists, not dicts (memory: benchmarks/README.md)
    __slots__ = (
        "loop",
        "tests",
        "_ix",
        "on_delay",
        "off_delay",
        "_active",
        "_run",
        "_events",
        "calm",
    )

    def __init__(
        self,
        loop: str,
        *,
        on_delay: int = 1,
        off_delay: int = 1,
        state: Mapping[str, Any] | None = None,
        tests: tuple[str, ...] = TESTS,
    ):
        self.loop = loop
        self.tests = tests
        self._ix = _index(tests)  # shared by every tracker of these tests
        self.on_delay = on_delay
        self.off_delay = off_delay
        state = state or {}
        active, run = state.get("active", {}), state.get("run", {})
        self._active = [bool(active.get(t, False)) for t in tests]
        # consecutive decisions against the current alarm state
        self._run = [int(run.get(t, 0)) for t in tests]
        self._events = int(state.get("events", 0))
        self.calm: tuple[bool, ...] | None
        self._changed()

    def _changed(self) -> None:
        if any(self._run):
            self.calm = None
        else:
            key = tuple(self._active)
            self.calm = _CALM.setdefault(key, key)

    @property
    def active(self) -> dict[str, bool]:
        return dict(zip(self.tests, self._active))

    @property
    def events(self) -> int:
        return self._events

    def _event(
        self,
        kind: str,
        test: str,
        t: float | None,
        statistic: float | None,
        lower: float | None,
        upper: float | None,
    ) -> AlarmTransition:
        self._events += 1
        return {
            "loop": self.loop,
            "event_id": f"{self.loop}#{self._events}",
            "kind": kind,
            "test": test,
            "t": t,
            "statistic": statistic,
            "lower": lower,
            "upper": upper,
        }

    def observe(
        self,
        test: str,
        rejected: bool,
        *,
        t: float,
        statistic: float | None,
        lower: float | None,
        upper: float | None,
    ) -> AlarmTransition | None:
        """Account one decision; returns the alarm event if this one makes a transition."""
        i = self._ix[test]
        if rejected != self._active[i]:
            run = self._run[i] + 1
            if run >= (self.on_delay if rejected else self.off_delay):
                self._active[i] = rejected
                self._run[i] = 0
                self._changed()
                return self._event(
                    "raised" if rejected else "cleared", test, t, statistic, lower, upper
                )
            self._run[i] = run
            self._changed()
        elif self._run[i]:
            self._run[i] = 0
            self._changed()
        return None

    def observe_many(
        self, decisions: Sequence[Decisions], tested: Flags, t: Floats
    ) -> list[AlarmTransition]:
        """:meth:`observe` for arrays of decisions, of several tests at once; ``tested`` masks
        the samples that count. The tests' transitions come in time order (at one sample, in
        the order of ``decisions``), numbered so."""
        busy = []
        for d in decisions:
            i = self._ix[d[0]]
            if not self._run[i]:
                # the common case: every decision that counts agrees with the alarm state (one
                # operation: no rejection that counts, or, while active, no acceptance that counts)
                against = np.logical_and(tested, np.logical_not(d[1]) if self._active[i] else d[1])
                if not against.any():
                    continue
            busy.append(d)
        events: list[AlarmTransition] = []
        if not busy:
            return events
        for k in np.flatnonzero(tested):
            at = float(t[k])
            for test, rejected, statistic, lower, upper in busy:
                event = self.observe(
                    test,
                    bool(rejected[k]),
                    t=at,
                    statistic=float(statistic[k]),
                    lower=lower,
                    upper=upper,
                )
                if event is not None:
                    events.append(event)
        return events

    def restate(
        self,
        test: str,
        *,
        t: float | None,
        statistic: float | None,
        lower: float | None,
        upper: float | None,
    ) -> AlarmTransition:
        """A fresh event stating the current state (after a shelving hid the transitions)."""
        return self._event(
            "raised" if self._active[self._ix[test]] else "cleared",
            test,
            t,
            statistic,
            lower,
            upper,
        )

    def clear(self, test: str, *, t: float | None) -> AlarmTransition | None:
        """Clear an active alarm whatever the statistic (the loop is retrained or removed)."""
        i = self._ix[test]
        if not self._active[i]:
            return None
        self._active[i] = False
        self._run[i] = 0
        self._changed()
        return self._event("cleared", test, t, None, None, None)

    def to_state(self) -> dict[str, Any]:
        return {
            "active": self.active,
            "run": dict(zip(self.tests, self._run)),
            "events": self._events,
        }


@functools.cache
def _index(tests: tuple[str, ...]) -> dict[str, int]:
    return {t: i for i, t in enumerate(tests)}


_CALM: dict[tuple[bool, ...], tuple[bool, ...]] = {}  # shared, not one per loop


class Lifecycle:
    """The ISA-18.2 state of one test's alarm beyond active or not (a daemon holds thousands:
    slots, not a dict)."""

    __slots__ = ("acknowledged", "shelved_until", "annunciated")

    def __init__(
        self,
        acknowledged: bool = True,
        shelved_until: float | None = None,
        annunciated: bool = False,
    ):
        self.acknowledged = acknowledged
        self.shelved_until = shelved_until  # wall-clock seconds, or None
        self.annunciated = annunciated  # whether operators last heard "raised"

    def as_dict(self) -> dict[str, Any]:
        return {
            "acknowledged": self.acknowledged,
            "shelved_until": self.shelved_until,
            "annunciated": self.annunciated,
        }


class Lifecycles:
    """A :class:`Lifecycle` for each test, looked up by the test's name like a dict (slots, not
    a dict: one per loop; :func:`lifecycles` makes the class of a set of tests)."""

    __slots__ = TESTS
    TESTS: tuple[str, ...] = TESTS

    def __init__(self, state: Mapping[str, Mapping[str, Any]] | None = None):
        for test in self.TESTS:
            life = (state or {}).get(test)
            setattr(
                self,
                test,
                Lifecycle(**{k: life[k] for k in Lifecycle.__slots__ if k in life})
                if life
                else Lifecycle(),
            )

    def __getitem__(self, test: str) -> Lifecycle:
        life: Lifecycle = getattr(self, test)
        return life

    def __contains__(self, test: str) -> bool:
        return test in self.TESTS

    def items(self) -> Iterator[tuple[str, Lifecycle]]:
        return ((test, getattr(self, test)) for test in self.TESTS)


@functools.cache
def lifecycles(tests: tuple[str, ...]) -> type[Lifecycles]:
    """The :class:`Lifecycles` of these tests."""
    if tests == TESTS:
        return Lifecycles
    # a subclass keeps its parent's slots: only the new names are added
    extra = tuple(t for t in tests if t not in TESTS)
    return type("Lifecycles", (Lifecycles,), {"__slots__": extra, "TESTS": tests})


class Annunciator(AlarmTracker):
    """An :class:`AlarmTracker` with the ISA-18.2 life cycle and the outbox of one loop.

    >>> a = Annunciator("area1/fic101", "d1", wall=lambda: 1000.0)
    >>> raised = a.observe("variance", True, t=5.0, statistic=9.0, lower=1.0, upper=5.0)
    >>> a.annunciate(raised)["event_id"], a.lifecycle["variance"].acknowledged
    ('area1/fic101#1', False)
    >>> a.acknowledge(["variance"]), a.lifecycle["variance"].acknowledged
    (['variance'], True)
    >>> a.shelve(["variance"], minutes=30), a.shelved("variance")
    (2800.0, True)
    >>> cleared = a.observe("variance", False, t=6.0, statistic=3.0, lower=1.0, upper=5.0)
    >>> a.annunciate(cleared) is None, len(a.outbox)   # shelved: not annunciated
    (True, 1)
    """

    __slots__ = ("daemon", "wall", "lifecycle", "outbox")

    def __init__(
        self,
        loop: str,
        daemon: str,
        *,
        on_delay: int = 1,
        off_delay: int = 1,
        state: Mapping[str, Any] | None = None,
        lifecycle: Mapping[str, Mapping[str, Any]] | None = None,
        outbox: Iterable[AlarmMessage] = (),
        wall: Callable[[], float] = time.time,
        tests: tuple[str, ...] = TESTS,
    ):
        super().__init__(loop, on_delay=on_delay, off_delay=off_delay, state=state, tests=tests)
        self.daemon = daemon
        self.wall = wall
        self.lifecycle = lifecycles(tests)(lifecycle)
        self.outbox: tuple[AlarmMessage, ...] = tuple(
            outbox
        )  # a tuple: mostly empty, and () is shared

    def shelved(self, test: str) -> bool:
        until = self.lifecycle[test].shelved_until
        return until is not None and self.wall() < until

    def annunciate(self, event: AlarmTransition) -> AlarmMessage | None:
        """A transition the tracker made: its life cycle follows, and it goes to the outbox
        unless the test is shelved. Returns the event to publish, or None."""
        if event["kind"] == "raised":
            self.lifecycle[event["test"]].acknowledged = False
        if self.shelved(event["test"]):
            return None  # annunciation waits for the end of the shelving
        return self._announce(event)

    def _announce(self, transition: AlarmTransition) -> AlarmMessage:
        event: AlarmMessage = {**transition, "daemon": self.daemon}
        self.lifecycle[event["test"]].annunciated = event["kind"] == "raised"
        self.outbox = (*self.outbox, event)
        return event

    def published(self, event_ids: Iterable[str]) -> None:
        """These outbox events have been published."""
        done = set(event_ids)
        self.outbox = tuple(e for e in self.outbox if e["event_id"] not in done)

    def acknowledge(self, tests: list[str]) -> list[str]:
        """Acknowledge the active, unacknowledged alarms of ``tests``; returns those acknowledged."""
        acked = [t for t in tests if self.active[t] and not self.lifecycle[t].acknowledged]
        for t in acked:
            self.lifecycle[t].acknowledged = True
        return acked

    def shelve(self, tests: list[str], minutes: float) -> float:
        """Shelve ``tests`` for ``minutes`` (at most a day); returns the wall-clock end."""
        if not 0 < minutes * 60 <= MAX_SHELVE_S:
            raise ValueError(f"minutes={minutes:g} is outside (0, {MAX_SHELVE_S / 60:g}]")
        until = self.wall() + minutes * 60.0
        for t in tests:
            self.lifecycle[t].shelved_until = until
        return until

    def unshelve(
        self,
        test: str,
        *,
        t: float | None,
        statistic: float | None,
        lower: float | None,
        upper: float | None,
    ) -> AlarmMessage | None:
        """End the shelving of ``test``; returns the event that tells operators the current
        state, when they have not heard it."""
        self.lifecycle[test].shelved_until = None
        if self.active[test] == self.lifecycle[test].annunciated:
            return None
        return self._announce(
            self.restate(test, t=t, statistic=statistic, lower=lower, upper=upper)
        )

    def expired(self) -> list[str]:
        """The tests whose shelving time is up (their shelving is not yet ended)."""
        now = self.wall()
        return [
            test
            for test, life in self.lifecycle.items()
            if life.shelved_until is not None and now >= life.shelved_until
        ]

    def clear_all(self, *, t: float | None) -> list[AlarmMessage]:
        """Clear every active alarm (the loop is retrained or removed: no longer monitored) and
        return the events to publish; a removal ends the shelving too."""
        out: list[AlarmMessage] = []
        for test in self.tests:
            event = self.clear(test, t=t)
            if event is None:
                continue
            shown = self.annunciate(event)
            if shown is None and self.lifecycle[test].annunciated:
                shown = self._announce(event)
            if shown is not None:
                out.append(shown)
        return out

    def detail(self) -> dict[str, dict[str, Any]]:
        """The status's ``alarm_detail``: each test's activity, acknowledgement and shelving."""
        now = self.wall()
        return {
            t: {
                "active": self.active[t],
                "acknowledged": life.acknowledged,
                "shelved_until": life.shelved_until
                if life.shelved_until and life.shelved_until > now
                else None,
            }
            for t, life in self.lifecycle.items()
        }
