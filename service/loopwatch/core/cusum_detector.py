"""The detector of ``test.method: cusum``: four CUSUMs on the whitened innovations of one loop.

It is to the sequential tests what :class:`~loopwatch.core.detector.Detector` is to the
paper's window test, with the part of that interface the runner needs: :meth:`fit` on a
training record (structure, ARARX model, variances and calibrated thresholds by
:class:`~loopwatch.core.innovation.InnovationMonitor`, without the score test), :attr:`step`
(the streaming kernel of :mod:`loopwatch.core.innovation_kernel`), :meth:`params`, and
:meth:`to_state` / :meth:`from_state`, which persist the kernel's cells exactly: a detector
restored from its state gives the numbers of one that never stopped.

>>> from loopwatch import LoopSpec
>>> from loopwatch.sim.regulation import regulating_fopdt
>>> spec = LoopSpec.model_validate({"model": {"na": "auto", "nb": "auto", "nk": "auto"},
...     "training": {"samples": 5000}, "test": {"method": "cusum"}})
>>> loop = regulating_fopdt(seed=4)
>>> tr = loop.run(5000)
>>> det = CusumDetector(spec).fit(tr.u, tr.y, period=1.0)
>>> det.arl0, det.params()["supported"], det.params()["structure"]["nk"]
(604800.0, True, 6)
>>> copy = CusumDetector.from_state(det.to_state())
>>> test = loop.run(500)
>>> [det.step(u, y) for u, y in zip(test.u, test.y)] == [copy.step(u, y) for u, y in zip(test.u, test.y)]
True
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import replace
from typing import Any, NoReturn

import numpy as np
import numpy.typing as npt

from loopwatch.core import innovation_kernel, sequential
from loopwatch.core.detector import NotFittedError, _as_arrays
from loopwatch.core.excitation import Gain
from loopwatch.core.innovation import InnovationMonitor
from loopwatch.core.noise import ArarxModel
from loopwatch.core.structure import select
from loopwatch.spec import LoopSpec
from loopwatch.spec.loop import MAX_DELAY, default_arl0

STATE_VERSION = 1
#: the kernel's alarm bits of the variance CUSUMs and of the mean CUSUMs
VARIANCE_BITS = sum(1 << i for i, (_, kind, _) in enumerate(sequential.TESTS) if kind == "variance")
MEAN_BITS = sum(1 << i for i, (_, kind, _) in enumerate(sequential.TESTS) if kind == "mean")


def _not_fitted(u: float, y: float, tested: bool = True) -> NoReturn:
    raise NotFittedError


class CusumDetector:
    """The four CUSUMs of one loop, fitted from its spec (``test.method: cusum``)."""

    method = "cusum"
    #: no band: the window test's thresholds (and the daemon's fast path) do not apply
    thresholds = None

    def __init__(self, spec: LoopSpec):
        self.spec = spec
        self.monitor: InnovationMonitor | None = None
        self.training: dict[str, Any] = {}
        self.step: innovation_kernel.InnovationStep = _not_fitted
        self._make: Any = None  # innovation_kernel.factory(monitor), once fitted

    @property
    def fitted(self) -> bool:
        return self.monitor is not None

    @property
    def model(self) -> ArarxModel | None:
        """The ARARX model (its ``lag`` is the history the kernel needs)."""
        return None if self.monitor is None else self.monitor.model

    @property
    def arl0(self) -> float:
        """The designed ARL0 of the four tests together, in samples (NaN before the fit)."""
        return math.nan if self.monitor is None else self.monitor.arl0

    @property
    def supported(self) -> bool:
        """Whether the training record supports the ARL0 and identifies the process gain
        (:attr:`InnovationMonitor.supported`)."""
        return self.monitor is not None and self.monitor.supported

    def fit(
        self,
        u: npt.ArrayLike,
        y: npt.ArrayLike,
        *,
        period: float | None = None,
        earlier: Gain | None = None,
    ) -> CusumDetector:
        """Select the structure (the orders given in the spec kept), identify, calibrate.

        ``period`` (seconds, the training record's median sample period) sets the default
        ARL0, one week of samples. ``earlier``: the gain of a fit on the first part of this
        record (an extended training), which this one's must agree with
        (:attr:`Gain.settled`). The kernel's histories are then filled from the training
        record, so that testing starts at the first sample after it.

        Raises ValueError with the reason when the record cannot identify the model.
        """
        u, y = _as_arrays(u, y, "training data")
        spec, m = self.spec, self.spec.model
        structure = select(
            u,
            y,
            na=m.na if isinstance(m.na, int) else None,
            nb=m.nb if isinstance(m.nb, int) else None,
            nk=m.nk if isinstance(m.nk, int) else None,
            max_delay=MAX_DELAY,
        )
        arl0 = spec.test.arl0 if spec.test.arl0 is not None else default_arl0(period)
        mon = InnovationMonitor.fit(
            u,
            y,
            arl0=arl0,
            structure=structure,
            lags=spec.undermodelling.lags,
            score=False,
            estimator=spec.undermodelling.estimator,
            u0=m.u0,
            y0=m.y0,
            input_change=spec.undermodelling.input == "change",
        )
        if spec.test.outside_training == "test":
            mon = replace(mon, hold_outside=False)
        if earlier is not None and mon.gain is not None:
            mon = replace(mon, gain=mon.gain.after(earlier))
        self._make = innovation_kernel.factory(mon)
        step = self._make(None)
        # the training record primes the histories, untested: one batch through the kernel
        innovation_kernel.run(step, u, y, np.zeros(len(u), bool))
        self.monitor, self.step = mon, step
        self.training = {
            "samples": int(len(y)),
            "period": period if period is not None else math.nan,
            "structure": structure.as_dict(),
        }
        return self

    def params(self) -> dict[str, Any]:
        """The trained baseline, for the status: ``method``, ``arl0``, the monitor's
        ``structure``, ``model``, ``noise``, ``inflation``, ``thresholds`` (per test),
        ``supported`` and ``reason``, and ``training``."""
        if self.monitor is None:
            return {}
        p = self.monitor.params()
        p.pop("score", None)
        return {"method": self.method, "arl0": self.monitor.arl0, **p, "training": self.training}

    def to_state(self) -> dict[str, Any]:
        """A plain (msgpack-able) form; the kernel's cells exactly."""
        state: dict[str, Any] = {
            "version": STATE_VERSION,
            "method": self.method,
            "spec": self.spec.dump(),
        }
        if self.monitor is not None:
            state.update(
                monitor=self.monitor.to_state(),
                training=dict(self.training),
                kernel=innovation_kernel.export(self.step),
            )
        return state

    @classmethod
    def from_state(cls, state: Mapping[str, Any], spec: LoopSpec | None = None) -> CusumDetector:
        """The detector :meth:`to_state` described, continuing exactly where it stopped."""
        if state.get("version") != STATE_VERSION or state.get("method") != cls.method:
            raise ValueError(
                f"cusum detector state version {state.get('version')!r} "
                f"(method {state.get('method')!r}) is not {STATE_VERSION} (cusum)"
            )
        if spec is not None and not spec.describes(state["spec"]):
            raise ValueError("the spec given is not the one the detector state was made with")
        det = cls(spec if spec is not None else LoopSpec.model_validate(state["spec"]))
        if "kernel" in state:
            mon = InnovationMonitor.from_state(dict(state["monitor"]))
            det.monitor = mon
            det.training = dict(state.get("training", {}))
            det._make = innovation_kernel.factory(mon)
            det.step = det._make(dict(state["kernel"]))
        return det

    def process(self, u: np.ndarray, y: np.ndarray, tested: np.ndarray) -> innovation_kernel.Rows:
        """:attr:`step` over arrays (:func:`~loopwatch.core.innovation_kernel.run`'s rows), the
        kernel left after them: the same numbers as sample by sample."""
        return innovation_kernel.run(self.step, u, y, tested)
