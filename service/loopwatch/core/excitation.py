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

In closed loop both can be far off. With the set point held, the input is the controller's
answer to the output's noise, and least squares reads the gain off that feedback through the
noise model; a noise model of the wrong shape then biases it. The benchmark's regulating loop
(a self-regulating process of gain 2) held at one set point for 10,000 samples read as an
integrating process, its rate claimed to 4 %, confirmed by the record's first half
(docs/method.md, "Closed-loop excitation"). Only the part of the input that the feedback does
not explain (set-point moves, manual moves) fixes the gain whatever the noise model is. So the
standard error is also taken as an instrumental variable's (:func:`external_excitation`;
Soderstrom and Stoica 1989, ch. 8; Gilson and Van den Hof 2005):
the instruments are the filtered regressors of the loop's closed-loop response to that part
alone, the model's ``B / A`` under the controller fitted on the record. They are uncorrelated
with the noise, so their covariance holds where the noise model does not; where the record has
no such part (the feedback explains the input to the arithmetic's rounding), the standard error
is infinite.
The loop is identified when the largest of the three standard errors is at most
:data:`MAX_GAIN_SE` of the gain:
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
from numpy.polynomial import polynomial as P
from scipy.signal import lfilter

from loopwatch.core.local import filtered_directions, score_directions
from loopwatch.core.noise import ArarxModel, whiten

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
#: the orders of the controller fitted by :func:`external_excitation`: room for a PID with a
#: filtered derivative (order 2) and a filtered measurement
CONTROLLER_ORDER = 4
#: the relative size below which the input's external part is rounding error (sqrt of the
#: machine epsilon, the usual tolerance of a least-squares residual)
NUMERICALLY_ZERO = float(np.sqrt(np.finfo(float).eps))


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
    #: the instrumental variable's standard error (:func:`external_excitation`), part of
    #: ``standard_error``; NaN where not computed
    external_se: float = math.nan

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
        retrain = "retrain over a record in which the set point moves"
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
        if self.kind != "undetermined" and math.isinf(self.external_se):
            return (
                f"the training record does not identify the process {what}: the loop's "
                "feedback explains all of its input (no set-point or manual move in the "
                "record), and feedback tells the gain only through the noise model; "
                f"{retrain}"
            )
        if self.kind == "static" and self.external_se >= self.standard_error:
            return (
                "the training record does not identify the process static gain: the part of "
                "the input that the loop's feedback does not explain (set-point moves, manual "
                f"moves) fixes it to {self.gain:.4g} +- {100 * self.relative_se:.0f} % (1 s.e.; "
                f"at most {100 * MAX_GAIN_SE:.0f} % is needed); the rest of the input answers "
                f"the output's own noise, and tells the gain only through the noise model; "
                f"{retrain}"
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
            "external_standard_error": None if math.isnan(self.external_se) else self.external_se,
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
            math.nan
            if d.get("external_standard_error") is None
            else float(d["external_standard_error"]),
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
        kind, c, weights = "static", 1.0, np.ones(na)
    else:
        # neither a steady state nor a drift: as an integrating process A(q) = (1 - q^-1) A'(q),
        # whose rate is B(1) / A'(1), with A'(1) = -sum_i i a_i
        kind, c, weights = "integrating", 0.0, -np.arange(1.0, na + 1.0)
        if float(weights @ np.asarray(arx.a)) <= 0.0:  # no integrator of a stable A'(q)
            return Gain("undetermined", math.nan, math.inf, a1, se_a1)
    gain, se, grad = _ratio(model, psi, e, gram, cov, c, weights)
    iv_cov = _instrumental_covariance(model, u, y, psi)
    external = (
        math.sqrt(max(float(grad @ iv_cov @ grad), 0.0))
        if np.all(np.isfinite(iv_cov))
        else math.inf
    )
    return replace(Gain(kind, gain, max(se, external), a1, se_a1), external_se=external)


def external_excitation(u: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The part ``x`` of the input that the loop's feedback does not explain, and the fitted
    controller ``(1 - F(q)) u = G(q) y + x`` as the polynomial pair ``(1 - F, G)``.

    ``F`` and ``G`` (lags 1..m and 0..m, m = :data:`CONTROLLER_ORDER`, with a constant) are the
    least-squares fit of ``u(t)`` on its own past and the output's present and past: a linear
    controller with a fixed set point is such a filter, so ``x`` is what moved its set point or
    bypassed it. In open loop the fit explains nothing and ``x`` is the input's own innovation.

    >>> rng = np.random.default_rng(3)
    >>> y = rng.normal(size=2000); r = np.repeat(rng.normal(size=20), 100)
    >>> u = np.zeros(2000)
    >>> for k in range(1, 2000):   # a PI controller: its set point's moves are all that is left
    ...     u[k] = u[k - 1] + 0.5 * (r[k] - y[k] - r[k - 1] + y[k - 1]) + 0.1 * (r[k] - y[k])
    >>> x, *_ = external_excitation(u, y)
    >>> bool(np.std(x) < 0.1 * np.std(u))
    True
    >>> x, *_ = external_excitation(rng.normal(size=2000), y)   # open loop: all of it
    >>> round(float(np.std(x)), 1)
    1.0
    """
    m, n = CONTROLLER_ORDER, len(u)
    cols = [np.ones(n - m)]
    cols += [u[m - i : n - i] for i in range(1, m + 1)]
    cols += [y[m - j : n - j] for j in range(m + 1)]
    reg = np.column_stack(cols)
    theta, *_ = np.linalg.lstsq(reg, u[m:], rcond=None)
    x = np.r_[np.zeros(m), u[m:] - reg @ theta]
    return x, np.r_[1.0, -theta[1 : m + 1]], theta[m + 1 :]


def _instrumental_covariance(
    model: ArarxModel, u: np.ndarray, y: np.ndarray, psi: np.ndarray
) -> np.ndarray:
    """The covariance of the basic instrumental-variable estimate of ``theta``,
    ``sigma_e2 (Z^T Psi)^-1 Z^T Z (Psi^T Z)^-1``, its instruments ``Z`` the filtered regressors
    of the closed loop's response to :func:`external_excitation` (an infinite one where there
    is none, or the response overflows)."""
    arx = model.arx
    x, one_minus_f, g = external_excitation(u - arx.u0, y - arx.y0)
    infinite = np.full((len(psi[0]),) * 2, math.inf)
    # an input that its feedback explains to the arithmetic's rounding has no external part
    # (what is left is rounding error, which scales with the signals and is no instrument)
    if np.linalg.norm(x) <= NUMERICALLY_ZERO * np.linalg.norm(u - arx.u0):
        return infinite
    a = np.r_[1.0, arx.a]
    b = np.r_[np.zeros(arx.nk), arx.b]
    # u = A x / (A (1 - F) - B G), y = B x / (the same); lag polynomials are numpy's ascending
    # power series in q^-1
    den = P.polysub(P.polymul(a, one_minus_f), P.polymul(b, g))
    if den[0] == 0.0:  # nk = 0 and a controller acting on y(t): an algebraic loop
        return infinite
    # any instruments uncorrelated with the noise are valid: a slightly unstable fitted loop
    # (an integrating controller's slow mode a hair outside) only weights the record's end
    with np.errstate(all="ignore"):
        ux, yx = lfilter(a, den, x), lfilter(b, den, x)
        z = filtered_directions(model, whiten(model.d, ux), whiten(model.d, yx))
        if not np.all(np.isfinite(z)):
            return infinite
        scale = np.max(np.abs(z), axis=0)
    z = z / np.where(scale > 0, scale, 1.0)
    try:
        inv = np.linalg.inv(z.T @ psi)
    except np.linalg.LinAlgError:
        return infinite
    cov: np.ndarray = model.sigma2 * inv @ (z.T @ z) @ inv.T
    return cov


def _ratio(
    model: ArarxModel,
    psi: np.ndarray,
    e: np.ndarray,
    gram: np.ndarray,
    cov: np.ndarray,
    c: float,
    w: np.ndarray,
) -> tuple[float, float, np.ndarray]:
    """``B(1) / (c + w . a)``, its standard error (the larger of the delta method's and the
    block jackknife's, :func:`_jackknife`) and its gradient in ``theta``."""
    arx = model.arx
    a, b1 = np.asarray(arx.a, float), float(sum(arx.b))
    den = c + float(w @ a)
    # d(B1/den) = dB1 / den - B1 dden / den^2
    grad = np.r_[-w * b1 / den**2, np.ones(len(arx.b)) / den]
    se = math.sqrt(max(float(grad @ cov @ grad), 0.0))
    return b1 / den, max(se, _jackknife(model, psi, e, gram, c, w)), grad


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
