"""One loop's online assessments, without I/O: a rolling horizon of samples, refreshed every
``assess.every`` samples, and the verdict changes announced as events.

The daemon keeps an :class:`Assessor` per loop and feeds it every admitted sample
(:meth:`Assessor.add`, :meth:`Assessor.extend`: a copy into a ring, no computation). When
:attr:`Assessor.due`, it takes a :meth:`Assessor.snapshot` (a copy of the horizon) and computes
:func:`compute` off the sample path, then hands the result back to :meth:`Assessor.apply`,
which keeps it for the status map and returns the events of the verdicts that changed:
``oscillating``, ``oscillation_ended``, ``stiction_suspected``, ``stiction_cleared``.

>>> from loopwatch.spec import AssessSpec
>>> a = Assessor(AssessSpec(horizon=600, every=600), dead_time=2)
>>> k = np.arange(600)
>>> y = np.sin(2 * np.pi * k / 50.0) + 0.05 * np.random.default_rng(0).standard_normal(600)
>>> a.extend(k * 1.0, -y, y, np.zeros(600))
>>> a.due
True
>>> [e["event"] for e in a.apply(compute(a.snapshot()))]
['oscillating']
>>> a.status()["oscillating"], round(a.status()["period_s"])
(True, 50)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from loopwatch.assess import assess, score
from loopwatch.spec import AssessSpec


@dataclass(frozen=True)
class Snapshot:
    """A copy of the horizon, and what the assessments need besides."""

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    r: np.ndarray | None
    manual: np.ndarray
    dead_time: int | None
    u_limits: tuple[float, float] | None


def compute(snap: Snapshot) -> dict | None:
    """The assessments of a snapshot (pure; the slow part, to run off the sample path).

    ``None`` when the horizon's sample time cannot be told (fewer than two samples).
    """
    if len(snap.t) < 2:
        return None
    sample_time = float(np.median(np.diff(snap.t)))
    if not sample_time > 0:
        return None
    out = assess(snap.u, snap.y, snap.r, snap.manual, sample_time=sample_time,
                 dead_time=snap.dead_time, u_limits=snap.u_limits)
    out["t"] = float(snap.t[-1])
    return out


class Assessor:
    """The rolling horizon and latest assessments of one loop."""

    def __init__(self, section: AssessSpec, *, dead_time: int | None = None,
                 u_limits: tuple[float, float] | None = None) -> None:
        self.section = section
        self.dead_time = section.dead_time if section.dead_time is not None else dead_time
        self.u_limits = u_limits
        n = section.horizon
        self._t, self._u, self._y, self._r = (np.zeros(n) for _ in range(4))
        self._manual = np.zeros(n, bool)
        self._count = 0          # samples ever added
        self._since = 0          # samples added since the last snapshot
        self._latest: dict | None = None
        self._verdicts = {"oscillating": False, "stiction": False}

    # -- the sample path: copies only ------------------------------------------------------

    def add(self, t: float, u: float, y: float, r: float | None = None,
            manual: bool = False) -> None:
        """One sample into the ring."""
        i = self._count % self.section.horizon
        self._t[i], self._u[i], self._y[i] = t, u, y
        self._r[i] = np.nan if r is None else r
        self._manual[i] = manual
        self._count += 1
        self._since += 1

    def extend(self, t, u, y, r=None, manual=None) -> None:
        """A block of samples into the ring (arrays of one length; ``r`` may hold NaN)."""
        t = np.asarray(t, float)
        n, size = len(t), self.section.horizon
        if n == 0:
            return
        keep = slice(max(0, n - size), n)
        cols = (t, np.asarray(u, float), np.asarray(y, float),
                np.full(n, np.nan) if r is None else np.asarray(r, float),
                np.zeros(n, bool) if manual is None else np.asarray(manual, bool))
        idx = (self._count + np.arange(n)[keep]) % size
        for ring, col in zip((self._t, self._u, self._y, self._r, self._manual), cols):
            ring[idx] = col[keep]
        self._count += n
        self._since += n

    @property
    def due(self) -> bool:
        """Whether a refresh is due: enabled, ``every`` new samples, and a full horizon."""
        return (self.section.enabled and self._since >= self.section.every
                and self._count >= self.section.horizon)

    def snapshot(self) -> Snapshot:
        """A copy of the horizon in time order; restarts the count to the next refresh."""
        size = self.section.horizon
        n = min(self._count, size)
        order = (np.arange(self._count - n, self._count)) % size
        r = self._r[order]
        self._since = 0
        return Snapshot(self._t[order], self._u[order], self._y[order],
                        None if np.isnan(r).any() else r, self._manual[order].copy(),
                        self.dead_time, self.u_limits)

    # -- the result ----------------------------------------------------------------------------

    def apply(self, result: dict | None) -> list[dict]:
        """Keep ``result`` (of :func:`compute`) and return the events of the changed verdicts.

        An assessment that came out ``null`` keeps the previous verdict: no data, no news.
        """
        if result is None:
            return []
        self._latest = result
        events = []
        osc, st = result["oscillation"], result["stiction"]
        if osc is not None and osc["detected"] != self._verdicts["oscillating"]:
            self._verdicts["oscillating"] = osc["detected"]
            if osc["detected"]:
                events.append(_event("oscillating", result["t"],
                                     f"period {osc['period_s']:.4g} s, amplitude "
                                     f"{osc['amplitude']:.4g}, regularity {osc['regularity']:.3g}"))
            else:
                events.append(_event("oscillation_ended", result["t"], "no regular oscillation"))
        if st is not None and st["detected"] != self._verdicts["stiction"]:
            self._verdicts["stiction"] = st["detected"]
            said = [m for m, v in st["methods"].items() if v["verdict"]]
            if st["detected"]:
                events.append(_event("stiction_suspected", result["t"],
                                     f"index {st['index']}, confidence {st['confidence']} "
                                     f"({', '.join(said)})"))
            else:
                events.append(_event("stiction_cleared", result["t"],
                                     f"index {st['index']}, confidence {st['confidence']}"))
        return events

    def status(self) -> dict | None:
        """The status map's ``assessments`` field: the latest verdicts and figures, or ``None``."""
        a = self._latest
        if a is None:
            return None
        osc, st = a["oscillation"], a["stiction"]
        return {
            "t": a["t"], "samples": a["samples"],
            "service_factor": a["service_factor"], "saturation": a["saturation"],
            "oscillating": self._verdicts["oscillating"],
            "period_s": osc["period_s"] if osc else None,
            "amplitude": osc["amplitude"] if osc else None,
            "regularity": osc["regularity"] if osc else None,
            "stiction": self._verdicts["stiction"],
            "stiction_index": st["index"] if st else None,
            "stiction_confidence": st["confidence"] if st else None,
            "harris_index": a["harris_index"],
        }

    def score(self) -> float:
        """The assessments' share of the bad-actor score (:func:`loopwatch.assess.score`)."""
        return 0.0 if self._latest is None else score(self._latest)


def _event(name: str, t: float, reason: str) -> dict:
    return {"event": name, "t": t, "reason": reason}
