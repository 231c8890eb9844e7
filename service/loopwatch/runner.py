"""One monitored loop: commissioning, testing and alarms, with no I/O.

A :class:`LoopRunner` takes decoded sample blocks and returns what is to be published. The
daemon owns the I/O (Zenoh, files, threads); the runner owns the rules:

* ``training``: good samples are collected until ``training.samples`` have arrived, then the
  runner asks for a fit (``Output.fit``), which the daemon runs off the sample path.
* ``fitting``: samples that arrive meanwhile are kept and tested as soon as the fit is done,
  so commissioning loses none.
* ``monitoring`` and ``alarm``: every automatic sample is tested.
* ``failed``: the fit failed; the reason is in the status until a retrain is requested.

Training needs contiguous data (the model's lags span samples), so a ``manual`` sample during
training restarts the collection. In monitoring, manual samples keep the model's history
going but are not tested, and the window restarts when the loop returns to automatic, so that
no manual-mode residual is ever part of a decision.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from .alarms import AlarmTracker
from .detector import Detector
from .spec import LoopSpec
from .wire import SampleBlock, finite_or_none

STATE_VERSION = 1


@dataclass
class Output:
    """What one call asks the daemon to publish or do."""

    stats: dict | None = None
    backlog: list = field(default_factory=list)  # stats of samples held back while fitting
    alarms: list = field(default_factory=list)
    events: list = field(default_factory=list)
    fit: bool = False       # training data are complete: run fit() off the sample path
    persist: bool = False   # something durable changed (baseline, alarm state): save now


def _nones(n: int) -> list:
    return [None] * n


class LoopRunner:
    """The detector, alarm state and counters of one loop. Thread-safe: every public method
    takes the runner's lock, so the sample path, queries and fits may come from any thread."""

    def __init__(self, spec: LoopSpec, daemon: str, saved: dict | None = None):
        self.spec = spec
        self.loop = spec.id
        self.daemon = daemon
        self.lock = threading.RLock()
        self.detector = Detector(spec)
        self.state = "training"
        self.reason: str | None = None
        self.counters = {"samples": 0, "tested": 0, "manual": 0, "training_restarts": 0,
                         "alarms_raised": 0, "rejected": {}}
        self.last = {"t": None, "statistic": None, "severity": None}
        self._train: tuple[list, list, list] = ([], [], [])
        self._pending: list[SampleBlock] = []
        self._manual = False
        events = 0
        alarm_state = None
        if saved is not None:
            events = int(saved.get("alarm", {}).get("events", 0))
            if saved.get("spec") == spec.model_dump(mode="json") and saved.get("version") == STATE_VERSION:
                self._restore(saved)
                alarm_state = saved.get("alarm")
        self.alarms = AlarmTracker(self.loop, on_delay=spec.alarm.on_delay,
                                   off_delay=spec.alarm.off_delay or spec.test.window,
                                   state=alarm_state or {"events": events})
        self._template = {"loop": self.loop, "daemon": daemon}

    # -- persistence --------------------------------------------------------------------------

    def _restore(self, saved: dict) -> None:
        det = saved.get("detector")
        if det and "kernel" in det:
            self.detector = Detector.from_state(det)
            self.state = saved.get("state") if saved.get("state") in ("monitoring", "alarm") else "monitoring"
        elif saved.get("state") == "failed":
            self.state, self.reason = "failed", saved.get("reason")
        else:
            training = saved.get("training") or {}
            self._train = (list(training.get("t", [])), list(training.get("u", [])), list(training.get("y", [])))
            if len(self._train[0]) >= self.spec.training.samples:
                self.state = "fitting"   # stopped before the fit was in: the daemon fits at once
        self.counters.update({k: v for k, v in saved.get("counters", {}).items() if k in self.counters})
        self.last.update(saved.get("last", {}))

    def to_state(self) -> dict:
        with self.lock:
            state = {"version": STATE_VERSION, "spec": self.spec.model_dump(mode="json"),
                     "state": self.state, "reason": self.reason, "alarm": self.alarms.to_state(),
                     "counters": {**self.counters, "rejected": dict(self.counters["rejected"])},
                     "last": dict(self.last),
                     "detector": self.detector.to_state() if self.detector.fitted else None}
            if self.state in ("training", "fitting"):
                state["training"] = {"t": list(self._train[0]), "u": list(self._train[1]),
                                     "y": list(self._train[2])}
            return state

    # -- samples ------------------------------------------------------------------------------

    def reject(self, reason: str) -> None:
        """Count a message that was refused before it reached the runner."""
        with self.lock:
            rejected = self.counters["rejected"]
            rejected[reason] = rejected.get(reason, 0) + 1

    def feed(self, block: SampleBlock) -> Output:
        """Account one decoded message; returns the stats and any alarm events to publish."""
        with self.lock:
            n = len(block.t)
            self.counters["samples"] += n
            self.last["t"] = block.t[-1]
            if self.state in ("monitoring", "alarm"):
                return self._test(block)
            if self.state == "training":
                return self._collect(block)
            if self.state == "fitting":
                # held back and tested once the fit is in: its stats come then
                self._pending.append(block)
                return Output()
            return Output(stats=self._untested(block))

    def _untested(self, block: SampleBlock) -> dict:
        n = len(block.t)
        if block.batch:
            none, false = _nones(n), [False] * n
            numbers = {"residual": none, "variance": none, "statistic": none, "mean_statistic": none,
                       "alarm": false, "mean_alarm": false, "t": block.t}
        else:
            numbers = {"residual": None, "variance": None, "statistic": None, "mean_statistic": None,
                       "alarm": False, "mean_alarm": False, "t": block.t[0]}
        return {**self._template, "state": self.state, **numbers, "lower": None, "upper": None,
                "mean_lower": None, "mean_upper": None}

    def _collect(self, block: SampleBlock) -> Output:
        t, u, y = self._train
        need = self.spec.training.samples
        modes = block.mode or ()
        if "manual" in modes:
            # keep only what follows the last manual sample: training needs contiguous data
            last = len(modes) - 1 - modes[::-1].index("manual")
            t.clear(), u.clear(), y.clear()
            self.counters["training_restarts"] += 1
            self.counters["manual"] += sum(1 for m in modes if m == "manual")
            start = last + 1
        else:
            start = 0
        take = min(len(block.t) - start, need - len(t))
        t.extend(block.t[start:start + take])
        u.extend(block.u[start:start + take])
        y.extend(block.y[start:start + take])
        out = Output(stats=self._untested(block))
        if len(t) >= need:
            self.state = "fitting"
            rest = start + take
            if rest < len(block.t):
                # what overflows the training set is tested once the fit is done
                self._pending.append(SampleBlock(block.t[rest:], block.u[rest:], block.y[rest:], None,
                                                 None if block.mode is None else block.mode[rest:], block.batch))
            out.fit = True
        return out

    def _test(self, block: SampleBlock) -> Output:
        if block.batch:
            return self._test_batch(block)
        det, th, out = self.detector, self.detector.thresholds, Output()
        t = block.t[0]
        if block.mode is not None and block.mode[0] == "manual":
            det.update(block.u[0], block.y[0])   # the model's history goes on; nothing is tested
            self._manual = True
            self.counters["manual"] += 1
            return Output(stats={**self._untested(block), "lower": th.lower, "upper": th.upper,
                                 "mean_lower": th.mean_lower, "mean_upper": th.mean_upper})
        if self._manual:
            det.reset_window()
            self._manual = False
        # the hot path: one automatic sample
        r = det.update(block.u[0], block.y[0])
        stat, mean = finite_or_none(r.statistic), finite_or_none(r.mean_statistic)
        alarm, mean_alarm = r.alarm, r.mean_alarm
        self.counters["tested"] += 1
        self._decide(out, "variance", alarm, t, stat, th.lower, th.upper)
        if self.spec.alarm.mean:
            self._decide(out, "mean", mean_alarm, t, mean, th.mean_lower, th.mean_upper)
        self._note(t, r.statistic)
        out.stats = {**self._template, "state": self.state, "t": t, "residual": r.residual,
                     "variance": r.variance, "statistic": stat, "lower": th.lower, "upper": th.upper,
                     "alarm": alarm, "mean_statistic": mean, "mean_lower": th.mean_lower,
                     "mean_upper": th.mean_upper, "mean_alarm": mean_alarm}
        return out

    def _test_batch(self, block: SampleBlock) -> Output:
        det, th, out = self.detector, self.detector.thresholds, Output()
        n = len(block.t)
        u, y = np.asarray(block.u), np.asarray(block.y)
        manual = np.zeros(n, bool) if block.mode is None else np.array([m == "manual" for m in block.mode])
        fields = ("residual", "variance", "statistic", "mean_statistic", "alarm", "mean_alarm")
        parts: dict[str, list] = {f: [] for f in fields}
        # one process() per run of equal mode: manual runs only advance the model's history, and
        # the window restarts after each, so no manual residual is ever part of a decision
        edges = np.flatnonzero(np.diff(manual)) + 1
        for a, b in zip(np.r_[0, edges], np.r_[edges, n]):
            if manual[a]:
                det.process(u[a:b], y[a:b])
                self._manual = True
                nan, false = np.full(b - a, np.nan), np.zeros(b - a, bool)
                for f in fields:
                    parts[f].append(false if "alarm" in f else nan)
                continue
            if self._manual:
                det.reset_window()
                self._manual = False
            res = det.process(u[a:b], y[a:b])
            for f in fields:
                parts[f].append(getattr(res, f))
        cat = {f: np.concatenate(parts[f]) for f in fields}
        stat, mean = cat["statistic"], cat["mean_statistic"]
        tested = ~manual & ~np.isnan(stat)
        self.counters["tested"] += int(n - manual.sum())
        self.counters["manual"] += int(manual.sum())
        t = block.t
        self._decide_array(out, "variance", cat["alarm"], tested, t, stat, th.lower, th.upper)
        if self.spec.alarm.mean:
            self._decide_array(out, "mean", cat["mean_alarm"], tested, t, mean, th.mean_lower, th.mean_upper)
        self._note(t[-1], float(stat[-1]))
        stat_l, mean_l = stat.tolist(), mean.tolist()
        resid, var = cat["residual"].tolist(), cat["variance"].tolist()
        if np.isnan(stat).any():
            stat_l = [None if v != v else v for v in stat_l]
            mean_l = [None if v != v else v for v in mean_l]
            resid = [None if v != v else v for v in resid]
            var = [None if v != v else v for v in var]
        out.stats = {**self._template, "state": self.state, "t": t, "residual": resid, "variance": var,
                     "statistic": stat_l, "lower": th.lower, "upper": th.upper,
                     "alarm": cat["alarm"].tolist(), "mean_statistic": mean_l,
                     "mean_lower": th.mean_lower, "mean_upper": th.mean_upper,
                     "mean_alarm": cat["mean_alarm"].tolist()}
        return out

    def _decide(self, out: Output, test: str, rejected: bool, t, stat, lower, upper) -> None:
        event = self.alarms.observe(test, rejected, t=t, statistic=stat, lower=lower, upper=upper)
        if event is not None:
            self._emit(out, event)

    def _decide_array(self, out, test, decisions, tested, t, stat, lower, upper) -> None:
        for event in self.alarms.observe_many(test, decisions, tested, t, stat, lower=lower, upper=upper):
            self._emit(out, event)

    def _emit(self, out: Output, event: dict) -> None:
        event["daemon"] = self.daemon
        out.alarms.append(event)
        out.persist = True
        if event["kind"] == "raised":
            self.counters["alarms_raised"] += 1
        self.state = "alarm" if any(self.alarms.active.values()) else "monitoring"

    def _note(self, t, stat: float) -> None:
        th = self.detector.thresholds
        self.last["t"] = t
        if stat == stat:
            width = th.upper - th.lower
            self.last["statistic"] = stat
            self.last["severity"] = ((stat - th.upper) if stat > th.upper else
                                     (th.lower - stat) if stat < th.lower else
                                     -min(stat - th.lower, th.upper - stat)) / width

    # -- training -----------------------------------------------------------------------------

    def train(self) -> Detector | str:
        """Fit a detector on the collected data, without the lock (slow: call it off the sample
        path). Returns the detector, or the reason it could not be fitted."""
        with self.lock:
            u, y = np.array(self._train[1]), np.array(self._train[2])
        det = Detector(self.spec)
        try:
            return det.fit(u, y)
        except Exception as exc:  # any failure becomes the loop's reason, never a dead thread
            return f"{type(exc).__name__}: {exc}"

    def commission(self, trained: Detector | str) -> Output:
        """Install what :meth:`train` returned and test the samples that arrived meanwhile.

        The backlog gives one stats message per message received, as live samples do.
        """
        with self.lock:
            if self.state != "fitting":  # retrained or replaced meanwhile
                return Output()
            out = Output(persist=True)
            self._train = ([], [], [])
            if isinstance(trained, str):
                self.state, self.reason = "failed", trained
                self._pending.clear()
                out.events.append({**self._template, "event": "training_failed", "reason": trained})
                return out
            self.detector, self.state, self.reason = trained, "monitoring", None
            out.events.append({**self._template, "event": "trained", "reason": None})
            backlog, self._pending = self._pending, []
            for block in backlog:
                tested = self._test(block)
                out.backlog.append(tested.stats)
                out.alarms.extend(tested.alarms)
            return out

    def retrain(self) -> Output:
        """Drop the baseline and commission again from live data; active alarms are cleared."""
        with self.lock:
            out = Output(persist=True)
            self._clear_all(out)
            self.detector = Detector(self.spec)
            self.state, self.reason = "training", None
            self._train, self._pending, self._manual = ([], [], []), [], False
            out.events.append({**self._template, "event": "retraining", "reason": None})
            return out

    def _clear_all(self, out: Output) -> None:
        # a loop that is recommissioned or removed is no longer monitored: say so rather than
        # leave an alarm standing that nothing will ever clear
        for test in self.alarms.active:
            event = self.alarms.clear(test, t=self.last["t"])
            if event is not None:
                self._emit(out, event)

    def close(self) -> Output:
        """The loop is being unregistered: clear what is active."""
        with self.lock:
            out = Output()
            self._clear_all(out)
            return out

    # -- status -------------------------------------------------------------------------------

    def status(self) -> dict:
        with self.lock:
            params = self.detector.params()
            return {**self._template, "state": self.state, "reason": self.reason,
                    "t": self.last["t"], "statistic": self.last["statistic"],
                    "severity": self.last["severity"], "params": params,
                    "alarms": self.alarms.active,
                    "counters": {**self.counters, "rejected": dict(self.counters["rejected"]),
                                 "training_collected": len(self._train[0]),
                                 "training_needed": self.spec.training.samples,
                                 "alarm_events": self.alarms.events}}
