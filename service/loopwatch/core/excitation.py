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
nor a drift), so its static gain is unknown (kind ``undetermined``): not identified either.
An integrating process, a level, always reads so: the ARARX model here has no integrator
(docs/method.md, "Excitation", says where that is weak).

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
#: the training record's blocks for the jackknife standard error of the gain (the usual ten)
JACKKNIFE_BLOCKS = 10


@dataclass(frozen=True, slots=True)
class Gain:
    """The model's static gain on its training record, and what fixes it."""

    #: ``static``, or ``undetermined`` (``A(1)`` within two standard errors of 0)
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

    @property
    def relative_se(self) -> float:
        """The standard error as a fraction of the gain (inf for a gain of 0)."""
        return self.standard_error / abs(self.gain) if self.gain != 0.0 else math.inf

    @property
    def settled(self) -> bool:
        """Whether the gain agrees with the earlier fit's (if any) within :data:`SETTLED`
        standard errors of their difference (taken as independent: the longer record's
        estimate contains the shorter's, so the bound is generous to a model that holds)."""
        bound = SETTLED * math.hypot(self.standard_error, self.earlier_se)
        return not math.isfinite(bound) or abs(self.gain - self.earlier) <= bound

    @property
    def identified(self) -> bool:
        """Whether the record fixes a static gain to :data:`MAX_GAIN_SE` (a NaN does not), one
        that has :attr:`settled` as the record grew."""
        return self.kind == "static" and self.relative_se <= MAX_GAIN_SE and self.settled

    def after(self, earlier: Gain) -> Gain:
        """This gain, fitted on a record whose first part gave ``earlier``."""
        return replace(self, earlier=earlier.gain, earlier_se=earlier.standard_error)

    def reason(self) -> str:
        """Why a loop whose gain is not identified does not alarm ("" when it is)."""
        if self.identified:
            return ""
        retrain = "retrain over a record in which the set point or the load moves"
        if self.kind == "static" and self.relative_se <= MAX_GAIN_SE:
            return (
                f"the process static gain moved from {self.earlier:.4g} +- "
                f"{self.earlier_se:.2g} to {self.gain:.4g} +- {self.standard_error:.2g} (1 s.e.) "
                f"as the training record grew, by more than {SETTLED:g} standard errors: the "
                "model does not hold over the record (a dead time or order the process does "
                f"not have, or an operating point that moved); {retrain}"
            )
        if self.kind == "undetermined":
            return (
                "the training record cannot tell a self-regulating process from an integrating "
                f"one: A(1) = {self.a1:.3g} +- {self.a1_standard_error:.2g} (1 s.e.), so its "
                f"static gain is unknown; {retrain} (an integrating process always reads so: "
                "use test.method window for it)"
            )
        return (
            f"the training record does not identify the process static gain: {self.gain:.4g} "
            f"+- {100 * self.relative_se:.0f} % (1 s.e.; at most {100 * MAX_GAIN_SE:.0f} % "
            f"is needed to tell a change of gain from the model's own error); {retrain}"
        )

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
        )


def gain_of(model: ArarxModel, u: np.ndarray, y: np.ndarray) -> Gain:
    """The static gain of ``model`` and its standard error on its training record."""
    arx = model.arx
    na, nb = len(arx.a), len(arx.b)
    a1, b1 = 1.0 + sum(arx.a), sum(arx.b)
    u, y = np.asarray(u, float), np.asarray(y, float)
    psi = score_directions(model, u, y)
    gram = psi.T @ psi
    try:
        cov = model.sigma2 * np.linalg.inv(gram)
    except np.linalg.LinAlgError:
        return Gain("undetermined", math.nan, math.inf, a1, math.inf)
    ones_a = np.r_[np.ones(na), np.zeros(nb)]
    se_a1 = math.sqrt(max(float(ones_a @ cov @ ones_a), 0.0))
    if abs(a1) <= 2.0 * se_a1:
        return Gain("undetermined", b1 / a1 if a1 else math.inf, math.inf, a1, se_a1)
    # d(B1/A1) = dB1 / A1 - B1 dA1 / A1^2
    grad = np.r_[np.zeros(na), np.ones(nb)] / a1 - ones_a * b1 / a1**2
    se = math.sqrt(max(float(grad @ cov @ grad), 0.0))
    se = max(se, _jackknife_se(model, psi, model.innovations(u, y), gram))
    return Gain("static", b1 / a1, se, a1, se_a1)


def _jackknife_se(model: ArarxModel, psi: np.ndarray, e: np.ndarray, gram: np.ndarray) -> float:
    """The block jackknife's standard error of ``B(1) / A(1)``: each of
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
        a1 = 1.0 + float(t[:na].sum())
        gains.append(float(t[na:].sum()) / a1 if a1 else math.inf)
    g = np.asarray(gains)
    if not np.all(np.isfinite(g)):
        return math.inf
    n = len(g)
    return math.sqrt((n - 1) / n * float(np.sum((g - g.mean()) ** 2)))
