"""One loop's online assessments, without I/O: a rolling horizon of samples, refreshed every
``assess.every`` samples, and the verdict changes announced as events.

The runner keeps an :class:`Assessor` per loop with ``assess.enabled`` and feeds it every
admitted sample (:meth:`Assessor.add`, :meth:`Assessor.extend`: a copy into a ring, no
computation; the hot path's single-sample message is kept as it came, in a short list
(:meth:`Assessor.add_single`), which is read into the ring in blocks of :data:`PENDING` (at most
the horizon) or before anything reads the ring). When
:attr:`Assessor.due`, the daemon takes a :meth:`Assessor.snapshot` (a copy of the horizon),
computes :func:`compute` off the sample path, and hands the result back to
:meth:`Assessor.apply`, which keeps it for the status map and returns the events of the verdicts
that changed: ``oscillating``, ``oscillation_ended``, ``stiction_suspected``,
``stiction_cleared``.

The ring holds ``u`` and ``y`` as 32-bit floats and the mode as a byte: 9 bytes a sample, 32 KB
for the default horizon of 3,600; from the first sample that carries a set point ``r`` (the wire's
optional field), ``r`` too, 4 bytes more (46 KB). The error is ``r - y`` when every sample of the
horizon carried ``r``, else ``y`` less its trend (a horizon partly without ``r`` has no error to
take the variability of); the sample time is the mean step of ``t`` since the previous refresh.

>>> from loopwatch.spec import AssessSpec
>>> a = Assessor(AssessSpec(enabled=True, horizon=600, every=600), dead_time=2)
>>> k = np.arange(600)
>>> y = np.sin(2 * np.pi * k / 50.0) + 0.05 * np.random.default_rng(0).standard_normal(600)
>>> a.extend(k * 2.0, -y, y)
>>> a.due
True
>>> [e["event"] for e in a.apply(compute(a.snapshot()))]
['oscillating']
>>> a.status()["oscillating"], round(a.status()["period_s"])
(True, 100)
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, TypedDict

import numpy as np
import numpy.typing as npt

from loopwatch import wire
from loopwatch.assess import assess, score
from loopwatch.core.arrays import Floats
from loopwatch.spec import AssessSpec

#: single-sample messages kept in a list before they go into the ring as one block: appending
#: the message that is already there is the cheapest store on the sample path
#: (benchmarks/README.md, "Loop assessments"); the daemon's once-a-second refresh check
#: (``LoopRunner.assessment_due``) empties it, so only a loop of more samples a second than this
#: holds a full one (about 70 KB of bytes objects)
PENDING = 1024


class AssessmentEvent(TypedDict):
    """A verdict that changed: a loop event's ``event`` and ``reason``, at sample time ``t``."""

    event: str
    t: float
    reason: str


@dataclass(frozen=True)
class Snapshot:
    """A copy of the horizon, and what the assessments need besides."""

    u: np.ndarray
    y: np.ndarray
    manual: np.ndarray
    sample_time: float | None
    t: float
    dead_time: int | None
    u_limits: tuple[float, float] | None
    r: np.ndarray | None = None  # the set point, when every sample of the horizon had one


def compute(snap: Snapshot) -> dict[str, Any] | None:
    """The assessments of a snapshot (pure; the slow part, to run off the sample path).

    ``None`` when the sample time cannot be told (fewer than two samples, or ``t`` not moving).
    """
    if snap.sample_time is None or not snap.sample_time > 0:
        return None
    out = assess(
        snap.u,
        snap.y,
        snap.r,
        snap.manual,
        sample_time=snap.sample_time,
        dead_time=snap.dead_time,
        u_limits=snap.u_limits,
    )
    out["t"] = snap.t
    return out


class Assessor:
    """The rolling horizon and latest assessments of one loop."""

    # slots: add() runs on the sample path, and slot access is the cheaper
    __slots__ = (
        "section",
        "dead_time",
        "u_limits",
        "_u",
        "_y",
        "_manual",
        "_r",
        "_views",
        "_size",
        "_next",
        "_count",
        "_since",
        "_t_first",
        "_t_last",
        "_sample_time",
        "_latest",
        "_verdicts",
        "pending",
        "limit",
    )

    def __init__(
        self,
        section: AssessSpec,
        *,
        dead_time: int | None = None,
        u_limits: tuple[float, float] | None = None,
    ) -> None:
        self.section = section
        self.dead_time = section.dead_time if section.dead_time is not None else dead_time
        self.u_limits = u_limits
        n = section.horizon
        # array rings: a scalar store costs a sample far less than numpy's; numpy views over the
        # same memory take blocks and make the snapshot
        self._u, self._y, self._manual = (
            array("f", bytes(4 * n)),
            array("f", bytes(4 * n)),
            array("b", bytes(n)),
        )
        # u, y (float32) and manual (int8)
        self._views: tuple[npt.NDArray[Any], ...] = (
            np.frombuffer(self._u, np.float32),
            np.frombuffer(self._y, np.float32),
            np.frombuffer(self._manual, np.int8),
        )
        self._r: array[float] | None = None  # the set point's ring, from the first sample with one
        self._size = n
        self._next = 0  # the ring's next slot
        self._count = 0  # samples ever added
        self._since = 0  # samples added since the last snapshot
        self._t_first = self._t_last = 0.0  # of the samples since the last snapshot
        self._sample_time: float | None = None
        self._latest: dict[str, Any] | None = None
        self._verdicts = {"oscillating": False, "stiction": False}
        #: wire.SINGLE messages not in the ring yet: :meth:`add_single` appends to it, and so
        #: does the runner's hot path itself (a call costs more than the append), each calling
        #: :meth:`flush` once it holds ``limit``
        self.pending: list[bytes] = []
        self.limit = min(PENDING, n)  # a block no longer than the ring

    # -- the sample path: copies only ------------------------------------------------------

    def add_single(self, payload: bytes) -> None:
        """One automatic sample without a set point, as the message of the wire's
        :data:`~loopwatch.wire.SINGLE` form it came in (already read and admitted)."""
        p = self.pending
        p.append(payload)
        if len(p) >= self.limit:
            self.flush()

    def add(self, t: float, u: float, y: float, manual: bool = False, r: float = math.nan) -> None:
        """One sample into the ring (``r`` NaN: no set point)."""
        self.flush()
        i = self._next
        self._u[i] = u
        self._y[i] = y
        self._manual[i] = manual
        if self._r is not None:
            self._r[i] = r
        elif r == r:
            self._with_r()[i] = r
        if not self._since:
            self._t_first = t
        self._t_last = t
        self._next = i + 1 if i + 1 < self._size else 0
        self._count += 1
        self._since += 1

    def extend(
        self,
        t: Sequence[float] | Floats,
        u: Sequence[float] | Floats,
        y: Sequence[float] | Floats,
        manual: Sequence[bool] | None = None,
        r: Sequence[float] | Floats | None = None,
    ) -> None:
        """A block of samples into the ring (sequences of one length; ``r`` None: no set
        point)."""
        n, size = len(t), self.section.horizon
        if n == 0:
            return
        self.flush()
        skipped = max(0, n - size)  # a block longer than the ring: the samples its last overwrite
        keep = slice(skipped, n)
        if r is not None and self._r is None:
            self._with_r()
        cols: list[Any] = [
            np.asarray(u, np.float32)[keep],
            np.asarray(y, np.float32)[keep],
            0 if manual is None else np.asarray(manual, np.int8)[keep],
        ]
        if self._r is not None:
            cols.append(np.nan if r is None else np.asarray(r, np.float32)[keep])
        self._count += skipped
        self._next = (self._next + skipped) % size
        self._store(n - skipped, cols)
        if not self._since:
            self._t_first = float(t[0])
        self._t_last = float(t[-1])
        self._since += n

    def _store(self, m: int, cols: Sequence[Any]) -> None:
        """``m`` samples (at most the horizon) into the rings from the next slot on, wrapping
        round: one column (or one value for all ``m``) a ring, in the order of the views."""
        size, i = self._size, self._next
        first = min(m, size - i)  # up to the ring's end, then from its start
        for view, col in zip(self._views, cols):
            if np.isscalar(col):
                view[i : i + first] = col
                view[: m - first] = col
            else:
                view[i : i + first] = col[:first]
                view[: m - first] = col[first:]
        self._count += m
        self._next = (i + m) % size

    def flush(self) -> None:
        """The pending single-sample messages into the ring, as :meth:`add` would have put them
        one by one (no manual, no set point)."""
        p = self.pending
        if not p:
            return
        block = wire.read_singles(p)
        p.clear()
        n = len(block)  # at most the horizon
        self._store(n, (block["u"], block["y"], 0, np.nan))  # no manual, no set point
        if not self._since:
            self._t_first = float(block["t"][0])
        self._t_last = float(block["t"][-1])
        self._since += n

    def _with_r(self) -> array[float]:
        """The set point's ring, made on its first value: NaN (unknown) for what came before."""
        self._r = array("f", np.full(self._size, np.nan, np.float32).tobytes())
        self._views = (*self._views[:3], np.frombuffer(self._r, np.float32))
        return self._r

    @property
    def due(self) -> bool:
        """Whether a refresh is due: enabled, ``every`` new samples, and a full horizon."""
        waiting = len(self.pending)  # the single samples not yet in the ring count too
        return (
            self.section.enabled
            and self._since + waiting >= self.section.every
            and self._count + waiting >= self.section.horizon
        )

    def snapshot(self) -> Snapshot:
        """A copy of the horizon in time order; restarts the count to the next refresh."""
        self.flush()
        size = self.section.horizon
        n = min(self._count, size)
        order = np.arange(self._count - n, self._count) % size
        u, y, manual = (view[order] for view in self._views[:3])
        r = None
        if self._r is not None:
            r = self._views[3][order].astype(np.float64)
            if np.isnan(r).any():
                r = None
        if self._since >= 2 and self._t_last > self._t_first:
            self._sample_time = (self._t_last - self._t_first) / (self._since - 1)
        self._since = 0
        return Snapshot(
            u.astype(np.float64),
            y.astype(np.float64),
            manual.astype(bool),
            self._sample_time,
            self._t_last,
            self.dead_time,
            self.u_limits,
            r,
        )

    # -- the result ----------------------------------------------------------------------------

    def apply(self, result: dict[str, Any] | None) -> list[AssessmentEvent]:
        """Keep ``result`` (of :func:`compute`) and return the events of the changed verdicts.

        An assessment that came out ``null`` keeps the previous verdict: no data, no news.
        """
        if result is None:
            return []
        self._latest = result
        events: list[AssessmentEvent] = []
        osc, st = result["oscillation"], result["stiction"]
        if osc is not None and osc["detected"] != self._verdicts["oscillating"]:
            self._verdicts["oscillating"] = osc["detected"]
            if osc["detected"]:
                events.append(
                    _event(
                        "oscillating",
                        result["t"],
                        f"period {osc['period_s']:.4g} s, amplitude "
                        f"{osc['amplitude']:.4g}, regularity {osc['regularity']:.3g}",
                    )
                )
            else:
                events.append(_event("oscillation_ended", result["t"], "no regular oscillation"))
        if st is not None and st["detected"] != self._verdicts["stiction"]:
            self._verdicts["stiction"] = st["detected"]
            said = [m for m, v in st["methods"].items() if v["verdict"]]
            if st["detected"]:
                events.append(
                    _event(
                        "stiction_suspected",
                        result["t"],
                        f"index {st['index']}, confidence {st['confidence']} ({', '.join(said)})",
                    )
                )
            else:
                events.append(
                    _event(
                        "stiction_cleared",
                        result["t"],
                        f"index {st['index']}, confidence {st['confidence']}",
                    )
                )
        return events

    def status(self) -> dict[str, Any] | None:
        """The status map's ``assessments`` field: the latest verdicts and figures, or ``None``."""
        a = self._latest
        if a is None:
            return None
        osc, st = a["oscillation"], a["stiction"]
        return {
            "t": a["t"],
            "samples": a["samples"],
            "service_factor": a["service_factor"],
            "saturation": a["saturation"],
            "variability": a["variability"],
            "setpoint_changes": a["setpoint_changes"],
            "oscillating": self._verdicts["oscillating"],
            "period_s": osc["period_s"] if osc else None,
            "amplitude": osc["amplitude"] if osc else None,
            "regularity": osc["regularity"] if osc else None,
            "stiction": self._verdicts["stiction"],
            "stiction_index": st["index"] if st else None,
            "stiction_confidence": st["confidence"] if st else None,
            "harris_index": a["harris_index"],
            "score": score(a),
        }

    def score(self) -> float:
        """The assessments' share of the bad-actor score (:func:`loopwatch.assess.score`)."""
        return 0.0 if self._latest is None else score(self._latest)


def _event(name: str, t: float, reason: str) -> AssessmentEvent:
    return {"event": name, "t": t, "reason": reason}
