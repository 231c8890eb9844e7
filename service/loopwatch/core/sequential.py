"""Sequential tests on normalised innovations: CUSUM with thresholds from a target ARL0.

The cumulative sum (Page 1954; Basseville and Nikiforov, *Detection of Abrupt Changes*, 1993,
sec. 2.2) of the log-likelihood-ratio increments ``s(k)`` of a change,
``g(k) = max(0, g(k-1) + s(k))``, alarms at ``g(k) > h`` and restarts at 0. The mean time
between false alarms (the average run length ARL0) follows from the increments' drift ``mu < 0``
and spread ``sigma`` under "no change" by Siegmund's corrected-diffusion approximation
(Siegmund 1985; Basseville and Nikiforov eq. 5.2.44):

    ``ARL(h) ~ (exp(-2 theta b) + 2 theta b - 1) / (2 theta^2)``,
    ``theta = mu / sigma``, ``b = h / sigma + 1.166``.

Three one-sided tests watch the innovations ``z ~ N(0, 1)``:

* ``mean_up`` / ``mean_down``: a mean shift of ``+-shift`` (``s = +-z - shift/2``);
* ``variance_up`` / ``variance_down``: the variance times ``ratio`` or ``1/ratio``
  (``s = -log(r)/2 + z^2 (1 - 1/r)/2``).

The false-alarm rates of the tests add, so a target ARL0 for the loop is split evenly between
them (:func:`design`).

No increment exceeds half its test's threshold (:data:`MAX_STEP`): from rest a single sample,
a spike of the measurement, cannot alarm alone. At the thresholds of a week at 1 s (about 13
and 25) it binds where ``|z|`` exceeds about 5 (the variance increase) or 13 (the mean): under
no change once in some 5 million samples, so the thresholds are designed without it.

>>> tests = design(arl0=10_000)
>>> [t.name for t in tests]
['mean_up', 'mean_down', 'variance_up', 'variance_down']
>>> round(tests[0].h, 2), round(siegmund_arl(tests[0].drift, tests[0].spread, tests[0].h))
(15.87, 40000)
>>> z = np.random.default_rng(0).normal(size=400_000)
>>> [len(alarms(t.increments(z), t.h)) for t in tests]   # about 10 each expected
[11, 9, 8, 10]
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from loopwatch.core.arrays import Floats

#: Siegmund's overshoot correction for a Gaussian random walk (-zeta(1/2) / sqrt(2 pi) * 2)
OVERSHOOT = 1.166
#: the largest increment, as a fraction of the threshold: from rest, no sample alarms alone
MAX_STEP = 0.5


def siegmund_arl(drift: float, spread: float, h: float, omega: float | None = None) -> float:
    """Average run length of ``g = max(0, g + s)`` to ``g > h``, increments of mean ``drift``
    and standard deviation (or long-run standard deviation) ``spread``.

    ``omega`` is the adjustment coefficient, the non-zero root of ``E exp(omega s) = 1``
    (``-2 drift / spread^2`` for Gaussian increments, the default; 1 for exact
    log-likelihood-ratio increments). In terms of it the approximation reads
    ``(exp(omega b) - omega b - 1) / (omega |drift|)`` with ``b = h + 1.166 spread``, which is
    Siegmund's formula for Gaussian increments and Wald's with an overshoot for the others.

    >>> round(siegmund_arl(-0.5, 1.0, 4.0))   # k = 0.5, h = 4: the exact value is 336
    338
    >>> round(siegmund_arl(0.0, 1.0, 4.0), 2)   # no drift: b^2
    26.69
    """
    if not spread > 0:
        raise ValueError(f"increment spread must be > 0, got {spread}")
    b = h + OVERSHOOT * spread
    if abs(drift) < 1e-12 * spread:
        return (b / spread) ** 2
    omega = -2.0 * drift / spread**2 if omega is None else omega
    x = omega * b
    if x > 700:
        return math.inf
    return (math.exp(x) - x - 1.0) / (omega * abs(drift))


def siegmund_threshold(
    arl0: float, drift: float, spread: float, omega: float | None = None
) -> float:
    """The threshold ``h`` whose :func:`siegmund_arl` is ``arl0`` (``drift < 0``)."""
    if not drift < 0:
        raise ValueError(f"a CUSUM needs a negative drift under no change, got {drift}")
    if not arl0 > 1:
        raise ValueError(f"arl0 must be > 1 sample, got {arl0}")

    def f(h: float) -> float:
        return math.log(siegmund_arl(drift, spread, h, omega)) - math.log(arl0)

    hi = spread
    while f(hi) < 0:
        hi *= 2.0
    return float(brentq(f, 0.0, hi, xtol=1e-10)) if f(0.0) < 0 else 0.0


@dataclass(frozen=True, slots=True)
class Cusum:
    """One one-sided CUSUM on normalised innovations: its increment law and threshold."""

    name: str
    kind: str  # "mean" or "variance"
    sign: float  # +1 for an increase, -1 for a decrease
    design: float  # the shift (mean) or the variance ratio (variance) it is optimal for
    h: float
    drift: float  # E s under no change
    spread: float  # the (long-run) standard deviation of s
    omega: float  # the adjustment coefficient used for h

    @property
    def cap(self) -> float:
        """The largest increment, :data:`MAX_STEP` times the threshold."""
        return MAX_STEP * self.h

    def increments(self, z: Floats) -> Floats:
        """The log-likelihood-ratio increments ``s(k)`` (up to a positive factor), at most
        :attr:`cap`."""
        if self.kind == "mean":
            s = self.sign * z - 0.5 * self.design
        else:
            r = self.design if self.sign > 0 else 1.0 / self.design
            s = -0.5 * math.log(r) + 0.5 * (1.0 - 1.0 / r) * z * z
        out: Floats = np.minimum(s, self.cap)
        return out

    def increments_into(self, z: Floats, out: Floats) -> Floats:
        """:meth:`increments` written into ``out`` (the same operations in the same order, so
        the same numbers), for the chunked scan of :func:`alarms_of`."""
        if self.kind == "mean":
            # z - c, and -c - z = -(z + c) = (-z) - c exactly: one pass each
            if self.sign > 0:
                np.subtract(z, 0.5 * self.design, out=out)
            else:
                np.subtract(-0.5 * self.design, z, out=out)
        else:
            r = self.design if self.sign > 0 else 1.0 / self.design
            np.multiply(z, 0.5 * (1.0 - 1.0 / r), out=out)
            out *= z
            out += -0.5 * math.log(r)
        return np.minimum(out, self.cap, out=out)

    def alarms(
        self, z: Floats, h: float | None = None, held: np.ndarray | None = None
    ) -> list[int]:
        """Indices where this test alarms over normalised innovations ``z`` (threshold ``h``,
        default its own), with the increments taken as 0 where ``held``: what
        :func:`alarms` gives on ``increments(z)``, without the whole record's increments."""

        def fill(start: int, stop: int, out: Floats) -> Floats:
            s = self.increments_into(z[start:stop], out)
            if held is not None:
                np.putmask(s, held[start:stop], 0.0)
            return s

        return _scan(len(z), fill, self.h if h is None else h)

    def arl(self, h: float | None = None) -> float:
        """Siegmund's ARL at ``h`` (default: this test's threshold)."""
        return siegmund_arl(self.drift, self.spread, self.h if h is None else h, self.omega)

    def with_threshold(self, h: float) -> Cusum:
        return Cusum(
            self.name,
            self.kind,
            self.sign,
            self.design,
            float(h),
            self.drift,
            self.spread,
            self.omega,
        )


def white_moments(kind: str, sign: float, design: float) -> tuple[float, float, float]:
    """Mean, standard deviation and adjustment coefficient of the increment, z i.i.d. N(0, 1).

    The increments are exact log-likelihood ratios (variance) or ``1/shift`` times one (mean),
    so the adjustment coefficient is 1 or ``shift``.
    """
    if kind == "mean":
        return -0.5 * design, 1.0, design
    r = design if sign > 0 else 1.0 / design
    c = 0.5 * (1.0 - 1.0 / r)
    return -0.5 * math.log(r) + c, abs(c) * math.sqrt(2.0), 1.0


TESTS = (
    ("mean_up", "mean", 1.0),
    ("mean_down", "mean", -1.0),
    ("variance_up", "variance", 1.0),
    ("variance_down", "variance", -1.0),
)


def design(
    arl0: float,
    *,
    shift: float = 0.5,
    ratio: float = 2.0,
    inflation: dict[str, float] | None = None,
) -> tuple[Cusum, ...]:
    """The four CUSUMs with thresholds for a combined ARL0 of ``arl0`` samples.

    ``inflation`` (by test name) is the ratio of the increments' long-run variance to their
    variance, measured on correlated training innovations (:mod:`loopwatch.core.calibration`):
    in the diffusion approximation it widens the spread and divides the adjustment coefficient.
    """
    if not shift > 0 or not ratio > 1:
        raise ValueError(f"need shift > 0 and ratio > 1, got {shift}, {ratio}")
    out = []
    for name, kind, sign in TESTS:
        par = shift if kind == "mean" else ratio
        mu, sd, om = white_moments(kind, sign, par)
        f = (inflation or {}).get(name, 1.0)
        if not f > 0:
            raise ValueError(f"inflation of {name} must be > 0, got {f}")
        sd, om = sd * math.sqrt(f), om / f
        h = siegmund_threshold(len(TESTS) * arl0, mu, sd, om)
        out.append(Cusum(name, kind, sign, par, h, mu, sd, om))
    return tuple(out)


def cusum_path(s: np.ndarray, g0: float = 0.0) -> np.ndarray:
    """``g(k) = max(0, g(k-1) + s(k))`` from ``g(-1) = g0`` without restarts, vectorised:
    with ``C(k) = g0 + s(0) + ... + s(k)``, ``g(k) = C(k) - min(0, min_{j <= k} C(j))``."""
    c = g0 + np.cumsum(s)
    return c - np.minimum(np.minimum.accumulate(c), 0.0)


def restarted(s: np.ndarray, g: float, h: float) -> tuple[np.ndarray, float, np.ndarray]:
    """The CUSUM of increments ``s`` from ``g``, restarting at 0 after each crossing of ``h``:
    its value at each sample before a restart, its value after the last (0 after a crossing
    there, ``g`` for no increments), and the crossings."""
    path = np.empty(len(s))
    crossed: list[int] = []
    start = 0
    while start < len(s):
        p = cusum_path(s[start:], g)
        over = p > h
        if not over.any():
            path[start:] = p
            return path, float(p[-1]), np.asarray(crossed, np.int64)
        k = int(over.argmax())
        path[start : start + k + 1] = p[: k + 1]
        crossed.append(start + k)
        start, g = start + k + 1, 0.0
    return path, g, np.asarray(crossed, np.int64)


def alarms(s: np.ndarray, h: float, block: int = 65536) -> list[int]:
    """Indices where a CUSUM of increments ``s`` with threshold ``h`` alarms; it restarts at 0.

    The record is scanned in chunks that start small after each alarm and double while none
    is found, so that frequent alarms do not cost a full chunk each.
    """
    s = np.asarray(s, float)
    return _scan(len(s), lambda start, stop, out: s[start:stop], h, block)


def _scan(
    n: int, fill: Callable[[int, int, Floats], Floats], h: float, block: int = 65536
) -> list[int]:
    """:func:`alarms` over increments that ``fill(start, stop, out)`` gives chunk by chunk
    (in ``out`` or a view of its own): each chunk is :func:`cusum_path`'s arithmetic in
    buffers reused across chunks, which stay in the cache; ``min(0, min_{j <= k} C(j))`` is one
    running minimum over the sums with a 0 in front, and a chunk whose largest ``g`` is below
    ``h`` is not searched."""
    out: list[int] = []
    start, g0, size = 0, 0.0, 256
    width = min(n, block)
    inc = np.empty(width)
    sums, low = np.zeros(width + 1), np.empty(width + 1)  # sums[0] stays 0
    while start < n:
        stop = min(n, start + size)
        w = stop - start
        c = sums[1 : w + 1]
        np.cumsum(fill(start, stop, inc[:w]), out=c)
        if g0 != 0.0:  # adding 0 changes no sum (but the sign of a zero)
            c += g0
        np.minimum.accumulate(sums[: w + 1], out=low[: w + 1])
        g = np.subtract(c, low[1 : w + 1], out=low[1 : w + 1])  # as cusum_path
        hit = int((g > h).argmax()) if g.max() > h else -1
        if hit >= 0:
            k = start + hit
            out.append(k)
            start, g0, size = k + 1, 0.0, 256
        else:
            start, g0, size = stop, float(g[w - 1]), min(2 * size, block)
    return out


def run_lengths(s: np.ndarray, h: float) -> np.ndarray:
    """Samples between successive alarms (the first counted from the start)."""
    a = np.asarray(alarms(s, h))
    return np.diff(np.r_[-1, a]) if len(a) else np.zeros(0, int)
