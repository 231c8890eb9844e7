"""Data quality: which samples may be tested, and what to tell the operator about the rest.

A :class:`QualityGate` sits between the decoder and the detector of one loop. It puts samples
in order, refuses duplicates and samples that go back in time, counts samples lost (``seq``
gaps), and marks samples that must not be tested:

* ``manual``: the loop is in manual mode;
* ``saturated``: ``u`` sits at an actuator limit, so the loop is open;
* ``frozen``: ``y`` has not changed for ``frozen`` samples, a sensor fault that is evidence
  neither for nor against a process change;
* ``bad_quality``: the source marks the value bad (``quality: bad``, an OPC UA Bad status);
* ``warmup``: the first samples after a gap in time, a frozen or a bad stretch, while the model's
  lags refill with real data.

A sample whose source marks it ``uncertain`` is tested, counted (``flagged``) and reported.

The window restarts whenever testing resumes after untested samples, so that no untested
residual is ever part of a decision. Every change of condition becomes an event.

>>> from loopwatch.spec import QualitySpec
>>> gate = QualityGate(QualitySpec(gap=5.0, frozen=3), warmup=2)
>>> a = gate.admit([0.0, 1.0, 2.0, 10.0, 11.0, 12.0, 13.0], [1.0] * 7, [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7])
>>> a.tested, a.resets, [e["event"] for e in a.events]
([True, True, True, False, False, True, True], [5], ['gap'])
>>> gate.admit([12.5], [1.0], [0.7]).rejected
{'t_backwards': 1}
"""

from __future__ import annotations

import heapq
import math
import types
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypedDict

import numpy as np

from loopwatch.core.arrays import Floats
from loopwatch.spec import QualitySpec

CONDITIONS = ("manual", "saturated", "frozen", "bad_quality", "warmup")
# the flags: the conditions that stop testing, and one that only marks the samples
FLAGS = (*CONDITIONS, "uncertain")
# shared by every gate with no flag on (most of them): a dict of its own is made when one goes on
_ALL_OFF = types.MappingProxyType(dict.fromkeys(FLAGS, False))

#: A message's samples: lists, or numpy arrays as a batch was decoded.
Samples = list[float] | Floats
#: A sample held for reordering: ``(t, u, y, seq, mode, quality)`` (five, without the quality,
#: in a state saved before samples had one: ``_one`` takes both).
Held = tuple[float, float, float, "int | None", "str | None", "str | None"]


class QualityEvent(TypedDict):
    """A change of condition, for the loop's health key."""

    event: str
    t: float
    detail: str


@dataclass
class Admitted:
    """The samples of one message that passed, in order, with what may be tested."""

    t: Samples = field(default_factory=list)
    u: Samples = field(default_factory=list)
    y: Samples = field(default_factory=list)
    tested: list[bool] | None = field(default_factory=list)  # None: every sample may be tested
    resets: list[int] = field(default_factory=list)  # indices before which the window restarts
    untested: dict[str, int] = field(default_factory=dict)  # condition -> samples not tested for it
    flagged: dict[str, int] = field(default_factory=dict)  # "uncertain" -> samples tested though so
    events: list[QualityEvent] = field(default_factory=list)
    rejected: dict[str, int] = field(default_factory=dict)  # reason -> samples refused
    lost: int = 0  # samples missing by seq
    arrays: tuple[Floats, Floats] | None = None  # (u, y) as numpy arrays, when the gate made them


class QualityGate:
    """Per-loop quality state. Not thread-safe: the runner's lock covers it."""

    def __init__(
        self,
        spec: QualitySpec,
        *,
        warmup: int,
        gap: float | None = None,
        state: Mapping[str, Any] | None = None,
    ):
        self.spec = spec
        self._u_min = -math.inf if spec.u_min is None else spec.u_min
        self._u_max = math.inf if spec.u_max is None else spec.u_max
        self._frozen = spec.frozen or math.inf
        self.warmup = warmup
        self.gap = spec.gap if spec.gap is not None else gap
        s = state or {}
        self.last_t: float | None = s.get("last_t")
        self.last_seq: int | None = s.get("last_seq")
        self.last_y: float | None = s.get("last_y")
        self.same = int(s.get("same", 0))  # consecutive samples equal to last_y
        self.warm = int(s.get("warm", 0))  # warm-up samples still to go
        flags = {c: bool(s.get("flags", {}).get(c, False)) for c in FLAGS}
        self._flagged = any(flags.values())  # kept in step by _set: read on every sample
        self.flags = flags if self._flagged else _ALL_OFF
        self.was_tested = bool(s.get("was_tested", True))
        # the reorder buffer; a shared empty tuple until something is held (most gates never do)
        self.heap: list[Held] | tuple[()] = [tuple(x) for x in s["heap"]] if s.get("heap") else ()
        self.bridge = bool(
            s.get("bridge", False)
        )  # keep the window across the next untested stretch
        self._arrays: tuple[Floats, Floats] | None = None
        if self.gap is None and s.get("gap") is not None:
            self.gap = float(s["gap"])

    def done_until(self) -> float | None:
        """The time of the latest sample taken (passed on, or held to be put back in order)."""
        return max(
            (t for t in [self.last_t, *(x[0] for x in self.heap)] if t is not None), default=None
        )

    def missing_before(self, seq: int, t: float) -> int:
        """How many samples ``seq`` jumps over (what :meth:`admit` would count as ``lost``), so that
        they can be asked for first; 0 without a jump, or when the reorder buffer puts samples back
        in order by time (a jump there may be a late sample still to come)."""
        if self.spec.reorder or (self.last_t is not None and t <= self.last_t):
            return 0  # put back in order later, or refused anyway
        return self._skipped(seq)

    def _skipped(self, seq: int) -> int:
        """How many sequence numbers ``seq`` skips after the last one taken."""
        last = self.last_seq
        return seq - last - 1 if last is not None and seq > last + 1 else 0

    def to_state(self) -> dict[str, Any]:
        return {
            "last_t": self.last_t,
            "last_seq": self.last_seq,
            "last_y": self.last_y,
            "same": self.same,
            "warm": self.warm,
            "flags": dict(self.flags),
            "was_tested": self.was_tested,
            "heap": [list(x) for x in self.heap],
            "gap": self.gap,
            "bridge": self.bridge,
        }

    def admit(
        self,
        t: Samples,
        u: Samples,
        y: Samples,
        seq: Sequence[int] | None = None,
        mode: Sequence[str] | None = None,
        quality: Sequence[str] | None = None,
    ) -> Admitted:
        """Account one message's samples (lists of equal length; ``quality`` None: all good)."""
        if quality is None and not self.spec.reorder and self._clean(t, u, y, seq, mode):
            arrays, self._arrays = (
                self._arrays,
                None,
            )  # not kept past the batch: a loop's largest object
            return Admitted(t, u, y, None, arrays=arrays)
        if isinstance(t, np.ndarray) and isinstance(u, np.ndarray) and isinstance(y, np.ndarray):
            # sample by sample from here: Python floats, not numpy's
            t, u, y = t.tolist(), u.tolist(), y.tolist()
        out = Admitted()
        n = len(t)
        seqs: Sequence[int | None] = seq if seq is not None else [None] * n
        modes: Sequence[str | None] = mode if mode is not None else [None] * n
        qualities: Sequence[str | None] = quality if quality is not None else [None] * n
        if self.spec.reorder:
            for i in range(n):
                self._push(out, t[i], u[i], y[i], seqs[i], modes[i], qualities[i])
            while len(self.heap) > self.spec.reorder:
                self._one(out, *heapq.heappop(self.heap))  # type: ignore[arg-type]  # held: a list
        else:
            for i in range(n):
                self._one(out, t[i], u[i], y[i], seqs[i], modes[i], qualities[i])
        return out

    def _clean(
        self,
        t: Samples,
        u: Samples,
        y: Samples,
        seq: Sequence[int] | None,
        mode: Sequence[str] | None,
    ) -> bool:
        """The common case, checked without a Python loop per sample: in order, no gap, no
        loss, automatic, within limits, not frozen, nothing pending. Updates the state if so."""
        if not self.quiet:
            return False
        if mode is not None and any(m != "auto" for m in mode):
            return False
        spec, n, last_t = self.spec, len(t), self.last_t
        if n == 1:
            if seq is not None and self.last_seq is not None and seq[0] != self.last_seq + 1:
                return False
            if not self.clean_one(t[0], u[0], y[0]):
                return False
            if seq is not None:
                self.last_seq = seq[0]
            self._arrays = None
            return True
        ta = np.asarray(t, float)
        if last_t is not None and not 0.0 < ta[0] - last_t <= self._gap:
            return False
        dt = ta[1:] - ta[:-1]
        if not dt.min() > 0.0 or dt.max() > self._gap:
            return False
        if seq is not None:
            sa = np.asarray(seq)
            first = sa[0] if self.last_seq is None else self.last_seq + 1
            if sa[0] != first or (n > 1 and not (np.diff(sa) == 1).all()):
                return False
        ua = np.asarray(u, float)
        if (spec.u_min is not None and (ua <= spec.u_min).any()) or (
            spec.u_max is not None and (ua >= spec.u_max).any()
        ):
            return False
        ya = np.asarray(y, float)
        if spec.frozen:
            repeats = ya[1:] == ya[:-1]
            if not repeats.any():  # the common case: runs of one, the first perhaps continuing
                if ya[0] == self.last_y and self.same + 1 >= spec.frozen:
                    return False
                self.same = 1
            elif not self._runs_short(ya, n):
                return False
        self.last_t, self.last_y = float(t[-1]), float(y[-1])
        if seq is not None:
            self.last_seq = seq[-1]
        self._arrays = (ua, ya)  # handed on, so that nothing converts the lists again
        return True

    def _runs_short(self, ya: Floats, n: int) -> bool:
        """Whether no run of equal values reaches ``frozen``; if so, the last run is noted."""
        # run lengths of equal consecutive values, the first run continuing the last one
        change = np.empty(n, bool)
        change[0] = ya[0] != self.last_y
        change[1:] = ya[1:] != ya[:-1]
        starts = np.flatnonzero(change)
        runs = np.diff(np.r_[starts, n])
        lead = (starts[0] if len(starts) else n) + (self.same if not change[0] else 0)
        if max(int(runs.max()) if len(runs) else 0, int(lead)) >= self.spec.frozen:
            return False
        self.same = int(runs[-1]) if len(starts) else int(lead)
        return True

    @property
    def quiet(self) -> bool:
        """Nothing pending: no condition on, no warm-up, nothing held for reordering."""
        return not (self.warm or not self.was_tested or self.heap or self._flagged)

    def clean_one(self, t: float, u: float, y: float) -> bool:
        """:meth:`_clean` for one sample without ``seq`` or ``mode``: the daemon's hot path.

        True (and the state advanced) when the sample may be tested as it is; False, with
        nothing changed, when it needs :meth:`admit`. The limits are plain attributes here
        (infinite when absent), because every attribute look-up counts on this path."""
        last_t = self.last_t
        if last_t is None:
            return self._first(t, u, y)
        if (
            not (t > last_t and t - last_t <= self._gap and self._u_min < u < self._u_max)
            or not self.quiet
        ):
            return False
        same = self.same + 1 if y == self.last_y else 1
        if same >= self._frozen:
            return False
        self.last_t, self.last_y, self.same = t, y, same
        return True

    def _first(self, t: float, u: float, y: float) -> bool:
        """The very first sample: nothing to compare its time with."""
        if not self.quiet or not self._u_min < u < self._u_max:
            return False
        self.last_t, self.last_y, self.same = t, y, 1
        return True

    @property
    def gap(self) -> float | None:
        return self._gap_value

    @gap.setter
    def gap(self, value: float | None) -> None:
        self._gap_value = value
        self._gap = math.inf if value is None else value

    def flush(self) -> Admitted:
        """Release what the reorder buffer holds (the stream has stopped)."""
        out = Admitted()
        while self.heap:
            self._one(out, *heapq.heappop(self.heap))
        return out

    def _push(
        self,
        out: Admitted,
        t: float,
        u: float,
        y: float,
        seq: int | None,
        mode: str | None,
        quality: str | None = None,
    ) -> None:
        if self.last_t is not None and t <= self.last_t:
            self._refuse(out, "late" if t < self.last_t else "duplicate_t")
        elif any(h[0] == t for h in self.heap):
            self._refuse(out, "duplicate_t")
        else:
            heap = self.heap
            if not heap:
                heap = self.heap = []
            heapq.heappush(heap, (t, u, y, seq, mode, quality))

    @staticmethod
    def _refuse(out: Admitted, reason: str) -> None:
        out.rejected[reason] = out.rejected.get(reason, 0) + 1

    def _event(self, out: Admitted, event: str, t: float, detail: str) -> None:
        out.events.append({"event": event, "t": t, "detail": detail})

    def _set(self, out: Admitted, condition: str, on: bool, t: float, detail: str) -> None:
        if self.flags[condition] != on:
            flags = {**self.flags, condition: on}
            self._flagged = any(flags.values())
            self.flags = flags if self._flagged else _ALL_OFF
            if condition != "warmup":  # implied by the gap or frozen event that started it
                self._event(out, condition if on else f"{condition}_end", t, detail)

    def _one(
        self,
        out: Admitted,
        t: float,
        u: float,
        y: float,
        seq: int | None,
        mode: str | None,
        quality: str | None = None,
    ) -> None:
        last_t = self.last_t
        if last_t is not None and t <= last_t:
            self._refuse(out, "duplicate_t" if t == last_t else "t_backwards")
            return
        if seq is not None:
            last = self.last_seq
            if last is not None:
                if seq == last:
                    self._refuse(out, "duplicate_seq")
                    return
                skipped = self._skipped(seq)
                if skipped:
                    out.lost += skipped
                    self._event(
                        out, "sample_loss", t, f"{skipped} samples missing before seq {seq}"
                    )
                elif seq < last:
                    # time went on but seq went back: the publisher restarted its count
                    self._event(out, "seq_reset", t, f"seq went from {last} to {seq}")
            self.last_seq = seq
        self.last_t = t
        if last_t is not None and self.gap is not None and t - last_t > self.gap:
            self._event(
                out, "gap", t, f"{t - last_t:g} s since the last sample (tolerance {self.gap:g} s)"
            )
            self.warm = self.warmup
        frozen_limit = self.spec.frozen
        if frozen_limit:
            self.same = self.same + 1 if y == self.last_y else 1
            self.last_y = y
            frozen = self.same >= frozen_limit
            if frozen != self.flags["frozen"]:
                self._set(
                    out,
                    "frozen",
                    frozen,
                    t,
                    f"y = {y!r} for {self.same} samples" if frozen else "y moves again",
                )
                if not frozen:
                    self.warm = self.warmup  # the model's lags hold the frozen values
        self._set(
            out,
            "manual",
            mode == "manual",
            t,
            "mode is manual" if mode == "manual" else "mode is auto",
        )
        lo, hi = self.spec.u_min, self.spec.u_max
        saturated = (lo is not None and u <= lo) or (hi is not None and u >= hi)
        self._set(
            out,
            "saturated",
            saturated,
            t,
            f"u = {u!r} at its limit" if saturated else "u off its limits",
        )
        bad = quality == "bad"
        if bad != self.flags["bad_quality"]:
            self._set(
                out,
                "bad_quality",
                bad,
                t,
                "the source marks the value bad" if bad else "the source's value is good again",
            )
            if not bad:
                self.warm = self.warmup  # the model's lags hold the bad stretch's values
        uncertain = quality == "uncertain"
        self._set(
            out,
            "uncertain",
            uncertain,
            t,
            "the source marks the value uncertain"
            if uncertain
            else "the source's value is no longer uncertain",
        )
        if uncertain:
            out.flagged["uncertain"] = out.flagged.get("uncertain", 0) + 1
        self._set(
            out,
            "warmup",
            self.warm > 0,
            t,
            f"{self.warm} samples refill the model's lags"
            if self.warm
            else "model history valid again",
        )
        reasons = [c for c in CONDITIONS if self.flags[c]]
        if self.warm:
            self.warm -= 1
        tested = not reasons
        if tested and not self.was_tested:
            if self.bridge:
                self.bridge = False
            else:
                out.resets.append(len(out.t))
        for c in reasons:
            out.untested[c] = out.untested.get(c, 0) + 1
        self.was_tested = tested
        # the gate's own Admitted(), which this fills, holds lists
        out.t.append(t)  # type: ignore[union-attr]
        out.u.append(u)  # type: ignore[union-attr]
        out.y.append(y)  # type: ignore[union-attr]
        out.tested.append(tested)  # type: ignore[union-attr]
