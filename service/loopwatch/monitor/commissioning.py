"""Commissioning: the training data of a loop, collected from live samples, and its fit.

Training needs contiguous data (the model's lags span samples), so a sample that may not be
tested (manual, saturated, frozen, after a gap) restarts the collection, unless an extended
record is already longer than the one last fitted (:meth:`Commissioning.collect`). Once the
training set is complete the loop is fitted off the sample path (:func:`train`); what arrives
meanwhile is kept (:meth:`Commissioning.hold`) and tested as soon as the fit is in, so
commissioning loses no sample. A ``cusum`` fit that its record cannot support sends the loop
back to collecting, for a record twice as long (:meth:`Commissioning.extend`, up to
``training.max_samples``).

>>> from loopwatch.monitor.quality import Admitted
>>> c = Commissioning(need=2)
>>> c.collect(Admitted([1.0, 2.0, 3.0], [0.1, 0.2, 0.3], [1.0, 1.1, 1.2], [True, False, True], []))
(True, None)
>>> list(c.t), c.complete()
([3.0], False)
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from loopwatch.core.cusum_detector import CusumDetector
from loopwatch.core.detector import Detector
from loopwatch.core.excitation import Gain
from loopwatch.monitor.quality import Admitted
from loopwatch.spec import LoopSpec
from loopwatch.spec.loop import TrainingSpec
from loopwatch.wire import SampleBlock


class Commissioning:
    """The training set being collected for one loop, and the messages held while it is fitted
    (a runner has one only while it is commissioned: slots, and none at all afterwards).

    ``need`` is how many samples the set is to have; the samples are kept as C doubles, since an
    extended record of a plant's loops is large. ``earlier``: the gain of the last fit, where
    the record is extended (the next fit's must agree with it).
    """

    __slots__ = ("t", "u", "y", "need", "earlier", "fitted", "cut", "pending")

    def __init__(
        self, saved: Mapping[str, Any] | None = None, *, need: int, most: int | None = None
    ):
        saved = saved or {}
        self.t, self.u, self.y = (_doubles(saved.get(k, ())) for k in ("t", "u", "y"))
        # a saved target within the entry's bounds (they may have changed since)
        saved_need = int(saved.get("need", need))
        self.need: int = max(need, saved_need if most is None else min(saved_need, most))
        earlier = saved.get("earlier")
        self.earlier = None if earlier is None else Gain.from_dict(earlier)
        #: the length of the record last fitted and refused (0: none yet); a state saved before
        #: it was kept, but extended (it has the refused fit's gain), was refused at half its
        #: target or more
        self.fitted: int = int(saved.get("fitted", saved_need // 2 if earlier is not None else 0))
        #: whether the record ended at an untestable sample (fitted as it is, then started anew)
        self.cut: bool = bool(saved.get("cut", False))
        self.pending: list[SampleBlock | Admitted] = []  # in order of arrival

    def complete(self) -> bool:
        return len(self.t) >= self.need

    def collect(self, a: Admitted) -> tuple[bool, Admitted | None]:
        """Add the admitted samples; returns whether the collection restarted (an untestable
        sample came) and what overflows the training set once it is complete.

        An untestable sample ends the record: it starts again after it, unless the record is
        an extension already longer than the one last fitted, which is then fitted as it is
        (:attr:`cut`): hours of a long record are not lost to an operator's minute in manual."""
        tested = a.tested
        first = len(a.t) if tested is None or all(tested) else tested.index(False)
        start, restarted = 0, False
        if first < len(a.t) and len(self.t) + first < self.need:
            if self.fitted and len(self.t) + first > self.fitted:
                self._take(a, 0, first)
                self.need, self.cut = len(self.t), True
                return False, _after(a, first)
            assert tested is not None
            # keep only what follows the last untestable sample: training needs contiguous data
            start = len(tested) - tested[::-1].index(False)
            for series in (self.t, self.u, self.y):
                del series[:]
            restarted = True
        rest = self._take(a, start, min(len(a.t) - start, self.need - len(self.t)))
        if not self.complete() or rest >= len(a.t):
            return restarted, None
        # what overflows the training set is tested once the fit is done; the gate passed it
        return restarted, _after(a, rest)

    def _take(self, a: Admitted, start: int, n: int) -> int:
        """Append ``n`` of ``a``'s samples from ``start``; returns the index after them."""
        for into, values in ((self.t, a.t), (self.u, a.u), (self.y, a.y)):
            part = values[start : start + n]
            into.extend(part.tolist() if type(part) is np.ndarray else part)
        return start + n

    def hold(self, item: SampleBlock | Admitted) -> None:
        """Keep what arrives while the fit runs, to test it once the fit is in."""
        self.pending.append(item)

    def extend(
        self, training: TrainingSpec, fitted: CusumDetector
    ) -> list[SampleBlock | Admitted] | None:
        """Collect on after the fit ``fitted``, for the next record's length
        (:meth:`TrainingSpec.extended`): returns what was held during the fit, to be collected
        now, or None where the record is the longest already."""
        longer = training.extended(len(self.t))
        if longer is None:
            return None
        self.need, self.fitted = longer, len(self.t)
        if self.cut:  # the record ended at an untestable sample: the next starts after it
            for series in (self.t, self.u, self.y):
                del series[:]
            self.cut = False
        if fitted.monitor is not None and fitted.monitor.gain is not None:
            self.earlier = fitted.monitor.gain
        held, self.pending = self.pending, []
        return held

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies of ``t``, ``u``, ``y``."""
        return tuple(np.array(s, float) for s in (self.t, self.u, self.y))  # type: ignore[return-value]

    def to_state(self) -> dict[str, Any]:
        # bytes, not lists: a state is saved every flush, and packing 10^4 floats one by one
        # costs milliseconds (benchmarks/README.md)
        return {
            **{k: np.asarray(v).astype(_WIRE).tobytes() for k, v in zip("tuy", self.arrays())},
            "need": self.need,
            "earlier": None if self.earlier is None else self.earlier.as_dict(),
            "fitted": self.fitted,
            "cut": self.cut,
        }


def _after(a: Admitted, k: int) -> Admitted:
    """``a``'s samples from index ``k`` on."""
    return Admitted(
        a.t[k:],
        a.u[k:],
        a.y[k:],
        None if a.tested is None else a.tested[k:],
        [i - k for i in a.resets if i >= k],
    )


#: the saved training record's doubles: little-endian, whatever the machine
_WIRE = np.dtype("<f8")


def _doubles(saved: bytes | Sequence[float]) -> array[float]:
    """A saved series (its bytes, or the list a state saved before held) as C doubles."""
    out: array[float] = array("d")
    if isinstance(saved, bytes):
        out.frombytes(np.frombuffer(saved, _WIRE).astype(float).tobytes())
    else:
        out.extend(float(x) for x in saved)
    return out


def train(
    spec: LoopSpec,
    t: npt.ArrayLike,
    u: npt.ArrayLike,
    y: npt.ArrayLike,
    earlier: Gain | None = None,
) -> Detector | CusumDetector | str:
    """Fit the spec's detector (``test.method``) on training data (slow: off the sample path).
    Returns the detector, or the reason it could not be fitted: any failure becomes the loop's
    reason, never a raise. ``earlier``: the gain of the fit before, on the first part of the
    record (:meth:`Commissioning.extend`)."""
    times = np.asarray(t, float)
    period = float(np.median(np.diff(times))) if len(times) > 1 else math.nan
    try:
        if spec.test.method == "cusum":
            # the sample period sets the default ARL0 (a week of samples)
            return CusumDetector(spec).fit(
                np.asarray(u, float), np.asarray(y, float), period=period, earlier=earlier
            )
        det = Detector(spec).fit(np.asarray(u, float), np.asarray(y, float))
    except Exception as exc:
        return f"{type(exc).__name__}: {exc}"
    det.training = {**det.training, "period": period}
    return det
