"""The whitened-innovation monitor: noise model, undermodelling, calibrated CUSUMs, score test.

It puts :mod:`~loopwatch.core.structure`, :mod:`~loopwatch.core.noise`,
:mod:`~loopwatch.core.calibration`, :mod:`~loopwatch.core.sequential` and
:mod:`~loopwatch.core.local` together on whole records (the offline form; the streaming one
belongs in the Detector). The normalised innovation is

    ``z(k) = e(k) / sqrt(sigma_e2 + alpha sum_{i=1..L} lambda^i u_f(k-i)^2)``,

``e = D(q) [A(q) y - B(q) u]`` and ``u_f = D(q) u``: the paper's variance law carried over to
the whitened signals (``docs/method.md``, "The undermodelling term under the noise filter").

>>> import numpy as np
>>> from loopwatch.sim.regulation import regulating_fopdt
>>> loop = regulating_fopdt(seed=4)
>>> train = loop.run(5000)
>>> mon = InnovationMonitor.fit(train.u, train.y, arl0=604_800)
>>> mon.structure.nk, mon.supported
(6, True)
>>> test = loop.run(20_000)
>>> {k: len(v) for k, v in mon.alarms(test.u, test.y).items()}   # the score test is liberal here
{'mean_up': 0, 'mean_down': 0, 'variance_up': 0, 'variance_down': 0, 'score': 3}
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from loopwatch.core import calibration as cal
from loopwatch.core import sequential
from loopwatch.core.arrays import Flags, Floats
from loopwatch.core.estimation import NoiseEstimate, estimate
from loopwatch.core.excitation import Gain, gain_of
from loopwatch.core.local import ScoreTest
from loopwatch.core.model import ArxModel
from loopwatch.core.noise import ArarxModel, UnstableNoiseModel, fit_ar, identify_ararx, whiten
from loopwatch.core.structure import Structure, select
from loopwatch.core.undermodelling import lagged_energy, lagged_energy_by_pieces
from loopwatch.spec.loop import MAX_DELAY

#: the tests that share the ARL0 of the combined monitor
N_TESTS = len(sequential.TESTS) + 1


@dataclass(frozen=True)
class InnovationMonitor:
    """A fitted monitor; :meth:`alarms` and :meth:`flags` run it on a record."""

    structure: Structure
    model: ArarxModel
    noise: NoiseEstimate
    lags: int
    calibration: cal.Calibration
    score: ScoreTest | None  # None: fitted with ``score=False`` (the CUSUMs alone)
    arl0: float
    #: the largest variance the law gave in training: beyond it the law extrapolates (the input
    #: is outside the training's range) and the CUSUMs hold (inf: never)
    variance_max: float = math.inf
    #: whether the CUSUMs hold there (False: they test, and the samples are only reported)
    hold_outside: bool = True
    #: whether the undermodelling term is driven by the change of ``u_f`` (``undermodelling.input:
    #: change``) instead of its level (the paper's)
    input_change: bool = False
    #: the process gain the training record gave, with its standard error (None: a monitor
    #: saved before it was kept)
    gain: Gain | None = None
    #: the largest :func:`change_energy` of training: beyond it the input changes by more than
    #: the model was identified on (a set-point step larger than any in training), where its
    #: dynamics are untested, and the CUSUMs hold as beyond ``variance_max`` (inf: never)
    change_max: float = math.inf

    @property
    def supported(self) -> bool:
        """Whether the training supports the ARL0 (:mod:`~loopwatch.core.calibration`) and
        identifies the process gain (:mod:`~loopwatch.core.excitation`): else the tests do
        not alarm."""
        return self.calibration.supported and (self.gain is None or self.gain.identified)

    def on_noise_floor(self, test: sequential.Cusum) -> bool:
        """Whether ``test`` reads the innovation against the noise variance alone,
        ``e / sigma_e``, instead of ``z = e / sigma(k)``: the variance decrease does, where the
        law has an undermodelling term.

        The law's term is the undermodelling's expected energy under the stochastic
        embedding's prior, not a floor: over a stretch where the actual undermodelling error is
        smaller (regulation at one operating point), ``z^2`` averages below 1 with nothing
        changed. Below ``sigma_e^2`` the innovation cannot go while the model holds. Since
        ``e^2 / sigma_e^2 >= z^2`` and the decrease's increments fall as the square grows, its
        CUSUM on ``e / sigma_e`` stays at or below the one on ``z`` from every restart on, so it
        alarms no more often: the threshold calibrated on ``z`` still bounds its false alarms
        (docs/method.md, "The variance decrease against the noise floor").
        """
        return (
            test.kind == "variance" and test.sign < 0 and self.noise.alpha > 0.0 and self.lags > 0
        )

    @property
    def bias_factor(self) -> float:
        """``2 |A(1)| se(K)``: the mean tests' allowance ``2 b(k)`` is this times
        ``|u_f(k)| / sigma(k)`` (0 without a finite standard error of the gain).

        At a steady operating point the model's innovation is biased by
        ``A(1) (K - K_hat) u_f``, the static gain's error times the filtered input's distance
        from the training mean. Its standard deviation in ``z`` units is
        ``b(k) = |A(1)| se(K) |u_f(k)| / sigma(k)``. The mean CUSUMs subtract ``2 b(k)`` from
        their increments, so that a bias within two standard errors of the gain gives them no
        drift above the one they were calibrated for, and the variance increase reads
        ``z / sqrt(1 + (2 b)^2)``, the bias's square being in the innovation's too
        (docs/method.md, "The mean tests' allowance for the gain's error").
        """
        g = self.gain
        if g is None or not math.isfinite(g.standard_error):
            return 0.0
        return 2.0 * abs(g.a1) * g.standard_error

    def _allowance(self, uf: Floats, sd: Floats) -> Floats | None:
        """``2 b(k)`` for the innovations' samples (``sd`` their ``sigma(k)``), or None."""
        f = self.bias_factor
        if f == 0.0:
            return None
        bias: Floats = f * np.abs(uf[len(uf) - len(sd) :]) / sd
        return bias

    def _read(self, test: sequential.Cusum, z: Floats, e: Floats, bias: Floats | None) -> Floats:
        """The series ``test`` reads: ``e / sigma_e`` on the noise floor
        (:meth:`on_noise_floor`); with an allowance ``bias`` (:attr:`bias_factor`), ``z`` less
        it in the test's direction for a mean test and ``z / sqrt(1 + bias^2)`` for the
        variance increase; else ``z``."""
        if self.on_noise_floor(test):
            ze: Floats = e * (1.0 / math.sqrt(self.noise.sigma_w2))
            return ze
        if test.kind == "mean" and bias is not None:
            shifted: Floats = z - bias if test.sign > 0 else z + bias
            return shifted
        if test.sign > 0 and bias is not None:
            # the variance increase: the bias's square is in E e^2 too, 1 + (2 b)^2 in z units
            scaled: Floats = z / np.sqrt(1.0 + bias * bias)
            return scaled
        return z

    @property
    def reason(self) -> str:
        """Why the tests do not alarm ("" when :attr:`supported`)."""
        parts = [self.calibration.reason, "" if self.gain is None else self.gain.reason()]
        return "; ".join(p for p in parts if p)

    @classmethod
    def fit(
        cls,
        u: npt.ArrayLike,
        y: npt.ArrayLike,
        *,
        arl0: float,
        structure: Structure | dict[str, Any] | None = None,
        lags: int = 20,
        block: int = 500,
        max_delay: int = MAX_DELAY,
        seed: int = 0,
        score: bool = True,
        estimator: str = "diagonal",
        u0: float | None = None,
        y0: float | None = None,
        input_change: bool = False,
    ) -> InnovationMonitor:
        """Identify, estimate and calibrate on a training record.

        ``arl0`` is the combined mean run length between false alarms (samples): the four
        CUSUMs and the score test get ``N_TESTS * arl0`` each (without the score test,
        ``score=False``, the four CUSUMs get ``4 * arl0`` each). ``structure`` gives ``na, nb,
        nk`` and ``nd`` (a dict) instead of selecting them; ``u0``, ``y0`` the operating point
        (default the training means) and ``estimator`` the likelihood of ``core.estimation``.

        Raises ``ValueError`` with the reason when the record cannot identify the model.
        """
        u = np.asarray(u, float)
        y = np.asarray(y, float)
        if isinstance(structure, dict):
            structure = Structure(
                int(structure["na"]),
                int(structure["nb"]),
                int(structure["nk"]),
                int(structure["nd"]),
            )
        s = structure or select(u, y, max_delay=max_delay)
        try:
            model = identify_ararx(u, y, na=s.na, nb=s.nb, nk=s.nk, nd=s.nd, u0=u0, y0=y0)
        except UnstableNoiseModel as exc:
            # the raised order's GLS fit went to the stability limit: BIC's order, and the
            # structure says so (the record's slow load is then the calibration's to judge)
            short = s.bic_noise_order
            if short is None or short >= s.nd:
                raise
            model = identify_ararx(u, y, na=s.na, nb=s.nb, nk=s.nk, nd=short, u0=u0, y0=y0)
            refused = {"order": s.nd, "pole": round(exc.pole, 4)}
            s = replace(s, nd=short, criteria={**s.criteria, "noise_order_refused": refused})
        e = model.innovations(u, y)
        uf = whiten(model.d, u - model.arx.u0)
        skip = max(0, lags - model.arx.lag)
        noise = estimate(e[skip:], energy_input(uf, input_change), lags, estimator=estimator)
        var = _variance(noise, uf, lags, model, record=False, change=input_change)[skip:]
        changes = change_energy(uf, lags, model)[skip:]
        z = e[skip:] / np.sqrt(var)
        share = (N_TESTS if score else len(sequential.TESTS)) * arl0
        calib = cal.calibrate(
            z, share / len(sequential.TESTS), seed=seed, disturbance=_short_whitened(s, model, u, y)
        )
        test = ScoreTest.fit(model, u, y, block=block, arl0=share) if score else None
        return cls(
            s,
            model,
            noise,
            lags,
            calib,
            test,
            float(arl0),
            float(var.max()),
            input_change=input_change,
            gain=gain_of(model, u, y),
            change_max=float(changes.max()) if lags and len(changes) else math.inf,
        )

    def _filtered(self, u: npt.ArrayLike, y: npt.ArrayLike) -> tuple[Floats, Floats, Floats]:
        """``u_f``, ``y_f`` and the innovations: ``e = A(q) y_f - B(q) u_f``, since ``D``
        commutes with ``A`` and ``B`` (one filtering of each signal serves everything)."""
        arx = self.model.arx
        taps = np.r_[1.0, self.model.d]
        uf = fir(taps, np.asarray(u, float) - arx.u0)
        yf = fir(taps, np.asarray(y, float) - arx.y0)
        n, lag = len(yf), arx.lag
        e = fir(np.r_[1.0, arx.a], yf)[lag - len(arx.a) :]
        if arx.b:
            # B(q) q^-nk by its own taps on the delayed input: no products with the delay's zeros
            nb = len(arx.b)
            e -= fir(np.asarray(arx.b, float), uf[: n - arx.nk])[lag - arx.nk - nb + 1 :]
        assert len(e) == n - lag
        return uf, yf, e

    def _z(self, uf: Floats, e: Floats) -> Floats:
        z: Floats = e / np.sqrt(
            _variance(self.noise, uf, self.lags, self.model, change=self.input_change)
        )
        return z

    def outside(self, u: npt.ArrayLike) -> Flags:
        """For the samples ``k = model.lag ..``: whether the input is outside the training's
        range, where the CUSUMs hold (their increments are taken as 0): the variance law
        extrapolates beyond the largest value it took in training (the input's lagged energy),
        or the input changed by more than it did in training (:attr:`change_max`)."""
        uf = fir(np.r_[1.0, self.model.d], np.asarray(u, float) - self.model.arx.u0)
        var = _variance(self.noise, uf, self.lags, self.model, change=self.input_change)
        return self._outside(uf, var)

    def _outside(self, uf: Floats, var: Floats) -> Flags:
        """:meth:`outside` from ``u_f`` and the variance law on it."""
        out: Flags = var > self.variance_max
        if math.isfinite(self.change_max):
            out |= change_energy(uf, self.lags, self.model, record=True) > self.change_max
        return out

    def _held(self, s: Floats, outside: Flags | None) -> Floats:
        return np.where(outside, 0.0, s) if outside is not None and outside.any() else s

    def normalised(self, u: npt.ArrayLike, y: npt.ArrayLike) -> Floats:
        """``z(k)`` for the samples ``k = model.lag ..`` of a record."""
        uf, _, e = self._filtered(u, y)
        return self._z(uf, e)

    def readings(self, u: npt.ArrayLike, y: npt.ArrayLike) -> dict[str, Floats]:
        """For the samples ``k = model.lag ..`` of a record: the series each test's increments
        are of (``z``, or as :meth:`_read` gives it with the noise floor and the allowance)."""
        return self._readings(u, y)[0]

    def _readings(
        self, u: npt.ArrayLike, y: npt.ArrayLike
    ) -> tuple[dict[str, Floats], Flags | None, tuple[Floats, Floats, Floats]]:
        """:meth:`readings`, where the CUSUMs hold (None for nowhere) and ``(u_f, y_f, e)``."""
        uf, yf, e = self._filtered(u, y)
        # one variance law serves z and the training-range check
        var = _variance(self.noise, uf, self.lags, self.model, change=self.input_change)
        held = self._outside(uf, var) if self.hold_outside else None
        if held is not None and not held.any():
            held = None
        sd = np.sqrt(var, out=var)
        z = e / sd
        bias = self._allowance(uf, sd)
        reads = {t.name: self._read(t, z, e, bias) for t in self.calibration.tests}
        return reads, held, (uf, yf, e)

    def _score(self, uf: np.ndarray, yf: np.ndarray, e: np.ndarray) -> np.ndarray:
        assert self.score is not None  # only called when the score test was fitted
        return self.score.filtered_statistics(self.model, uf, yf, e)

    def alarms(self, u: npt.ArrayLike, y: npt.ArrayLike) -> dict[str, list[int]]:
        """Sample indices of each test's alarms over a record (a CUSUM restarts after each)."""
        reads, held, (uf, yf, e) = self._readings(u, y)
        lag = self.model.lag
        out = {
            t.name: [k + lag for k in t.alarms(reads[t.name], held=held)]
            for t in self.calibration.tests
        }
        if self.score is not None:
            b = self.score.block
            rejected = np.flatnonzero(self._score(uf, yf, e) > self.score.threshold)
            out["score"] = [int((i + 1) * b - 1 + lag) for i in rejected]
        return out

    def flags(self, u: npt.ArrayLike, y: Sequence[float] | Floats) -> dict[str, np.ndarray]:
        """Per sample, whether each test is in alarm: a CUSUM while above its threshold (no
        restart), the score test over the block after a rejecting block."""
        n = len(y)
        reads, held, (uf, yf, e) = self._readings(u, y)
        lag = self.model.lag
        out = {}
        for t in self.calibration.tests:
            f = np.zeros(n, bool)
            f[lag:] = sequential.cusum_path(self._held(t.increments(reads[t.name]), held)) > t.h
            out[t.name] = f
        if self.score is not None:
            f = np.zeros(n, bool)
            b = self.score.block
            for i in np.flatnonzero(self._score(uf, yf, e) > self.score.threshold):
                end = (i + 1) * b + lag
                f[end : end + b] = True
            out["score"] = f
        return out

    def params(self) -> dict[str, Any]:
        return {
            "structure": self.structure.as_dict(),
            "model": self.model.as_dict(),
            "noise": self.noise.as_dict(),
            "inflation": self.calibration.inflation,
            "thresholds": {t.name: t.h for t in self.calibration.tests},
            "score": None
            if self.score is None
            else {
                "block": self.score.block,
                "threshold": self.score.threshold,
                "dof": self.score.dof,
            },
            "supported": self.supported,
            "reason": self.reason,
            "gain": None if self.gain is None else self.gain.as_dict(),
            "variance_max": self.variance_max,
            "change_max": self.change_max,
            "hold_outside": self.hold_outside,
            "undermodelling_input": "change" if self.input_change else "level",
            "bias_factor": self.bias_factor,
        }

    def to_state(self) -> dict[str, Any]:
        """What the CUSUMs need to go on (no score test: a monitor fitted with
        ``score=False``), as plain data; :meth:`from_state` takes it back."""
        if self.score is not None:
            raise ValueError("a monitor with the score test has no plain state (yet)")
        c = self.calibration
        return {
            "structure": self.structure.as_dict(),
            "model": self.model.as_dict(),
            "noise": self.noise.as_dict(),
            "lags": self.lags,
            "arl0": self.arl0,
            "variance_max": self.variance_max,
            "change_max": self.change_max,
            "hold_outside": self.hold_outside,
            "undermodelling_input": "change" if self.input_change else "level",
            "gain": None if self.gain is None else self.gain.as_dict(),
            "tests": [
                [t.name, t.kind, t.sign, t.design, t.h, t.drift, t.spread, t.omega] for t in c.tests
            ],
            "inflation": dict(c.inflation),
            "mc_arl": dict(c.mc_arl),
            "supported": c.supported,
            "reason": c.reason,
            "worst_arl": c.worst_arl,
            "calibration": dict(c.params),
        }

    @classmethod
    def from_state(cls, d: dict[str, Any]) -> InnovationMonitor:
        s, m = d["structure"], d["model"]
        model = ArarxModel(
            ArxModel.from_dict(m), tuple(float(c) for c in m["d"]), float(m["sigma2"])
        )
        tests = tuple(
            sequential.Cusum(str(n), str(k), float(sg), float(dz), *map(float, rest))
            for n, k, sg, dz, *rest in d["tests"]
        )
        calib = cal.Calibration(
            tests,
            {str(k): float(v) for k, v in d["inflation"].items()},
            {str(k): float(v) for k, v in d["mc_arl"].items()},
            bool(d["supported"]),
            str(d["reason"]),
            float(d["worst_arl"]),
            dict(d["calibration"]),
        )
        structure = Structure(
            int(s["na"]), int(s["nb"]), int(s["nk"]), int(s["nd"]), dict(s["criteria"])
        )
        noise = NoiseEstimate.from_dict(d["noise"])
        return cls(
            structure,
            model,
            noise,
            int(d["lags"]),
            calib,
            None,
            float(d["arl0"]),
            float(d.get("variance_max", math.inf)),
            bool(d.get("hold_outside", True)),
            d.get("undermodelling_input", "level") == "change",
            None if d.get("gain") is None else Gain.from_dict(d["gain"]),
            float(d.get("change_max", math.inf)),
        )


def fir(taps: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``sum_i taps[i] x(k-i)`` for the samples with ``len(taps) - 1`` predecessors, by one
    convolution: :func:`~loopwatch.core.noise.whiten` (and ``model.equation_error``) in one
    pass, their sums in another order (equal to a few units in the last place)."""
    out: np.ndarray = np.convolve(x, taps)[len(taps) - 1 : len(x)]
    return out


def energy_input(uf: np.ndarray, change: bool) -> np.ndarray:
    """What the undermodelling term's lagged energy sums the squares of: ``u_f`` itself (the
    paper's law), or its change ``u_f(k) - u_f(k-1)`` (0 at the record's first), for an
    undermodelling with no static-gain error, ``G_delta(q) = (1 - q^-1) H(q)`` with ``H`` the
    random FIR (docs/method.md, "Excitation, and the input's change")."""
    return np.diff(uf, prepend=uf[:1]) if change else uf


def change_energy(uf: np.ndarray, lags: int, model: ArarxModel, record: bool = False) -> Floats:
    """``sum_{i=0..L-1} x(k-i)^2``, ``x`` the change of ``u_f`` (:func:`energy_input`), over
    the last ``L`` samples with this one, aligned with the innovations: how much the input
    changed lately, which :attr:`InnovationMonitor.change_max` bounds. A record pass
    (``record``) sums by short pieces, as the kernel's exact sums do."""
    x = energy_input(uf, True)
    xx = np.r_[x * x, 0.0]  # the sum for k is the lagged one of k + 1
    sums = (lagged_energy_by_pieces if record else lagged_energy)(xx, 1.0, lags)
    out: Floats = sums[1:][model.arx.lag :]
    return out


def _variance(
    noise: NoiseEstimate,
    uf: np.ndarray,
    lags: int,
    model: ArarxModel,
    record: bool = True,
    change: bool = False,
) -> np.ndarray:
    """``sigma_e2 + alpha * energy(x)`` aligned with the innovations, ``x`` the
    :func:`energy_input` of ``u_f``; a record pass (``record``) sums the energy by short
    pieces, a fit as its estimation did."""
    if lags == 0 or noise.alpha == 0.0:
        return np.full(len(uf) - model.arx.lag, noise.sigma_w2)
    x = energy_input(uf, change)
    energy = (lagged_energy_by_pieces if record else lagged_energy)(x * x, noise.lam, lags)
    # in the energy's own (fresh) buffer: the same two operations, no new arrays
    var = energy[model.arx.lag :]
    np.multiply(var, noise.alpha, out=var)
    var += noise.sigma_w2
    return var


def _short_whitened(structure: Structure, model: ArarxModel, u: Floats, y: Floats) -> Floats | None:
    """The equation error whitened by BIC's noise order, standardised, where the structure
    raised the order beyond it (:func:`~loopwatch.core.noise.select_noise_order`); else None.
    The calibration reads from it how slow the disturbance is (``calibrate``'s
    ``disturbance``)."""
    short = structure.bic_noise_order
    if short is None or short >= len(model.d):
        return None
    eps = model.arx.residuals(u, y)
    d, _ = fit_ar(eps, short)
    e = whiten(d, eps)
    sd = float(np.std(e))
    return e / sd if sd > 0 else None
