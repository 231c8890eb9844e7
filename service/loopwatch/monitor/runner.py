"""One monitored loop: commissioning, data quality, testing and alarms, with no I/O.

A :class:`LoopRunner` takes decoded sample blocks and returns what is to be published. The
daemon owns the I/O (Zenoh, files, threads); the runner owns the rules:

* ``training``: good samples are collected until ``training.samples`` have arrived, then the
  runner asks for a fit (``Output.fit``), which the daemon runs off the sample path. Training
  needs contiguous data (the model's lags span samples), so a sample that may not be tested
  (manual, saturated, frozen, after a gap) restarts the collection (an extended record longer
  than the last fitted is fitted as it is: :meth:`Commissioning.collect`). A ``cusum`` fit that its
  record cannot support (:attr:`CusumDetector.supported`) sends the loop back to training for a
  record twice as long, up to ``training.max_samples`` (event ``training_extended``).
* ``fitting``: samples that arrive meanwhile are kept and tested as soon as the fit is done,
  so commissioning loses none.
* ``monitoring`` and ``alarm``: every sample that the :class:`~loopwatch.monitor.quality.QualityGate`
  passes as testable is tested; the others keep the model's history going but take no part in
  a decision, and the window restarts after them.
* ``failed``: the fit failed; the reason is in the status until a retrain is requested.

Alarms follow the ISA-18.2 life cycle of :class:`~loopwatch.monitor.alarms.Annunciator`: raised
after ``alarm.on_delay`` rejections, cleared after ``alarm.off_delay`` acceptances,
acknowledged, shelved for a limited time. Missing data (a stale loop, untested samples) never
clears an active alarm. Commissioning is :mod:`loopwatch.monitor.commissioning`.
"""

from __future__ import annotations

import functools
import math
import threading
import time
import types
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from loopwatch.core.arrays import Flags, Floats
from loopwatch.core.cusum_detector import MEAN_BITS, VARIANCE_BITS, CusumDetector
from loopwatch.core.detector import Detector, NotFittedError
from loopwatch.core.innovation_kernel import OUTSIDE_TRAINING
from loopwatch.core.kernel import Step
from loopwatch.core.window import Thresholds, band_severity
from loopwatch.monitor.alarms import SEQUENTIAL_TESTS, TESTS, Annunciator, Decisions
from loopwatch.monitor.assessor import Assessor, Snapshot
from loopwatch.monitor.commissioning import Commissioning, train
from loopwatch.monitor.quality import Admitted, QualityGate, Samples
from loopwatch.spec import LoopSpec
from loopwatch.wire import SINGLE, SINGLE_HEADS, SampleBlock, StatsEncoder, finite_or_none
from loopwatch.wire.messages import (
    AlarmMessage,
    AlarmTransition,
    Head,
    HealthMessage,
    LoopEventMessage,
    LoopStatusMessage,
    StatsMessage,
)

STATE_VERSION = 2
#: the share of its record by which a training loop's record grows between two saves of its
#: state (:meth:`LoopRunner.worth_saving`)
TRAINING_SAVE_SHARE = 0.01
# shared read-only empty counts: most loops count nothing
_NONE_YET: Mapping[str, int] = types.MappingProxyType({})


@functools.cache
def _bits(active: tuple[bool, ...]) -> int:
    """The kernel's alarm mask of the tests active in ``active`` (bit i for test i)."""
    return sum(1 << i for i, a in enumerate(active) if a)


def _undecided(statistic: float, mean_statistic: float) -> tuple[bool, bool]:
    raise NotFittedError("the loop has no baseline to decide with")


@dataclass
class Output:
    """What one call asks the daemon to publish or do."""

    stats: StatsMessage | None = None
    # stats of samples held back while fitting
    backlog: list[StatsMessage] = field(default_factory=list)
    # alarm events, already in the outbox
    alarms: list[AlarmMessage] = field(default_factory=list)
    # loop events (registry, commissioning, ack, shelve)
    events: list[LoopEventMessage] = field(default_factory=list)
    health: list[HealthMessage] = field(default_factory=list)  # data-quality events
    fit: bool = False  # training data are complete: run train() off the sample path
    persist: bool = False  # something durable changed (baseline, alarm state): save now


class LoopRunner:
    """The detector, quality gate, alarm state and counters of one loop.

    Thread-safe: every public method takes the runner's lock, so the sample path, queries,
    timers and fits may come from any thread. ``lock`` is public for one use: a caller that
    publishes what a call returned holds it across the call and the publishing, so that one
    loop's outputs go out in the order they were made (re-entrant: the call takes it again).
    """

    def __init__(
        self,
        spec: LoopSpec,
        daemon: str,
        saved: Mapping[str, Any] | None = None,
        *,
        wall: Callable[[], float] = time.time,
        mono: Callable[[], float] = time.monotonic,
    ):
        self.spec = spec
        # a runner's spec comes from the registry, which sets the id
        self.loop: str = spec.id  # type: ignore[assignment]
        self.daemon = daemon
        self.wall, self.mono = wall, mono
        self.lock = threading.RLock()
        self.detector = Detector(spec)
        # test.method cusum: its detector (the window's stays unfitted, and its fast path off)
        self.cusum = CusumDetector(spec) if spec.test.method == "cusum" else None
        self.outside_training = False  # cusum: the last sample was outside the training's range
        self.state = "training"
        self.reason: str | None = None
        # counts, and three maps of counts by reason, by condition and by flag
        self.counters: dict[str, Any] = {
            "samples": 0,
            "tested": 0,
            "lost": 0,
            "recovered": 0,
            "training_restarts": 0,
            "alarms_raised": 0,
            "rejected": _NONE_YET,
            "untested": _NONE_YET,
            "flagged": _NONE_YET,
        }  # made on the first count
        self.last_t: float | None = None  # of the last sample
        self.last_statistic: float | None = None  # of the last decision
        self.stale = False
        self.closed = False  # handed over to another daemon: input is no longer taken
        self._arrival, self._seen = mono(), 0
        self._commissioning: Commissioning | None = Commissioning(need=spec.training.samples)
        alarm_state, gate_state, events, lifecycle = None, None, 0, None
        outbox: Iterable[AlarmMessage] = ()
        if saved is not None:
            events = int(saved.get("alarm", {}).get("events", 0))
            if saved.get("version") == STATE_VERSION and spec.describes(saved.get("spec")):
                self._restore(saved)
                alarm_state, gate_state = saved.get("alarm"), saved.get("quality")
                lifecycle, outbox = saved.get("lifecycle"), saved.get("outbox", ())
            elif saved.get("version") == STATE_VERSION:
                # the entry changed while the daemon was down (or its defaults, on an upgrade):
                # the baseline goes, as on a retrain, but what the old one raised is cleared,
                # not forgotten, and its events not yet published still go out
                outbox, events = _retired(self.loop, daemon, saved, wall)
        self.alarms = Annunciator(
            self.loop,
            daemon,
            on_delay=spec.alarm.on_delay or 1,  # never None: LoopSpec sets it by method
            off_delay=spec.alarm.off_delay or spec.test.window,
            state=alarm_state or {"events": events},
            lifecycle=lifecycle,
            outbox=outbox,
            wall=wall,
            tests=TESTS if self.cusum is None else SEQUENTIAL_TESTS,
        )
        self.gate = QualityGate(spec.quality, warmup=self._warmup(), state=gate_state)
        self.assessor = _assessor(spec)
        # the hot path appends its messages to the assessor's list itself: a call costs more
        self._assess_pending = self.assessor.pending if self.assessor is not None else None
        self._encoder: StatsEncoder | None = None
        self._baseline_changed()

    def _baseline_changed(self) -> None:
        """The hot path's constants (the encoder packs the bands): remade whenever the baseline
        changes."""
        th = self.detector.thresholds
        self._rejects: Callable[[float, float], tuple[bool, bool]]
        if self.cusum is not None and self.state in ("monitoring", "alarm"):
            # a CUSUM's statistic is a fraction of its threshold: band nil to 1
            self._encoder = StatsEncoder(self.loop, self.daemon, None, 1.0, None, 1.0)
            self._rejects = _undecided
        elif th is not None and self.state in ("monitoring", "alarm"):
            self._encoder = StatsEncoder(
                self.loop, self.daemon, th.lower, th.upper, th.mean_lower, th.mean_upper
            )
            self._rejects = th.rejects
        else:
            self._encoder = None
            self._rejects = _undecided
        self._step: Step = self.detector.step  # called only while there is an encoder
        self._mean_alarms = self.spec.alarm.mean

    def _warmup(self) -> int:
        model = self.detector.model if self.cusum is None else self.cusum.model
        if model is not None:
            lag = model.lag
        else:
            # before the fit ('auto' orders not yet chosen): the most the model may need
            na, nb, nk = self.spec.model.largest_orders()
            lag = max(na, nk + nb - 1)
        return max(lag, self.spec.undermodelling.lags) + 1

    # -- persistence --------------------------------------------------------------------------

    def _restore(self, saved: Mapping[str, Any]) -> None:
        det = saved.get("detector")
        if det and "kernel" in det:
            spec = self.spec if self.spec.describes(det.get("spec")) else None
            if det.get("method") == CusumDetector.method:
                self.cusum = CusumDetector.from_state(det, spec)
                self.reason = self._unsupported()
            else:
                self.detector = Detector.from_state(det, spec)
            self.state = (
                saved["state"] if saved.get("state") in ("monitoring", "alarm") else "monitoring"
            )
            self._commissioning = None
        elif saved.get("state") == "failed":
            self.state, self.reason = "failed", saved.get("reason")
            self._commissioning = None
        else:
            self._commissioning = Commissioning(
                saved.get("training"),
                need=self.spec.training.samples,
                most=self.spec.training.most(),
            )
            if self._commissioning.complete():
                self.state = "fitting"  # stopped before the fit was in: the daemon fits at once
        for key in self.counters:
            if key in saved.get("counters", {}):
                value = saved["counters"][key]
                self.counters[key] = (
                    (dict(value) if value else _NONE_YET) if isinstance(value, dict) else value
                )
        last = saved.get("last", {})
        self.last_t, self.last_statistic = last.get("t"), last.get("statistic")

    def to_state(self) -> dict[str, Any]:
        with self.lock:
            state: dict[str, Any] = {
                "version": STATE_VERSION,
                "spec": self.spec.dump(),
                "state": self.state,
                "reason": self.reason,
                "alarm": self.alarms.to_state(),
                "lifecycle": {k: v.as_dict() for k, v in self.alarms.lifecycle.items()},
                "outbox": list(self.alarms.outbox),
                "quality": self.gate.to_state(),
                "counters": {
                    k: (dict(v) if isinstance(v, Mapping) else v) for k, v in self.counters.items()
                },
                "last": {"t": self.last_t, "statistic": self.last_statistic},
                "detector": self._fitted_state(),
            }
            if self.state in ("training", "fitting") and self._commissioning is not None:
                state["training"] = self._commissioning.to_state()
            return state

    def worth_saving(self, since: int) -> bool:
        """Whether the samples received since the count ``since`` (at the state's last save)
        are worth a save: any, except in training, where the state carries the whole training
        record. There a save is worth it once the record may have grown by
        :data:`TRAINING_SAVE_SHARE`. So saving a record of n samples costs about n /
        TRAINING_SAVE_SHARE over its collection, not n^2 / (samples a flush). A crash then
        loses at most that share of the record; the loop collects on after it."""
        c = self._commissioning
        if c is None or self.state != "training":
            return True
        grown: int = self.counters["samples"] - since
        return grown >= max(1, int(TRAINING_SAVE_SHARE * len(c.t)))

    def _fitted_state(self) -> dict[str, Any] | None:
        det: Detector | CusumDetector = self.detector if self.cusum is None else self.cusum
        return det.to_state() if det.fitted else None

    @property
    def outbox(self) -> tuple[AlarmMessage, ...]:
        """Alarm events persisted but not yet published (a crash may have come in between)."""
        return self.alarms.outbox

    def published(self, event_ids: Iterable[str]) -> None:
        """The daemon has published these outbox events."""
        with self.lock:
            self.alarms.published(event_ids)

    def release(self) -> dict[str, Any]:
        """Stop taking input (another daemon takes the loop over) and return the final state.

        Nothing is cleared: the alarm state goes with the loop to its next owner."""
        with self.lock:
            self.closed = True
            self._encoder = None  # the fast path now declines, and feed() drops
            return self.to_state()

    def done_until(self) -> float | None:
        """The time of the latest sample this loop has taken: a new owner skips what precedes it."""
        with self.lock:
            return self.gate.done_until()

    def resumed(self, next_t: float | None = None) -> None:
        """The state came from a daemon that died. Unless ``next_t``, the first sample to come,
        follows on from it (the samples since were kept, and are replayed), the hole in time is a
        gap (the model's lags are refilled), but the test window is kept, so that the test decides
        again as soon as the lags are full instead of after a whole new window."""
        with self.lock:
            last, gap = self.gate.last_t, self.gate.gap
            if next_t is not None and last is not None and 0.0 < next_t - last <= (gap or math.inf):
                return  # no hole: the replay tests exactly what the dead daemon did, the same way
            # the next sample goes the gate's slow way, which sees the gap (or its absence)
            self.gate.bridge, self.gate.was_tested = True, False

    # -- samples ------------------------------------------------------------------------------

    def reject(self, reason: str, n: int = 1) -> None:
        """Count input refused for ``reason``."""
        with self.lock:
            self._count("rejected", reason, n)

    def _training_set(self) -> Commissioning:
        c = self._commissioning
        if c is None:
            raise RuntimeError(f"loop {self.loop}: no training set in state {self.state!r}")
        return c

    def _count(self, kind: str, key: str, n: int) -> None:
        counts = self.counters[kind]
        if counts is _NONE_YET:
            counts = self.counters[kind] = {}
        counts[key] = counts.get(key, 0) + n

    def feed(self, block: SampleBlock) -> Output:
        """Account one decoded message; returns the stats and any events to publish."""
        with self.lock:
            out = Output()
            if self.closed:
                return out
            if self.stale:
                self.stale = False
                out.health.append(
                    self._health("stale_end", float(block.t[0]), "samples arrive again")
                )
            self.counters["samples"] += len(block.t)
            if self.state == "fitting":
                # held back and tested once the fit is in: its stats come then
                self._training_set().hold(block)
                return out
            admitted = self.gate.admit(
                block.t, block.u, block.y, block.seq, block.mode, block.quality
            )
            self._account(out, admitted)
            if not len(admitted.t):
                return out
            self.last_t = float(admitted.t[-1])
            self._assess_later(admitted, block.mode, block.r)
            if self.state in ("monitoring", "alarm"):
                self._test(out, admitted, block.batch)
            elif self.state == "training":
                self._collect(out, admitted, block.batch)
            else:
                out.stats = self._untested_stats(admitted.t, block.batch)
            return out

    def missing_before(self, block: SampleBlock) -> int:
        """Samples missing by ``seq`` before the block (0: none, or none to ask for: no ``seq``,
        fitting, handed over): the daemon asks the publisher's cache for them before the block."""
        if block.seq is None:
            return 0
        with self.lock:
            if self.closed or self.state == "fitting":  # the gate has not seen the held samples
                return 0
            return self.gate.missing_before(int(block.seq[0]), float(block.t[0]))

    def recovered(self, block: SampleBlock) -> Output:
        """Samples that a publisher's cache gave back after a hole: :meth:`feed`, counted."""
        with self.lock:
            if not self.closed:
                self.counters["recovered"] += len(block.t)
            return self.feed(block)

    def fast_single(
        self,
        payload: bytes,
        _unpack: Callable[[bytes], tuple[Any, ...]] = SINGLE.unpack,
        _t: bytes = SINGLE_HEADS[0],
        _u: bytes = SINGLE_HEADS[1],
        _y: bytes = SINGLE_HEADS[2],
    ) -> bytes | Output | None:
        """The daemon's hot path: one message in the wire's :data:`~loopwatch.wire.SINGLE` form,
        an automatic sample with no ``seq`` or ``mode``.

        Returns the encoded stats when nothing else happened, an :class:`Output` when something
        did (an alarm transition, a window not yet full), or None, having changed nothing, when
        the message needs :meth:`feed`: not in that form, a number not finite, or a sample that
        the quality gate must look at more closely.
        """
        if len(payload) != 34:  # SINGLE.size
            return None
        # wire.read_single, inlined: every call counts on this path
        h1, t, h2, u, h3, y = _unpack(payload)
        if h1 != _t or h2 != _u or h3 != _y or (t + u + y) * 0.0 != 0.0:
            return None
        with self.lock:
            encoder = self._encoder
            if encoder is None or self.stale or not self.gate.clean_one(t, u, y):
                return None
            counters = self.counters
            counters["samples"] += 1
            if self.cusum is not None:
                return self._fast_cusum(payload, t, u, y, encoder, self.cusum)
            counters["tested"] += 1
            residual, variance, stat, mean = self._step(u, y)
            pending = self._assess_pending
            if pending is not None:
                pending.append(payload)
                if len(pending) >= self.assessor.limit:  # type: ignore[union-attr]
                    self.assessor.flush()  # type: ignore[union-attr]
            alarm, mean_alarm = self._rejects(stat, mean)
            calm = self.alarms.calm
            if (
                stat == stat
                and calm is not None
                and alarm == calm[0]
                and (not self._mean_alarms or mean_alarm == calm[1])
            ):
                self.last_t = t
                self.last_statistic = stat
                return encoder.single(
                    self.state, t, residual, variance, stat, alarm, mean, mean_alarm
                )
            out = Output()
            self._decided(out, t, (residual, variance, stat, mean), alarm, mean_alarm)
            return out

    def _fast_cusum(
        self,
        payload: bytes,
        t: float,
        u: float,
        y: float,
        encoder: StatsEncoder,
        det: CusumDetector,
    ) -> bytes | Output:
        """:meth:`fast_single` for the CUSUMs: the encoded stats while every test's crossing
        (or not) agrees with its alarm state, else what :meth:`feed` would give."""
        self.last_t = t
        r = det.step(u, y)
        pending = self._assess_pending
        if pending is not None:
            pending.append(payload)
            if len(pending) >= self.assessor.limit:  # type: ignore[union-attr]
                self.assessor.flush()  # type: ignore[union-attr]
        mask = r[3]
        calm = self.alarms.calm
        # mask 0 where the training does not support the ARL0; OUTSIDE_TRAINING is never calm
        if r[2] == r[2] and calm is not None and (mask if det.supported else 0) == _bits(calm):
            self.counters["tested"] += 1
            self.outside_training = False
            e, var, _, _, vstat, mstat = r
            self._note(t, max(vstat, mstat))
            return encoder.single(
                self.state,
                t,
                e,
                var,
                vstat,
                bool(mask & VARIANCE_BITS),
                mstat,
                bool(mask & MEAN_BITS),
            )
        out = Output()
        self._cusum_decided(out, t, True, r, det)
        return out

    def _decided(
        self,
        out: Output,
        t: float,
        r: tuple[float, float, float, float],
        alarm: bool,
        mean_alarm: bool,
    ) -> None:
        """Decisions and stats of one tested sample (``r`` is what the detector's update gave)."""
        # only while testing, so fitted: the thresholds are there (no check on the sample path)
        th: Thresholds = self.detector.thresholds  # type: ignore[assignment]
        residual, variance, raw_stat, raw_mean = r
        stat, mean = finite_or_none(raw_stat), finite_or_none(raw_mean)
        self._decide(out, "variance", alarm, t, stat, th.lower, th.upper)
        if self.spec.alarm.mean:
            self._decide(out, "mean", mean_alarm, t, mean, th.mean_lower, th.mean_upper)
        self._note(t, raw_stat)
        out.stats = {
            **self._head(),
            "state": self.state,
            "t": t,
            "residual": residual,
            "variance": variance,
            "statistic": stat,
            "lower": th.lower,
            "upper": th.upper,
            "alarm": alarm,
            "mean_statistic": mean,
            "mean_lower": th.mean_lower,
            "mean_upper": th.mean_upper,
            "mean_alarm": mean_alarm,
        }

    def _account(self, out: Output, a: Admitted) -> None:
        c = self.counters
        for reason, n in a.rejected.items():
            self._count("rejected", reason, n)
        for cond, n in a.untested.items():
            self._count("untested", cond, n)
        for flag, n in a.flagged.items():
            self._count("flagged", flag, n)
        c["lost"] += a.lost
        for e in a.events:
            out.health.append(self._health(e["event"], e["t"], e["detail"]))
        for reason, n in a.rejected.items():
            out.health.append(
                self._health(
                    "rejected",
                    float(a.t[-1]) if len(a.t) else None,
                    f"{n} sample(s) of one message refused",
                    reason=reason,
                )
            )

    def _head(self) -> Head:
        return {"loop": self.loop, "daemon": self.daemon}

    def _health(
        self, event: str, t: float | None, detail: str, *, reason: str | None = None
    ) -> HealthMessage:
        return {
            "loop": self.loop,
            "daemon": self.daemon,
            "event": event,
            "reason": reason,
            "t": t,
            "detail": detail,
        }

    def _untested_stats(self, t: Samples, batch: bool) -> StatsMessage:
        th = self.detector.thresholds
        lower, upper, mean_lower, mean_upper = (
            (th.lower, th.upper, th.mean_lower, th.mean_upper)
            if th is not None
            else (None, None, None, None)
        )
        if batch:
            n = len(t)
            none, false = np.full(n, np.nan), np.zeros(n, bool)
            return {
                **self._head(),
                "state": self.state,
                "t": np.asarray(t, float),
                "residual": none,
                "variance": none,
                "statistic": none,
                "mean_statistic": none,
                "alarm": false,
                "mean_alarm": false,
                "lower": lower,
                "upper": upper,
                "mean_lower": mean_lower,
                "mean_upper": mean_upper,
            }
        return {
            **self._head(),
            "state": self.state,
            "t": float(t[0]),
            "residual": None,
            "variance": None,
            "statistic": None,
            "mean_statistic": None,
            "alarm": False,
            "mean_alarm": False,
            "lower": lower,
            "upper": upper,
            "mean_lower": mean_lower,
            "mean_upper": mean_upper,
        }

    def _collect(self, out: Output, a: Admitted, batch: bool) -> None:
        training = self._training_set()
        restarted, overflow = training.collect(a)
        if restarted:
            self.counters["training_restarts"] += 1
        out.stats = self._untested_stats(a.t, batch)
        if training.complete():
            self.state = "fitting"
            if overflow is not None:
                training.hold(overflow)
            out.fit = True

    def _test(self, out: Output, a: Admitted, batch: bool) -> None:
        if self.cusum is not None:
            self._test_cusum(out, a, batch, self.cusum)
            return
        det = self.detector
        th: Thresholds = det.thresholds  # type: ignore[assignment]  # testing, so fitted
        if not batch and a.tested is None:
            r = det.step(a.u[0], a.y[0])
            self.counters["tested"] += 1
            self._decided(out, a.t[0], r, *th.rejects(r[2], r[3]))
            return
        n = len(a.t)
        u, y = (
            a.arrays if a.arrays is not None else (np.asarray(a.u, float), np.asarray(a.y, float))
        )
        res = det.process(u, y, tested=a.tested, resets=a.resets)
        tested = np.ones(n, bool) if a.tested is None else np.array(a.tested)
        stat, mean = res.statistic, res.mean_statistic
        decided = ~np.isnan(stat) if a.tested is None else tested & ~np.isnan(stat)
        self.counters["tested"] += n if a.tested is None else int(tested.sum())
        t = np.asarray(a.t, float)
        decisions: list[Decisions] = [("variance", res.alarm, stat, th.lower, th.upper)]
        if self.spec.alarm.mean:
            decisions.append(("mean", res.mean_alarm, mean, th.mean_lower, th.mean_upper))
        self._decide_array(out, decisions, decided, t)
        if decided[-1] or decided.any():
            last = n - 1 if decided[-1] else int(np.flatnonzero(decided)[-1])
            self._note(float(t[last]), float(stat[last]))
        if not batch and n == 1:
            # one sample in (released by the reorder buffer, say): the scalar form, as always
            out.stats = {
                **self._head(),
                "state": self.state,
                "t": float(t[0]),
                "residual": finite_or_none(float(res.residual[0])),
                "variance": finite_or_none(float(res.variance[0])),
                "statistic": finite_or_none(float(stat[0])),
                "mean_statistic": finite_or_none(float(mean[0])),
                "alarm": bool(res.alarm[0]),
                "mean_alarm": bool(res.mean_alarm[0]),
                "lower": th.lower,
                "upper": th.upper,
                "mean_lower": th.mean_lower,
                "mean_upper": th.mean_upper,
            }
            return
        # a batch's numbers stay arrays (NaN where nothing was decided): wire.encode packs them
        out.stats = {
            **self._head(),
            "state": self.state,
            "t": t,
            "residual": res.residual,
            "variance": res.variance,
            "statistic": stat,
            "mean_statistic": mean,
            "alarm": res.alarm,
            "mean_alarm": res.mean_alarm,
            "lower": th.lower,
            "upper": th.upper,
            "mean_lower": th.mean_lower,
            "mean_upper": th.mean_upper,
        }

    # -- test.method cusum: the four CUSUMs, through the same alarm life cycle ------------------

    def _unsupported(self) -> str | None:
        """Why the cusum loop does not alarm (its training cannot support its ARL0), or None."""
        c = self.cusum
        if c is None or c.monitor is None or c.supported:
            return None
        return f"not alarming: {c.monitor.reason}"

    def _test_cusum(self, out: Output, a: Admitted, batch: bool, det: CusumDetector) -> None:
        """Test admitted samples with the CUSUMs (docs/protocol.md, "Statistics out"): each
        crossing is a rejection of its test, unless the training does not support the ARL0."""
        n = len(a.t)
        if n == 1 and not batch:
            self._test_cusum_one(out, a, det)
            return
        u, y = (
            a.arrays if a.arrays is not None else (np.asarray(a.u, float), np.asarray(a.y, float))
        )
        tested = np.ones(n, bool) if a.tested is None else np.array(a.tested, bool)
        e, var, z, mask, vstat, mstat = det.process(u, y, tested)
        # outside the training's range the variance law extrapolates: held (not tested), or
        # tested and flagged (test.outside_training)
        out_of_range = (mask & OUTSIDE_TRAINING) != 0
        hold = det.monitor is not None and det.monitor.hold_outside
        decided = tested & ~np.isnan(z)
        if hold:
            decided &= ~out_of_range
        outside = int(out_of_range.sum())
        if outside:
            self._count("untested" if hold else "flagged", "outside_training", outside)
        if tested.any():
            self.outside_training = bool(out_of_range[np.flatnonzero(tested)[-1]])
        self.counters["tested"] += int(tested.sum()) - (outside if hold else 0)
        t = np.asarray(a.t, float)
        if not det.supported:
            mask = np.zeros(n, np.int64)
        decisions: list[Decisions] = [
            (test, (mask >> i & 1) != 0, vstat if test.startswith("variance") else mstat, None, 1.0)
            for i, test in enumerate(self.alarms.tests)
        ]
        self._decide_array(out, decisions, decided, t)
        if decided.any():
            last = int(np.flatnonzero(decided)[-1])
            self._note(float(t[last]), float(max(vstat[last], mstat[last])))
        alarm, mean_alarm = (mask & VARIANCE_BITS) != 0, (mask & MEAN_BITS) != 0
        out.stats = {
            **self._head(),
            "state": self.state,
            "t": t,
            "residual": e,
            "variance": var,
            "statistic": vstat,
            "mean_statistic": mstat,
            "alarm": alarm,
            "mean_alarm": mean_alarm,
            "lower": None,
            "upper": 1.0,
            "mean_lower": None,
            "mean_upper": 1.0,
        }

    def _test_cusum_one(self, out: Output, a: Admitted, det: CusumDetector) -> None:
        """:meth:`_test_cusum` for one sample, in scalars: the same numbers, decisions and
        stats (numpy's per-call cost is most of a single sample's otherwise)."""
        tested = True if a.tested is None else bool(a.tested[0])
        r = det.step(float(a.u[0]), float(a.y[0]), tested)
        self._cusum_decided(out, float(a.t[0]), tested, r, det)

    def _cusum_decided(
        self,
        out: Output,
        t: float,
        tested: bool,
        r: tuple[float, float, float, int, float, float],
        det: CusumDetector,
    ) -> None:
        """Decisions, counters and stats of one sample the CUSUMs' kernel gave ``r`` for."""
        e, var, z, mask, vstat, mstat = r
        out_of_range = bool(mask & OUTSIDE_TRAINING)
        hold = det.monitor is not None and det.monitor.hold_outside
        decided = tested and z == z and not (hold and out_of_range)
        if out_of_range:
            self._count("untested" if hold else "flagged", "outside_training", 1)
        if tested:
            self.outside_training = out_of_range
        self.counters["tested"] += int(tested) - int(out_of_range and hold)
        if not det.supported:
            mask = 0
        if decided:
            for i, test in enumerate(self.alarms.tests):
                stat = vstat if test.startswith("variance") else mstat
                self._decide(out, test, bool(mask >> i & 1), t, stat, None, 1.0)
            self._note(t, max(vstat, mstat))
        out.stats = {
            **self._head(),
            "state": self.state,
            "t": t,
            "residual": finite_or_none(e),
            "variance": finite_or_none(var),
            "statistic": finite_or_none(vstat),
            "lower": None,
            "upper": 1.0,
            "alarm": bool(mask & VARIANCE_BITS),
            "mean_statistic": finite_or_none(mstat),
            "mean_lower": None,
            "mean_upper": 1.0,
            "mean_alarm": bool(mask & MEAN_BITS),
        }

    # -- alarms -------------------------------------------------------------------------------

    def _decide(
        self,
        out: Output,
        test: str,
        rejected: bool,
        t: float,
        stat: float | None,
        lower: float | None,
        upper: float | None,
    ) -> None:
        event = self.alarms.observe(test, rejected, t=t, statistic=stat, lower=lower, upper=upper)
        if event is not None:
            self._transition(out, event)

    def _decide_array(
        self, out: Output, decisions: list[Decisions], tested: Flags, t: Floats
    ) -> None:
        """The tests' decisions over a batch: their transitions in time order."""
        for event in self.alarms.observe_many(decisions, tested, t):
            self._transition(out, event)

    def _transition(self, out: Output, event: AlarmTransition) -> None:
        """An alarm changed state: the loop's state follows, and operators hear it unless shelved."""
        out.persist = True
        if event["kind"] == "raised":
            self.counters["alarms_raised"] += 1
        self.state = "alarm" if any(self.alarms.active.values()) else "monitoring"
        shown = self.alarms.annunciate(event)
        if shown is not None:
            out.alarms.append(shown)

    def _note(self, t: float, stat: float) -> None:
        self.last_t = t
        if stat == stat:
            self.last_statistic = stat

    def severity(self) -> float | None:
        """How far the last statistic is outside its band, in band widths (negative inside)."""
        stat, th = self.last_statistic, self.detector.thresholds
        if stat is not None and self.cusum is not None:
            return stat - 1.0  # a CUSUM's statistic is a fraction of its threshold
        if stat is None or th is None:
            return None
        return band_severity(stat, th.lower, th.upper)

    def command(self, name: str, params: Mapping[str, Any]) -> tuple[Output, dict[str, Any]]:
        """``ack``, ``shelve`` (``minutes``, at most 24 h; ``test``), ``unshelve`` or ``retrain``.

        Returns what to publish and the reply; raises ValueError with a reason for the caller.
        """
        with self.lock:
            if name == "retrain":
                return self.retrain(), {"result": "ok", "state": self.state}
            known = self.alarms.tests
            tests = [params["test"]] if params.get("test") else list(known)
            for test in tests:
                if test not in known:
                    raise ValueError(f"unknown test {test!r}: use one of {', '.join(known)}")
            out = Output(persist=True)
            if name == "ack":
                acked = self.alarms.acknowledge(tests)
                out.events.append(
                    {**self._head(), "event": "acknowledged", "reason": ",".join(acked) or None}
                )
                return out, {"result": "ok", "acknowledged": acked}
            if name == "shelve":
                try:
                    minutes = float(params.get("minutes", "60"))
                except ValueError:
                    raise ValueError(f"minutes={params.get('minutes')!r} is not a number") from None
                until = self.alarms.shelve(tests, minutes)
                out.events.append(
                    {
                        **self._head(),
                        "event": "shelved",
                        "reason": f"{','.join(tests)} until {until:.0f}",
                    }
                )
                return out, {"result": "ok", "shelved": tests, "until": until}
            if name == "unshelve":
                for t in tests:
                    self._unshelve(out, t)
                out.events.append({**self._head(), "event": "unshelved", "reason": ",".join(tests)})
                return out, {"result": "ok", "unshelved": tests}
            raise ValueError(f"unknown command {name!r}")

    def _unshelve(self, out: Output, test: str) -> None:
        """After shelving: annunciate the alarm's current state if operators have not seen it."""
        th = self.detector.thresholds
        event = self.alarms.unshelve(
            test,
            t=self.last_t,
            statistic=self.last_statistic,
            lower=th.lower if th is not None else None,
            upper=th.upper if th is not None else None,
        )
        if event is not None:
            out.alarms.append(event)
            out.persist = True

    def tick(self) -> Output:
        """Timers: the loop goes stale when no sample came within ``quality.stale`` seconds, and
        shelving ends when its time is up."""
        with self.lock:
            out = Output()
            # the sample path keeps no clock: the timer notes when the sample count last moved
            now, seen = (
                self.mono(),
                self.counters["samples"] + sum(self.counters["rejected"].values()),
            )
            if seen != self._seen:
                self._seen, self._arrival = seen, now
            elif not self.stale and now - self._arrival > self.spec.quality.stale:
                self._go_stale(out, f"no sample for {self.spec.quality.stale:g} s")
            for test in self.alarms.expired():
                out.events.append(
                    {**self._head(), "event": "unshelved", "reason": f"{test}: time is up"}
                )
                self._unshelve(out, test)
                out.persist = True
            return out

    def missed(self, n: int) -> Output:
        """The transport says ``n`` messages never came and its recovery could not fill them.

        Counted only for a stream without ``seq``: where the messages carry it, the gate counts
        the jump itself, in samples (a message may be a batch), once."""
        with self.lock:
            if self.gate.last_seq is not None:
                return Output()
            self.counters["lost"] += n
            out = Output()
            detail = f"{n} messages missed that the publisher's cache could not fill"
            out.health.append(self._health("sample_loss", self.last_t, detail))
            return out

    def publisher_gone(self) -> Output:
        """The publisher's liveliness token went away: stale now, not after the timer."""
        with self.lock:
            out = Output()
            if not self.stale:
                self._go_stale(out, "the publisher's liveliness token is gone")
            return out

    def _go_stale(self, out: Output, detail: str) -> None:
        # an active alarm stays active: missing data is no evidence that the process recovered
        self.stale = True
        out.health.append(self._health("stale", self.last_t, detail))
        if self.gate.heap:
            flushed = self.gate.flush()
            self._account(out, flushed)
            if flushed.t and self.state in ("monitoring", "alarm"):
                self._test(out, flushed, True)
        # No warm-up is forced here: if samples resume after a hole in time, the gate's gap rule
        # sees it; samples merely late (a publisher's token can vanish while its last messages
        # are still queued here) are whole and are tested as they are.

    # -- training -----------------------------------------------------------------------------

    def train(self) -> Detector | CusumDetector | str:
        """Fit a detector on the collected data, without the lock (slow: call it off the sample
        path). Returns the detector, or the reason it could not be fitted."""
        with self.lock:
            c = self._commissioning or Commissioning(need=self.spec.training.samples)
            t, u, y = c.arrays()
            earlier = c.earlier
        return train(self.spec, t, u, y, earlier)

    def commission(self, trained: Detector | CusumDetector | str) -> Output:
        """Install what :meth:`train` returned and test the samples that arrived meanwhile.

        The backlog gives one stats message per message received, as live samples do.
        """
        with self.lock:
            if self.state != "fitting":  # retrained or replaced meanwhile
                return Output()
            out = Output(persist=True)
            c = self._training_set()
            if isinstance(trained, CusumDetector) and not trained.supported:
                held = c.extend(self.spec.training, trained)
                if held is not None:
                    # more of the loop's operation may identify it: train on before settling
                    why = trained.monitor.reason if trained.monitor is not None else ""
                    self.state = "training"
                    self.reason = f"training extended to {c.need} samples: {why}"
                    out.events.append(
                        {**self._head(), "event": "training_extended", "reason": self.reason}
                    )
                    self._replay(out, held)
                    return out
            backlog, self._commissioning = c.pending, None
            if isinstance(trained, str):
                self.state, self.reason = "failed", trained
                out.events.append({**self._head(), "event": "training_failed", "reason": trained})
                return out
            if isinstance(trained, CusumDetector):
                self.cusum, self.state = trained, "monitoring"
                self.reason = self._unsupported()
            else:
                self.detector, self.state, self.reason = trained, "monitoring", None
            self._baseline_changed()
            if self.spec.quality.gap is None and trained.training.get("period", 0) > 0:
                self.gate.gap = 5.0 * trained.training["period"]
            self.gate.warmup = self._warmup()
            out.events.append({**self._head(), "event": "trained", "reason": self.reason})
            self._replay(out, backlog)
            return out

    def _replay(self, out: Output, held: list[SampleBlock | Admitted]) -> None:
        """Take in what arrived during a fit, in order: tested, or collected where the training
        extends (held again if that fills the record once more)."""
        for item in held:
            if self.state == "fitting":
                self._training_set().hold(item)
                continue
            step = Output()
            if isinstance(item, Admitted):
                admitted, batch = item, True
            else:
                admitted = self.gate.admit(
                    item.t, item.u, item.y, item.seq, item.mode, item.quality
                )
                batch = item.batch
                self._account(step, admitted)
                self._assess_later(admitted, item.mode, item.r)
            if len(admitted.t):
                if self.state == "training":
                    self._collect(step, admitted, batch)
                else:
                    self._test(step, admitted, batch)
                if step.stats is not None:  # _collect and _test always set them
                    out.backlog.append(step.stats)
            out.alarms.extend(step.alarms)
            out.health.extend(step.health)
            out.fit = out.fit or step.fit

    def retrain(self) -> Output:
        """Drop the baseline and commission again from live data; active alarms are cleared."""
        with self.lock:
            out = Output(persist=True)
            self._clear_all(out)
            self.detector = Detector(self.spec)
            if self.cusum is not None:
                self.cusum = CusumDetector(self.spec)
            self.state, self.reason = "training", None
            self._baseline_changed()
            self._commissioning = Commissioning(need=self.spec.training.samples)
            out.events.append({**self._head(), "event": "retraining", "reason": None})
            return out

    def _clear_all(self, out: Output) -> None:
        # a loop that is recommissioned or removed is no longer monitored: say so rather than
        # leave an alarm standing that nothing will ever clear
        shown = self.alarms.clear_all(t=self.last_t)
        if shown or self.state == "alarm":
            out.persist = True
            self.state = "monitoring" if self.state == "alarm" else self.state
        out.alarms.extend(shown)

    def close(self) -> Output:
        """The loop is being unregistered: clear what is active."""
        with self.lock:
            out = Output()
            self._clear_all(out)
            return out

    # -- status -------------------------------------------------------------------------------

    # -- assessments (docs/assessments.md): the snapshot and the result under the lock, the
    #    computation between them off the sample path ------------------------------------------

    def _assess_later(
        self, admitted: Admitted, mode: Sequence[str] | None, r: Samples | None = None
    ) -> None:
        """Copy admitted samples, and their set points when the message has them, into the
        assessments' horizon."""
        if self.assessor is not None and len(admitted.t):
            # the modes and set points line up with the admitted samples unless the gate
            # refused some
            n = len(admitted.t)
            manual = [m == "manual" for m in mode] if mode is not None and len(mode) == n else None
            self.assessor.extend(
                admitted.t,
                admitted.u,
                admitted.y,
                manual,
                r if r is not None and len(r) == n else None,
            )

    def assessment_due(self) -> Snapshot | None:
        """A copy of the assessments' horizon when a refresh is due, else None (the single
        samples waiting for the ring go into it: this check, once a second, keeps that list
        short)."""
        with self.lock:
            a = self.assessor
            if a is None or self.closed:
                return None
            a.flush()
            return a.snapshot() if a.due else None

    def assessed(self, result: dict[str, Any] | None) -> Output:
        """Keep the assessments computed from a snapshot; the changed verdicts are loop events."""
        with self.lock:
            out = Output()
            if self.assessor is not None and not self.closed:
                out.events = [
                    {**self._head(), "event": e["event"], "reason": e["reason"]}
                    for e in self.assessor.apply(result)
                ]
            return out

    def status(self) -> LoopStatusMessage:
        with self.lock:
            alarm_detail = self.alarms.detail()
            quality = {**self.gate.flags, "stale": self.stale, "gap_tolerance": self.gate.gap}
            if self.cusum is not None:
                quality["outside_training"] = self.outside_training
            return {
                "loop": self.loop,
                "daemon": self.daemon,
                "state": self.state,
                "reason": self.reason,
                "t": self.last_t,
                "statistic": self.last_statistic,
                "severity": self.severity(),
                "params": self.detector.params() if self.cusum is None else self.cusum.params(),
                "alarms": self.alarms.active,
                "alarm_detail": alarm_detail,
                "quality": quality,
                "assessments": self.assessor.status() if self.assessor is not None else None,
                "counters": {
                    **{
                        k: (dict(v) if isinstance(v, Mapping) else v)
                        for k, v in self.counters.items()
                    },
                    "training_collected": len(self._commissioning.t)
                    if self._commissioning is not None
                    else 0,
                    "training_needed": self._commissioning.need
                    if self._commissioning is not None
                    else self.spec.training.samples,
                    "alarm_events": self.alarms.events,
                },
            }


def _retired(
    loop: str, daemon: str, saved: Mapping[str, Any], wall: Callable[[], float]
) -> tuple[tuple[AlarmMessage, ...], int]:
    """The outbox and the event count of a saved state whose spec is no longer the loop's:
    its unpublished events, then a ``cleared`` for each alarm it left active (the tests it
    had: a change of ``test.method`` changes them)."""
    alarm = saved.get("alarm") or {}
    tests = tuple(alarm.get("active") or ()) or TESTS
    old = Annunciator(
        loop,
        daemon,
        state=alarm,
        lifecycle=saved.get("lifecycle"),
        outbox=saved.get("outbox", ()),
        wall=wall,
        tests=tests,
    )
    old.clear_all(t=(saved.get("last") or {}).get("t"))
    return old.outbox, old.events


def _assessor(spec: LoopSpec) -> Assessor | None:
    """The loop's online assessments, with the model's dead time and the actuator's limits."""
    if not spec.assess.enabled:
        return None
    q = spec.quality
    limits = (q.u_min, q.u_max) if q.u_min is not None and q.u_max is not None else None
    nk = spec.model.nk  # 'auto' before the fit: the dead time is not known
    return Assessor(
        spec.assess, dead_time=nk if isinstance(nk, int) and nk else None, u_limits=limits
    )
