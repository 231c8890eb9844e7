"""Whether a training record identifies the process gain well enough to test for its change.

A loop in regulation whose set point hardly moved while it was trained has its process gain
fixed by little more than its disturbances. The model then predicts well at the operating
point it saw and is biased at the ones it did not: when the set point later moves, the
innovation's mean shifts by the gain's error times the move, and the mean and variance tests
take the model's own error for a change of the process (docs/method.md, "Excitation").

The gain's standard error comes from the least-squares covariance of the ARARX parameters,
``sigma_e2 (Psi^T Psi)^-1`` with ``Psi`` the score directions (the filtered regressors of
:mod:`loopwatch.core.local`), by the delta method, for the static gain ``K = B(1) / A(1)``.
That covariance holds only for the structure chosen: a record whose set point hardly moved can
select a wrong dead time or order and claim a gain known to a few percent that is wrong by half.
So the standard error is the larger of the delta method's and a block jackknife's
(:data:`JACKKNIFE_BLOCKS` contiguous blocks, each left out in turn, the estimate without it exact
at fixed ``D``), which does not assume the structure: a gain that rests on one block's step moves
when that block is left out.
The loop is identified when that standard error is at most :data:`MAX_GAIN_SE` of the gain:
a change of gain by 30 % (the smallest that docs/method.md's benchmark asks a test to catch)
is then three standard errors of the model's own error, so that a test can tell them apart.

A record whose ``A(1)`` is within two standard errors of 0 cannot tell a self-regulating
process from an integrating one (a loop held at one set point shows neither a steady state
nor a drift), so its static gain is unknown. It is then taken as an integrating process,
``A(q) = (1 - q^-1) A'(q)``, whose rate ``B(1) / A'(1)`` (kind ``integrating``) is checked as a
static gain is: a level reads so. A slow self-regulating process looks integrating over such a
record, and its rate is then what the record can tell. Where the rate cannot be formed
(``A'(1) <= 0``, or a singular covariance) the kind is ``undetermined``: not identified
(docs/method.md, "Integrating loops").

>>> import numpy as np
>>> from loopwatch.core.noise import identify_ararx
>>> rng = np.random.default_rng(0)
>>> def record(steps):
...     u = np.repeat(rng.normal(size=100) * steps, 50); y = np.zeros(5000)
...     for k in range(1, 5000):
...         y[k] = 0.9 * y[k - 1] + 0.2 * u[k - 1] + 0.05 * rng.normal()
...     return u, y
>>> u, y = record(1.0)
>>> g = gain_of(identify_ararx(u, y, na=1, nb=1, nk=1, nd=0), u, y)
>>> round(g.gain, 1), g.identified
(2.0, True)
>>> u, y = record(0.001)   # the input hardly moves
>>> gain_of(identify_ararx(u, y, na=1, nb=1, nk=1, nd=0), u, y).identified
False
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from loopwatch.core.local import score_directions
from loopwatch.core.noise import ArarxModel

#: the largest relative standard error of the gain with which the loop counts as identified
MAX_GAIN_SE = 0.1
#: the standard errors by which an extended record's gain may differ from its first part's
#: (the gain check's own three: a change of 30 % is three standard errors)
SETTLED = 3.0
#: how a reason names each kind of gain
_READS = {
    "static": "a self-regulating process",
    "integrating": "an integrating process",
    "undetermined": "neither a self-regulating nor an integrating process",
}
#: the training record's blocks for the jackknife standard error of the gain (the usual ten)
JACKKNIFE_BLOCKS = 10


@dataclass(frozen=True, slots=True)
class Gain:
    """The model's static gain on its training record, and what fixes it."""

    #: ``static``; ``integrating`` where ``A(1)`` is within two standard errors of 0 (``gain``
    #: is then the rate ``B(1) / A'(1)``, ``A(q) = (1 - q^-1) A'(q)``: output per input per
    #: sample); ``undetermined`` where neither form is estimable
    kind: str
    gain: float
    standard_error: float
    #: ``A(1)`` and its standard error: how far the model is from an integrator
    a1: float
    a1_standard_error: float
    #: the gain and standard error of the fit before, on the first part of this record (NaN:
    #: none; a training record that is extended, :meth:`after`)
    earlier: float = math.nan
    earlier_se: float = math.nan
    earlier_kind: str = ""

    @property
    def relative_se(self) -> float:
        """The standard error as a fraction of the gain (inf for a gain of 0)."""
        return self.standard_error / abs(self.gain) if self.gain != 0.0 else math.inf

    @property
    def settled(self) -> bool:
        """Whether the gain agrees with the earlier fit's (if any) within :data:`SETTLED`
        standard errors of their difference (taken as independent: the longer record's
        estimate contains the shorter's, so the bound is generous to a model that holds), and
        is of the same kind: a gain and a rate are not to be compared."""
        if self.earlier_kind and self.earlier_kind != self.kind:
            return False
        bound = SETTLED * math.hypot(self.standard_error, self.earlier_se)
        return not math.isfinite(bound) or abs(self.gain - self.earlier) <= bound

    @property
    def identified(self) -> bool:
        """Whether the record fixes the gain (a static gain, or an integrating process's rate)
        to :data:`MAX_GAIN_SE` (a NaN does not), one that has :attr:`settled` as the record
        grew. An integrating reading needs an earlier one to confirm it: a self-regulating
        process whose record hardly moved reads as integrating too, until a longer record
        shows its steady state."""
        if self.kind == "integrating" and self.earlier_kind != "integrating":
            return False
        return (
            self.kind in ("static", "integrating")
            and self.relative_se <= MAX_GAIN_SE
            and self.settled
        )

    def after(self, earlier: Gain) -> Gain:
        """This gain, fitted on a record whose first part gave ``earlier``."""
        return replace(
            self,
            earlier=earlier.gain,
            earlier_se=earlier.standard_error,
            earlier_kind=earlier.kind,
        )

    def reason(self) -> str:
        """Why a loop whose gain is not identified does not alarm ("" when it is)."""
        if self.identified:
            return ""
        retrain = "retrain over a record in which the set point or the load moves"
        what = "static gain" if self.kind == "static" else "rate as an integrating process"
        if self.earlier_kind and self.earlier_kind != self.kind:
            return (
                f"the training record read as {_READS[self.earlier_kind]} and, grown, reads as "
                f"{_READS[self.kind]}: the model does not hold over the record; {retrain}"
            )
        if self.kind == "integrating" and self.relative_se <= MAX_GAIN_SE and not self.earlier_kind:
            return (
                "the training record reads as an integrating process (A(1) = "
                f"{self.a1:.3g} +- {self.a1_standard_error:.2g}, 1 s.e.; rate {self.gain:.4g} +- "
                f"{100 * self.relative_se:.2g} %), which a longer record must confirm: a "
                "self-regulating process whose set point hardly moved reads so too"
            )
        if self.kind != "undetermined" and self.relative_se <= MAX_GAIN_SE:
            return (
                f"the process {what} moved from {self.earlier:.4g} +- {self.earlier_se:.2g} to "
                f"{self.gain:.4g} +- {self.standard_error:.2g} (1 s.e.) as the training record "
                f"grew, by more than {SETTLED:g} standard errors: the model does not hold over "
                "the record (a dead time or order the process does not have, or an operating "
                f"point that moved); {retrain}"
            )
        if self.kind == "static":
            return (
                f"the training record does not identify the process static gain: {self.gain:.4g} "
                f"+- {100 * self.relative_se:.0f} % (1 s.e.; at most {100 * MAX_GAIN_SE:.0f} % "
                f"is needed to tell a change of gain from the model's own error); {retrain}"
            )
        tell = (
            "the training record cannot tell a self-regulating process from an integrating "
            f"one: A(1) = {self.a1:.3g} +- {self.a1_standard_error:.2g} (1 s.e.)"
        )
        if self.kind == "integrating":
            return (
                f"{tell}, and its rate as an integrating one, {self.gain:.4g} "
                f"+- {100 * self.relative_se:.2g} % (1 s.e.; at most {100 * MAX_GAIN_SE:.0f} % is "
                f"needed), is not identified either; {retrain}"
            )
        return f"{tell}, and it has no integrating form either; {retrain}"

    def as_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "gain": self.gain,
            "standard_error": self.standard_error,
            "relative_se": self.relative_se,
            "a1": self.a1,
            "a1_standard_error": self.a1_standard_error,
            "earlier": None if math.isnan(self.earlier) else self.earlier,
            "earlier_standard_error": None if math.isnan(self.earlier_se) else self.earlier_se,
            "earlier_kind": self.earlier_kind or None,
            "identified": self.identified,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Gain:
        return cls(
            str(d["kind"]),
            float(d["gain"]),
            float(d["standard_error"]),
            float(d["a1"]),
            float(d["a1_standard_error"]),
            math.nan if d.get("earlier") is None else float(d["earlier"]),
            math.nan
            if d.get("earlier_standard_error") is None
            else float(d["earlier_standard_error"]),
            str(d.get("earlier_kind") or ""),
        )


def gain_of(model: ArarxModel, u: np.ndarray, y: np.ndarray) -> Gain:
    """The static gain of ``model`` and its standard error on its training record; or, where
    ``A(1)`` is within two standard errors of 0, its rate as an integrating process."""
    arx = model.arx
    na = len(arx.a)
    a1 = 1.0 + sum(arx.a)
    u, y = np.asarray(u, float), np.asarray(y, float)
    psi = score_directions(model, u, y)
    gram = psi.T @ psi
    try:
        cov = model.sigma2 * np.linalg.inv(gram)
    except np.linalg.LinAlgError:
        return Gain("undetermined", math.nan, math.inf, a1, math.inf)
    ones_a = np.r_[np.ones(na), np.zeros(len(arx.b))]
    se_a1 = math.sqrt(max(float(ones_a @ cov @ ones_a), 0.0))
    e = model.innovations(u, y)
    if abs(a1) > 2.0 * se_a1:
        return Gain("static", *_ratio(model, psi, e, gram, cov, 1.0, np.ones(na)), a1, se_a1)
    # neither a steady state nor a drift: as an integrating process A(q) = (1 - q^-1) A'(q),
    # whose rate is B(1) / A'(1), with A'(1) = -sum_i i a_i
    weights = -np.arange(1.0, na + 1.0)
    if float(weights @ np.asarray(arx.a)) <= 0.0:  # no integrator of a stable A'(q)
        return Gain("undetermined", math.nan, math.inf, a1, se_a1)
    return Gain("integrating", *_ratio(model, psi, e, gram, cov, 0.0, weights), a1, se_a1)


def _ratio(
    model: ArarxModel,
    psi: np.ndarray,
    e: np.ndarray,
    gram: np.ndarray,
    cov: np.ndarray,
    c: float,
    w: np.ndarray,
) -> tuple[float, float]:
    """``B(1) / (c + w . a)`` and its standard error: the larger of the delta method's and the
    block jackknife's (:func:`_jackknife`)."""
    arx = model.arx
    a, b1 = np.asarray(arx.a, float), float(sum(arx.b))
    den = c + float(w @ a)
    # d(B1/den) = dB1 / den - B1 dden / den^2
    grad = np.r_[-w * b1 / den**2, np.ones(len(arx.b)) / den]
    se = math.sqrt(max(float(grad @ cov @ grad), 0.0))
    return b1 / den, max(se, _jackknife(model, psi, e, gram, c, w))


def _jackknife(
    model: ArarxModel, psi: np.ndarray, e: np.ndarray, gram: np.ndarray, c: float, w: np.ndarray
) -> float:
    """The block jackknife's standard error of ``B(1) / (c + w . a)``: each of
    :data:`JACKKNIFE_BLOCKS` contiguous blocks left out in turn, the least-squares estimate
    without it ``theta - (Psi^T Psi - Psi_j^T Psi_j)^-1 Psi_j^T e_j`` (exact at fixed ``D``;
    ``psi = -de/dtheta``)."""
    arx = model.arx
    na = len(arx.a)
    theta = np.r_[arx.a, arx.b]
    edges = np.linspace(0, len(e), JACKKNIFE_BLOCKS + 1).astype(int)
    gains = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        pj = psi[lo:hi]
        try:
            t = theta - np.linalg.solve(gram - pj.T @ pj, pj.T @ e[lo:hi])
        except np.linalg.LinAlgError:
            return math.inf
        den = c + float(w @ t[:na])
        gains.append(float(t[na:].sum()) / den if den else math.inf)
    g = np.asarray(gains)
    if not np.all(np.isfinite(g)):
        return math.inf
    n = len(g)
    return math.sqrt((n - 1) / n * float(np.sum((g - g.mean()) ** 2)))
