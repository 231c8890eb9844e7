"""The reduced-model change detector: fit on normal operation, then test every sample.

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
>>> out = det.process(trace.u, trace.y)
>>> bool(out.alarm[:2000].any()), bool(out.alarm[2000:].any())
(False, True)
>>> residual, variance, statistic, mean_statistic = det.update(float(trace.u[-1]), float(trace.y[-1]))
>>> det.thresholds.rejects(statistic, mean_statistic)[0], statistic > det.thresholds.upper
(True, True)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from loopwatch.core import kernel
from loopwatch.core.estimation import NoiseEstimate, estimate
from loopwatch.core.model import ArxModel, equation_error, identify
from loopwatch.core.undermodelling import lagged_energy
from loopwatch.core.window import (
    Thresholds,
    chi2_thresholds,
    scaled_thresholds,
    window_sums,
)
from loopwatch.spec import LoopSpec

STATE_VERSION = 1
_TRAINING_KEYS: dict[tuple, tuple] = {}


class NotFittedError(RuntimeError):
    """The detector has no trained baseline yet."""


@dataclass(frozen=True)
class Batch:
    """What :meth:`Detector.update` gives, and the decisions, as arrays with one entry per
    sample; the bands (``lower``, ``upper``, ``mean_lower``, ``mean_upper``) are read-only
    broadcasts of the detector's constants, made when asked for."""

    residual: np.ndarray
    variance: np.ndarray
    statistic: np.ndarray
    alarm: np.ndarray
    mean_statistic: np.ndarray
    mean_alarm: np.ndarray
    thresholds: Thresholds

    def __len__(self) -> int:
        return len(self.residual)

    lower = property(lambda self: np.broadcast_to(self.thresholds.lower, len(self)))
    upper = property(lambda self: np.broadcast_to(self.thresholds.upper, len(self)))
    mean_lower = property(lambda self: np.broadcast_to(self.thresholds.mean_lower, len(self)))
    mean_upper = property(lambda self: np.broadcast_to(self.thresholds.mean_upper, len(self)))


def _as_arrays(u, y, what: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        u = np.asarray(u, dtype=float)
        y = np.asarray(y, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what}: u and y must be numbers ({exc})") from None
    if u.ndim != 1 or y.ndim != 1 or len(u) != len(y):
        raise ValueError(f"{what}: u and y must be 1-D arrays of equal length, got shapes "
                         f"{u.shape} and {y.shape}")
    if np.isfinite(u.sum() + y.sum()):   # one check for the lot (a huge sum may overflow: then each)
        return u, y
    bad = ~(np.isfinite(u) & np.isfinite(y))
    if bad.any():
        raise ValueError(f"{what}: sample {int(np.argmax(bad))} is not finite "
                         f"(u={u[bad][0]!r}, y={y[bad][0]!r})")
    return u, y


def _tail(x: np.ndarray, k: int) -> list[float]:
    """The last ``k`` values as floats (``x[-0:]`` would be all of them)."""
    return x[len(x) - k:].tolist()


def _with_history(x: np.ndarray, offset: float, recent_first: list, hist: int) -> np.ndarray:
    """``[0 ..., history oldest first, x - offset]``, ``hist`` values before ``x``, in one pass."""
    out = np.zeros(hist + len(x))
    out[hist - len(recent_first):hist] = recent_first[::-1]
    if offset:
        np.subtract(x, offset, out=out[hist:])
    else:
        out[hist:] = x
    return out


def _floats(state: dict) -> dict:
    """A kernel state from outside (a file, the wire) with every number a Python float."""
    out = dict(state)
    for key in ("y_hist", "u_hist", "u2"):
        out[key] = [float(v) for v in state[key]]
    out["z"] = kernel.doubles(state["z"])
    if state.get("sums") is not None:
        out["sums"] = [float(v) for v in state["sums"]]
    return out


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

    def __init__(self, spec: LoopSpec):
        self.spec = spec
        self.model: ArxModel | None = None
        self.noise: NoiseEstimate | None = None
        self.thresholds: Thresholds | None = None
        self.training = {}

    @property
    def training(self) -> Mapping:
        """What the fit saw: ``samples``, ``residual_std``, ``z_mean``, ``z_var``,
        ``z_lag1_autocorrelation`` and (from a daemon) ``period``; read-only (assign a new dict)."""
        return MappingProxyType(dict(zip(self._training_keys, self._training_values)))

    @training.setter
    def training(self, summary: Mapping) -> None:
        # kept as the values and a tuple of keys shared by every detector with the same keys: a
        # daemon holds thousands, and a dict of six costs three times as much
        keys = tuple(summary)
        self._training_keys = _TRAINING_KEYS.setdefault(keys, keys)
        self._training_values = tuple(summary.values())

    @property
    def fitted(self) -> bool:
        return "update" in self.__dict__   # the kernel, bound by _restore()

    # -- training -----------------------------------------------------------------------------

    def fit(self, u, y) -> Detector:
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
        if m.identified:
            model = identify(u, y, na=m.na, nb=m.nb, nk=m.nk, u0=m.u0, y0=m.y0)
        else:
            model = ArxModel(tuple(m.a), tuple(m.b), m.nk, m.u0 or 0.0, m.y0 or 0.0)
        start = max(model.lag, lags)
        if len(y) < start + 10 * (lags + 3):
            raise ValueError(f"training data: {len(y)} samples are too few for this model and L={lags}")
        ud, yd = u - model.u0, y - model.y0
        eps = equation_error(model, ud, yd, start)
        noise = estimate(eps, ud, lags, estimator=spec.undermodelling.estimator,
                         noise_variance=spec.noise_variance)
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
        state = kernel.empty_state(model, lags, window)
        state.update(y_hist=_tail(yd, len(model.a))[::-1], u_hist=_tail(ud, model.u_lags)[::-1],
                     u2=_tail(ud * ud, lags))
        self._restore(state)
        return self

    # -- testing ------------------------------------------------------------------------------

    def update(self, u: float, y: float) -> tuple[float, float, float, float]:
        """Test one sample; returns ``(residual, variance, statistic, mean_statistic)``
        (:data:`loopwatch.core.kernel.FIELDS`), the statistics NaN until the window is full. The
        decisions are ``self.thresholds.rejects(statistic, mean_statistic)``.

        After :meth:`fit` this name is bound to the streaming kernel itself (a closure), because
        an extra Python call per sample would cost about a third of the per-sample budget.
        """
        raise NotFittedError("the detector has no trained baseline: call fit() first")

    def process(self, u, y) -> Batch:
        """Test an array of samples at once; the same numbers as repeated :meth:`update`."""
        if not self.fitted:
            raise NotFittedError("the detector has no trained baseline: call fit() first")
        u, y = _as_arrays(u, y, "samples")
        model, noise, th = self.model, self.noise, self.thresholds
        lags, window = self.spec.undermodelling.lags, self.spec.test.window
        st = self._export()
        hist = model.lag
        na, nu = len(model.a), model.u_lags
        n = len(y)
        yd, ud = _with_history(y, model.y0, st["y_hist"], hist), _with_history(u, model.u0, st["u_hist"], hist)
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
        z_tail = z[n - window:] if n >= window else np.concatenate((z_hist[n:], z))
        self._restore({
            "y_hist": _tail(yd, na)[::-1], "u_hist": _tail(ud, nu)[::-1], "u2": _tail(u2, lags),
            "z": z_tail, "filled": int(min(window, st["filled"] + n)), "sums": sums,
        })
        with np.errstate(invalid="ignore"):
            return Batch(eps, var, stat, (stat < th.lower) | (stat > th.upper), mean,
                         (mean < th.mean_lower) | (mean > th.mean_upper), th)

    def reset_window(self) -> None:
        """Empty the test window (after a gap, say); the model's history is kept."""
        st = self._export()
        window = self.spec.test.window
        st.update(z=[0.0] * window, filled=0)
        del st["sums"]
        self._restore(st)

    # -- state --------------------------------------------------------------------------------

    def _restore(self, state: dict) -> None:
        self.update = kernel.build(
            self.model, self.noise.sigma_w2, self.noise.alpha, self.noise.lam,
            self.spec.undermodelling.lags, self.spec.test.window, state)

    def _export(self) -> dict:
        return kernel.export(self.update, self.model, self.spec.undermodelling.lags)

    def params(self) -> dict:
        """The trained baseline, for status displays: model, variances and thresholds."""
        if not self.fitted:
            return {}
        return {"model": self.model.as_dict(), **self.noise.as_dict(),
                "thresholds": self.thresholds.as_dict(), "training": dict(self.training)}

    def to_state(self) -> dict:
        """A plain (msgpack-able) form of the whole detector, trained or not: dicts, lists,
        numbers, and the test window as bytes (``kernel.z``, little-endian float64)."""
        state = {"version": STATE_VERSION, "spec": self.spec.dump()}
        if self.fitted:
            kernel_state = self._export()
            # the window as float64 bytes: 4 KB at N=500 instead of 500 floats, which cost
            # memory and time on every save, copy and load
            kernel_state["z"] = kernel.double_bytes(kernel_state["z"])
            state.update(model=self.model.as_dict(), noise=self.noise.as_dict(),
                         thresholds=self.thresholds.as_dict(), training=dict(self.training),
                         kernel=kernel_state)
        return state

    @classmethod
    def from_state(cls, state: dict, spec: LoopSpec | None = None) -> Detector:
        """The detector that :meth:`to_state` described, continuing exactly where it stopped.

        ``spec``, when given, is the spec object to share (it must be the state's own): a
        daemon holds thousands of detectors and need not hold each spec twice."""
        if state.get("version") != STATE_VERSION:
            raise ValueError(f"detector state version {state.get('version')!r} is not {STATE_VERSION}")
        if spec is not None and spec.dump() != state["spec"]:
            raise ValueError("the spec given is not the one the detector state was made with")
        det = cls(spec if spec is not None else LoopSpec.model_validate(state["spec"]))
        if "kernel" in state:
            det.model = ArxModel.from_dict(state["model"])
            det.noise = NoiseEstimate.from_dict(state["noise"])
            det.thresholds = Thresholds.from_dict(state["thresholds"])
            det.training = dict(state.get("training", {}))
            det._restore(_floats(state["kernel"]))
        return det
