"""The reduced-model change detector: fit on normal operation, then test every sample.

As river's drift detectors do, :meth:`Detector.update` takes one sample and returns the
detector, whose read-only attributes then say what the sample gave: ``residual`` (7),
``variance`` (10), ``statistic`` (8), ``mean_statistic``, and the decisions ``alarm`` (11) and
``mean_alarm``.

>>> from loopwatch import Detector, LoopSpec
>>> from loopwatch.sim import plants
>>> spec = LoopSpec.model_validate({
...     "model": {"a": [-0.8930], "b": [0.1067], "nk": 1},
...     "undermodelling": {"lags": 20}, "training": {"samples": 3000},
...     "test": {"window": 500, "level": 0.05}})
>>> train = plants.dc_motor(seed=1).run(3000)
>>> det = Detector(spec).fit(train.u, train.y)
>>> 0.008 < det.noise.sigma_w2 ** 0.5 < 0.02
True
>>> loop = plants.dc_motor(seed=2)
>>> _ = loop.schedule(plants.Fault("poles", at=2000))
>>> trace = loop.run(4000)
>>> out = det.process(trace.u[:-1], trace.y[:-1])
>>> bool(out.alarm[:2000].any()), bool(out.alarm[2000:].any())
(False, True)
>>> det.update(float(trace.u[-1]), float(trace.y[-1])).alarm
True
>>> det.statistic > det.thresholds.upper
True
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, NoReturn

import numpy as np
import numpy.typing as npt

from loopwatch.core import kernel
from loopwatch.core.arrays import Flags, Floats
from loopwatch.core.estimation import NoiseEstimate, estimate
from loopwatch.core.model import ArxModel, equation_error, identify
from loopwatch.core.structure import select
from loopwatch.core.undermodelling import lagged_energy
from loopwatch.core.window import (
    Thresholds,
    chi2_thresholds,
    scaled_thresholds,
    window_sums,
)
from loopwatch.spec import LoopSpec

STATE_VERSION = 1
_TRAINING_KEYS: dict[tuple[str, ...], tuple[str, ...]] = {}
_NOTHING_YET = (math.nan, math.nan, math.nan, math.nan)  # what update() gave, before any


class NotFittedError(RuntimeError):
    """The detector has no trained baseline yet."""

    def __init__(self, message: str = "the detector has no trained baseline: call fit() first"):
        super().__init__(message)


@dataclass(frozen=True)
class Batch:
    """What :meth:`Detector.update` gives, and the decisions, as arrays with one entry per
    sample; the bands (``lower``, ``upper``, ``mean_lower``, ``mean_upper``) are read-only
    broadcasts of the detector's constants, made when asked for."""

    residual: Floats
    variance: Floats
    statistic: Floats
    alarm: Flags
    mean_statistic: Floats
    mean_alarm: Flags
    thresholds: Thresholds

    def __len__(self) -> int:
        return len(self.residual)

    def untested(self) -> Batch:
        """The same samples as not tested: NaN numbers and no alarm."""
        nan, no = np.full(len(self), np.nan), np.zeros(len(self), bool)
        return Batch(nan, nan, nan, no, nan, no, self.thresholds)

    @staticmethod
    def concatenate(parts: list[Batch], thresholds: Thresholds) -> Batch:
        fields = ("residual", "variance", "statistic", "alarm", "mean_statistic", "mean_alarm")
        eps, var, stat, alarm, mean, mean_alarm = (
            np.concatenate([getattr(p, f) for p in parts]) for f in fields
        )
        return Batch(eps, var, stat, alarm, mean, mean_alarm, thresholds)

    lower = property(lambda self: np.broadcast_to(self.thresholds.lower, len(self)))
    upper = property(lambda self: np.broadcast_to(self.thresholds.upper, len(self)))
    mean_lower = property(lambda self: np.broadcast_to(self.thresholds.mean_lower, len(self)))
    mean_upper = property(lambda self: np.broadcast_to(self.thresholds.mean_upper, len(self)))


def _as_arrays(u: npt.ArrayLike, y: npt.ArrayLike, what: str) -> tuple[Floats, Floats]:
    try:
        u = np.asarray(u, dtype=float)
        y = np.asarray(y, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what}: u and y must be numbers ({exc})") from None
    if u.ndim != 1 or y.ndim != 1 or len(u) != len(y):
        raise ValueError(
            f"{what}: u and y must be 1-D arrays of equal length, got shapes "
            f"{u.shape} and {y.shape}"
        )
    if np.isfinite(u.sum() + y.sum()):  # one check for the lot (a huge sum may overflow: then each)
        return u, y
    bad = ~(np.isfinite(u) & np.isfinite(y))
    if bad.any():
        raise ValueError(
            f"{what}: sample {int(np.argmax(bad))} is not finite (u={u[bad][0]!r}, y={y[bad][0]!r})"
        )
    return u, y


def _tail(x: Floats, k: int) -> list[float]:
    """The last ``k`` values as floats (``x[-0:]`` would be all of them)."""
    values: list[float] = x[len(x) - k :].tolist()
    return values


def _with_history(x: Floats, offset: float, recent_first: list[float], hist: int) -> Floats:
    """``[0 ..., history oldest first, x - offset]``, ``hist`` values before ``x``, in one pass."""
    out = np.zeros(hist + len(x))
    out[hist - len(recent_first) : hist] = recent_first[::-1]
    if offset:
        np.subtract(x, offset, out=out[hist:])
    else:
        out[hist:] = x
    return out


def _floats(state: Mapping[str, Any]) -> kernel.KernelState:
    """A kernel state from outside (a file, the wire) with every number a Python float."""
    out = dict(state)
    for key in ("y_hist", "u_hist", "u2"):
        out[key] = [float(v) for v in state[key]]
    out["z"] = kernel.doubles(state["z"])
    if state.get("sums") is not None:
        out["sums"] = [float(v) for v in state["sums"]]
    return out


def _not_fitted(u: float, y: float) -> NoReturn:
    """``step`` and ``update`` before :meth:`Detector.fit`."""
    raise NotFittedError


class Detector:
    """The paper's change detector for one loop.

    Parameters
    ----------
    spec
        The loop's :class:`~loopwatch.spec.LoopSpec`. Its settings are public and read-only;
        the trained baseline (``model``, ``noise``, ``thresholds``) exists after :meth:`fit`.

    Notes
    -----
    :meth:`update` and :meth:`process` share one state: any mix of single samples and arrays
    gives the same numbers as the same samples one by one (to rounding, about 1e-12 relative).
    """

    #: The bare streaming kernel (:mod:`loopwatch.core.kernel`): ``step(u, y)`` tests one
    #: sample and returns ``(residual, variance, statistic, mean_statistic)``, the statistics
    #: NaN until the window is full; it sets neither ``residual`` nor ``variance`` (the window
    #: statistics describe the window as it stands, whichever call moved it last). For a hot
    #: path that decides itself (``thresholds.rejects``); it raises NotFittedError before
    #: :meth:`fit`.
    step: kernel.Step

    def __init__(self, spec: LoopSpec):
        self.spec = spec
        self.model: ArxModel | None = None
        self.noise: NoiseEstimate | None = None
        self.thresholds: Thresholds | None = None
        self.training = {}
        self.step = _not_fitted

    @property
    def training(self) -> Mapping[str, Any]:
        """What the fit saw: ``samples``, ``residual_std``, ``z_mean``, ``z_var``,
        ``z_lag1_autocorrelation``, ``structure`` (the orders chosen for a model with ``auto``
        orders, and the criterion values of every candidate) and (from a daemon) ``period``;
        read-only (assign a new dict)."""
        return MappingProxyType(dict(zip(self._training_keys, self._training_values)))

    @training.setter
    def training(self, summary: Mapping[str, Any]) -> None:
        # the values, and a tuple of keys shared by every detector with the same keys: a daemon
        # holds thousands of these summaries
        keys = tuple(summary)
        self._training_keys = _TRAINING_KEYS.setdefault(keys, keys)
        self._training_values = tuple(summary.values())

    @property
    def fitted(self) -> bool:
        return self.step is not _not_fitted

    # -- what the last update() gave ------------------------------------------------------------

    def _last(self) -> tuple[float, float, float, float]:
        """What the last update() gave (its kernel's cells: :func:`kernel.result`)."""
        update = self.__dict__.get("update")
        if update is None or update is _not_fitted:
            return _NOTHING_YET
        return kernel.result(update, self.spec.test.window)

    @property
    def residual(self) -> float:
        """The residual (7) of the last sample: ``A(q) y - B(q) u`` on the deviations."""
        return self._last()[0]

    @property
    def variance(self) -> float:
        """Its variance under "no change" (10): the noise plus the undermodelling term."""
        return self._last()[1]

    @property
    def statistic(self) -> float:
        """The window statistic (8), NaN until the window is full."""
        return self._last()[2]

    @property
    def mean_statistic(self) -> float:
        """The sum of the window's normalised residuals, NaN until the window is full."""
        return self._last()[3]

    @property
    def alarm(self) -> bool:
        """Whether the variance test (11) rejects "no change" (False until the window is full)."""
        th = self.thresholds  # set exactly when fitted
        return th is not None and bool(th.rejects(*self._last()[2:])[0])

    @property
    def mean_alarm(self) -> bool:
        """Whether the mean test rejects (False until the window is full)."""
        th = self.thresholds
        return th is not None and bool(th.rejects(*self._last()[2:])[1])

    # -- training -----------------------------------------------------------------------------

    def fit(self, u: npt.ArrayLike, y: npt.ArrayLike) -> Detector:
        """Identify the model (if it has no coefficients), estimate the variances, calibrate.

        Raises
        ------
        ValueError
            On bad or too few training data.
        loopwatch.core.estimation.EstimationError
            When the maximum-likelihood optimisation fails.
        """
        u, y = _as_arrays(u, y, "training data")
        spec, lags = self.spec, self.spec.undermodelling.lags
        m = spec.model
        structure = None
        if m.selected:
            # 'auto' orders: chosen on the training record, the choice kept for params
            structure = select(
                u,
                y,
                na=m.na if isinstance(m.na, int) else None,
                nb=m.nb if isinstance(m.nb, int) else None,
                nk=m.nk if isinstance(m.nk, int) else None,
            )
            model = identify(
                u, y, na=structure.na, nb=structure.nb, nk=structure.nk, u0=m.u0, y0=m.y0
            )
        elif m.a is None or m.b is None:  # identified: the validator gives both or neither
            # and the orders, none of them 'auto' here
            assert isinstance(m.na, int) and isinstance(m.nb, int) and isinstance(m.nk, int)
            model = identify(u, y, na=m.na, nb=m.nb, nk=m.nk, u0=m.u0, y0=m.y0)
        else:
            assert isinstance(m.nk, int)  # 'auto' orders are refused with coefficients
            model = ArxModel(tuple(m.a), tuple(m.b), m.nk, m.u0 or 0.0, m.y0 or 0.0)
        start = max(model.lag, lags)
        if len(y) < start + 10 * (lags + 3):
            raise ValueError(
                f"training data: {len(y)} samples are too few for this model and L={lags}"
            )
        ud, yd = u - model.u0, y - model.y0
        eps = equation_error(model, ud, yd, start)
        noise = estimate(
            eps,
            ud,
            lags,
            estimator=spec.undermodelling.estimator,
            noise_variance=spec.noise_variance,
        )
        var = noise.sigma_w2 + noise.alpha * lagged_energy(ud * ud, noise.lam, lags)[start:]
        z = eps / np.sqrt(var)
        window, level = spec.test.window, spec.test.level
        if spec.test.calibration == "scaled":
            thresholds = scaled_thresholds(z, window, level)
        else:
            thresholds = chi2_thresholds(window, level)
        self.model, self.noise, self.thresholds = model, noise, thresholds
        self.training = {
            "samples": int(len(y)),
            "residual_std": float(eps.std()),
            "z_mean": float(z.mean()),
            "z_var": float(z.var()),
            "z_lag1_autocorrelation": float(np.corrcoef(z[:-1], z[1:])[0, 1]),
        }
        if structure is not None:
            self.training = {**self.training, "structure": structure.as_dict()}
        state = kernel.empty_state(model, lags, window)
        state.update(
            y_hist=_tail(yd, len(model.a))[::-1],
            u_hist=_tail(ud, model.u_lags)[::-1],
            u2=_tail(ud * ud, lags),
        )
        self._restore(state)
        return self

    # -- testing ------------------------------------------------------------------------------

    @functools.cached_property
    def update(self) -> Callable[[float, float], Detector]:
        """``update(u, y)``: test one sample; returns the detector, whose attributes
        (``residual``, ``variance``, ``statistic``, ``mean_statistic``, ``alarm``,
        ``mean_alarm``) now describe it.

        Raises NotFittedError before :meth:`fit`, and ValueError on a sample that is not finite
        (the state is then unchanged).

        It is the kernel itself, made with :attr:`step` on the same state the first time it is
        asked for (a detector that is never updated so, as in the daemon, costs nothing more):
        one call a sample, as fast as :attr:`step`.
        """
        if not self.fitted:
            return _not_fitted
        model, noise, _ = self._baseline()
        step, update = kernel.build(
            model,
            noise.sigma_w2,
            noise.alpha,
            noise.lam,
            self.spec.undermodelling.lags,
            self.spec.test.window,
            self._export(),
            owner=self,
        )
        self.step = step
        return update  # type: ignore[no-any-return]

    def process(
        self,
        u: npt.ArrayLike,
        y: npt.ArrayLike,
        *,
        tested: npt.ArrayLike | None = None,
        resets: Iterable[int] = (),
    ) -> Batch:
        """Test an array of samples at once; the same numbers as repeated :meth:`update`.

        ``tested`` (a boolean mask, default all) marks the samples that may be tested: the
        others only carry the model's history on (their statistics are NaN and their decisions
        False), and the window restarts before each tested run that follows one of them, and
        at each index in ``resets`` (a gap before that sample, say).
        """
        if not self.fitted:
            raise NotFittedError
        u, y = _as_arrays(u, y, "samples")
        if tested is None and not resets:
            return self._process(u, y)
        n = len(u)
        mask = np.ones(n, bool) if tested is None else np.asarray(tested, bool)
        if mask.shape != (n,):
            raise ValueError(f"samples: tested has shape {mask.shape}, the samples {(n,)}")
        restart = {int(i) for i in resets} | set(
            (np.flatnonzero(~mask[:-1] & mask[1:]) + 1).tolist()
        )
        edges = sorted(set((np.flatnonzero(np.diff(mask)) + 1).tolist()) | restart - {0})
        parts: list[Batch] = []
        for lo, hi in zip([0, *edges], [*edges, n]):
            if mask[lo] and lo in restart:
                self.reset_window()
            part = self._process(u[lo:hi], y[lo:hi])
            parts.append(part if mask[lo] else part.untested())
        return Batch.concatenate(parts, self._baseline()[2])

    def _process(self, u: np.ndarray, y: np.ndarray) -> Batch:
        model, noise, th = self._baseline()
        lags, window = self.spec.undermodelling.lags, self.spec.test.window
        st = self._export()
        hist = model.lag
        na, nu = len(model.a), model.u_lags
        n = len(y)
        yd, ud = (
            _with_history(y, model.y0, st["y_hist"], hist),
            _with_history(u, model.u0, st["u_hist"], hist),
        )
        eps = equation_error(model, ud, yd, hist)
        u2 = np.empty(lags + n)
        u2[:lags] = st["u2"]
        np.square(ud[hist:], out=u2[lags:])
        energy = lagged_energy(u2, noise.lam, lags, ahead=1)[lags:]
        var = energy[:-1]
        var *= noise.alpha
        var += noise.sigma_w2
        z = eps / np.sqrt(var)
        z_hist = np.asarray(st["z"])
        # the squares' and the values' sums in one pass
        stat, mean = window_sums(np.stack((z_hist * z_hist, z_hist)), np.stack((z * z, z)), window)
        # the kernel continues from the running sums as they stand (the energy of the sample to
        # come, the window sums), so that the next update() needs no re-summation
        sums = [float(energy[-1]), float(stat[-1]), float(mean[-1])]
        # sample k's window is full once filled + k + 1 >= N
        empty = max(0, window - 1 - st["filled"])
        stat[:empty] = np.nan
        mean[:empty] = np.nan
        z_tail = z[n - window :] if n >= window else np.concatenate((z_hist[n:], z))
        self._restore(
            {
                "y_hist": _tail(yd, na)[::-1],
                "u_hist": _tail(ud, nu)[::-1],
                "u2": _tail(u2, lags),
                "z": z_tail,
                "filled": int(min(window, st["filled"] + n)),
                "sums": sums,
            }
        )
        with np.errstate(invalid="ignore"):
            alarm, mean_alarm = th.rejects(stat, mean)
        return Batch(eps, var, stat, alarm, mean, mean_alarm, th)

    def reset_window(self) -> None:
        """Empty the test window (after a gap, say); the model's history is kept."""
        st = self._export()
        window = self.spec.test.window
        st.update(z=[0.0] * window, filled=0)
        del st["sums"]
        self._restore(st)

    # -- state --------------------------------------------------------------------------------

    def _baseline(self) -> tuple[ArxModel, NoiseEstimate, Thresholds]:
        """The trained model, noise and thresholds (raises NotFittedError before a fit)."""
        model, noise, th = self.model, self.noise, self.thresholds
        if model is None or noise is None or th is None:
            raise NotFittedError
        return model, noise, th

    def _restore(self, state: Mapping[str, Any]) -> None:
        model, noise, _ = self._baseline()
        args = (
            model,
            noise.sigma_w2,
            noise.alpha,
            noise.lam,
            self.spec.undermodelling.lags,
            self.spec.test.window,
            state,
        )
        if "update" in self.__dict__:  # update() was asked for: it goes on with the new state
            self.step, self.__dict__["update"] = kernel.build(
                *args, owner=self, last=self._last()[:2]
            )
        else:
            self.step = kernel.build(*args)

    def _export(self) -> kernel.KernelState:
        return kernel.export(self.step, self._baseline()[0], self.spec.undermodelling.lags)

    def params(self) -> dict[str, Any]:
        """The trained baseline, for status displays: model, variances and thresholds."""
        if not self.fitted:
            return {}
        model, noise, th = self._baseline()
        return {
            "model": model.as_dict(),
            **noise.as_dict(),
            "thresholds": th.as_dict(),
            "training": dict(self.training),
        }

    def to_state(self) -> dict[str, Any]:
        """A plain (msgpack-able) form of the whole detector, trained or not: dicts, lists,
        numbers, and the test window as bytes (``kernel.z``, little-endian float64)."""
        state: dict[str, Any] = {"version": STATE_VERSION, "spec": self.spec.dump()}
        if self.fitted:
            model, noise, th = self._baseline()
            kernel_state = self._export()
            # the window as float64 bytes, not a list of floats: smaller and faster to save
            kernel_state["z"] = kernel.double_bytes(kernel_state["z"])
            state.update(
                model=model.as_dict(),
                noise=noise.as_dict(),
                thresholds=th.as_dict(),
                training=dict(self.training),
                kernel=kernel_state,
            )
        return state

    @classmethod
    def from_state(cls, state: Mapping[str, Any], spec: LoopSpec | None = None) -> Detector:
        """The detector that :meth:`to_state` described, continuing exactly where it stopped.

        ``spec``, when given, is the spec object to share (it must be the state's own): a
        daemon holds thousands of detectors and need not hold each spec twice."""
        if state.get("version") != STATE_VERSION:
            raise ValueError(
                f"detector state version {state.get('version')!r} is not {STATE_VERSION}"
            )
        if spec is not None and not spec.describes(state["spec"]):
            raise ValueError("the spec given is not the one the detector state was made with")
        det = cls(spec if spec is not None else LoopSpec.model_validate(state["spec"]))
        if "kernel" in state:
            det.model = ArxModel.from_dict(state["model"])
            det.noise = NoiseEstimate.from_dict(state["noise"])
            det.thresholds = Thresholds.from_dict(state["thresholds"])
            det.training = dict(state.get("training", {}))
            det._restore(_floats(state["kernel"]))
        return det
