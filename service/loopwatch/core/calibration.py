"""Calibration of the sequential tests on finite, correlated training innovations.

Siegmund's approximation (:mod:`loopwatch.core.sequential`) assumes i.i.d. increments. The
training innovations of a real loop are only approximately white: the undermodelling leaves
bursts after set-point steps, so ``z^2`` is correlated. Two corrections, both from the training
record only:

1. the **long-run variance** of each CUSUM's increments (Bartlett-weighted autocovariances)
   replaces their variance in the diffusion approximation where it is the larger (their ratio
   is the ``inflation``, at least 1). Its bandwidth is at least the CUSUM's excursion to its
   threshold, ``h / |drift|`` samples (:func:`excursion_inflation`): a slow disturbance that
   the noise model leaves in the innovations correlates them over hundreds of samples, and the
   test sums them over that long;
2. a **moving-block bootstrap** of the training innovations (Kuensch 1989), in blocks as long
   as that bandwidth, simulates run lengths at a threshold whose ARL the simulation can measure
   (the target divided by ``MC_FACTOR``), and the threshold is moved to the target along the
   approximation's slope ``d log ARL / dh = omega``. The simulation stops at ``MC_MAX_ALARMS``
   alarms, whose mean spacing is then the ARL: innovations that cross every few dozen samples
   cost no more.

Both are estimates from a finite record, and each threshold is raised by what keeps its ARL at
the target when the innovation variance that normalises ``z`` and the inflation are each one
standard error larger than their training estimates (:func:`inflation_se`: the Bartlett
estimate's own error, large at the bandwidths a slow disturbance needs). A training record too
short for the target says so (:attr:`Calibration.supported` False, with the reason): when an
error of two standard errors of both would bring the ARL below ``arl0 / SUPPORT_FACTOR`` the
record cannot support the target. Nor can a record that holds fewer than 20 of a test's
excursions (the bandwidth's bound, ``n / 20``).

>>> rng = np.random.default_rng(3)
>>> e = rng.normal(size=6000)
>>> z = (e + 0.5 * np.r_[0.0, e[:-1]]) / np.sqrt(1.25)   # still correlated: an MA(1)
>>> cal = calibrate(z, arl0=20_000, seed=0)
>>> cal.supported, round(cal.inflation["mean_up"], 1)
(True, 1.4)
>>> [round(t.h, 1) for t in cal.tests]
[30.1, 29.3, 11.3, 10.4]
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import brentq

from loopwatch.core import sequential
from loopwatch.core.arrays import Floats

#: the bootstrap measures the ARL at the target divided by this (enough alarms to count)
MC_FACTOR = 100.0
#: bootstrap samples per expected alarm at the reduced target
MC_ALARMS = 60
#: the bootstrap stops at this many alarms: its ARL is then their mean spacing (an inverse
#: sample), known to about 3 %, and a loop whose innovations cross often costs no more
MC_MAX_ALARMS = 1000
#: a record supports ARL0 if a 2-standard-error variance error keeps ARL >= arl0 / this
SUPPORT_FACTOR = 10.0


def default_lag(n: int) -> int:
    """The Bartlett bandwidth of :func:`long_run_variance` for ``n`` samples."""
    return max(10, min(n // 20, int(4 * n ** (1 / 3))))


def inflation_se(bandwidth: int, n: int) -> float:
    """The relative standard error of a Bartlett long-run variance at ``bandwidth`` from ``n``
    samples, ``sqrt(4 m / 3 n)``: a lag-window spectral estimate at frequency 0 has the variance
    ``2 (m / n) f(0)^2`` times the window's ``int k^2 = 2 / 3`` (Priestley 1981, sec. 6.2.4;
    Andrews 1991).

    >>> round(inflation_se(68, 5000), 3), round(inflation_se(250, 5000), 3)
    (0.135, 0.258)
    """
    return math.sqrt(4.0 * bandwidth / (3.0 * n))


def long_run_variance(x: np.ndarray, max_lag: int | None = None) -> float:
    """``sum_{|j| < m} (1 - |j|/m) c(j)``, the Bartlett estimate of ``n var(mean x)``: ``1/m``
    times the variance of a sum of ``m = max_lag`` consecutive samples.

    >>> e = np.random.default_rng(0).normal(size=100_000)
    >>> round(long_run_variance(e + np.r_[0.0, e[:-1]]), 1)   # (1 + 1)^2 = 4, to sampling error
    4.2
    """
    x = np.asarray(x, float) - np.mean(x)
    n = len(x)
    m = max_lag if max_lag is not None else default_lag(n)
    m = min(m, n - 1)
    spec = np.fft.rfft(x, 2 * n)
    acov = np.fft.irfft(spec * np.conj(spec))[:m] / n
    w = 1.0 - np.arange(m) / m
    return float(acov[0] + 2.0 * np.sum(w[1:] * acov[1:]))


def excursion_inflation(
    s: np.ndarray, white: sequential.Cusum, share: float
) -> tuple[float, int, int]:
    """The inflation of a CUSUM's increments ``s`` (their long-run variance over their variance,
    at least 1), the bandwidth it is measured at and the excursion it should cover, for a test
    of ARL ``share``.

    Under no change the statistic reaches its threshold ``h`` most likely in an excursion of
    about ``h / |drift|`` samples (the optimal path of a Brownian motion with drift), so the
    variance that sets the run length is that of the increments' sums over that many samples:
    the Bartlett estimate with that bandwidth. ``h`` depends on the inflation, so the bandwidth
    grows from :func:`default_lag` until it covers the excursion of the threshold it gives, up
    to ``n / 20`` samples (a longer one is estimated from too few such sums: an excursion longer
    than the bandwidth says that the record is too short for the test).
    """
    n, var = len(s), float(np.var(s))
    m = default_lag(n)
    cap = max(m, n // 20)
    while True:
        f = max(long_run_variance(s, m) / var, 1.0) if var > 0 else 1.0
        h = sequential.siegmund_threshold(
            share, white.drift, white.spread * math.sqrt(f), white.omega / f
        )
        need = math.ceil(h / -white.drift)
        if min(need, cap) <= m:
            return f, m, need
        m = min(need, cap)


def block_starts(size: int, n: int, block: int, rng: np.random.Generator) -> np.ndarray:
    """Where each block of an ``n``-sample moving-block bootstrap of ``size`` samples starts."""
    if not 1 <= block <= size:
        raise ValueError(f"block length must be in [1, {size}], got {block}")
    return rng.integers(0, size - block + 1, size=-(-n // block))


def block_bootstrap(x: np.ndarray, n: int, block: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` samples made of random blocks of ``block`` consecutive samples of ``x``."""
    starts = block_starts(len(x), n, block, rng)
    # rows of a strided view: a copy per block instead of a gather per sample
    out: Floats = np.lib.stride_tricks.sliding_window_view(x, block)[starts].ravel()[:n]
    return out


def bootstrap_alarms(
    s: np.ndarray,
    starts: np.ndarray,
    block: int,
    n: int,
    h: float,
    chunk: int = 1024,
    limit: int | None = None,
) -> list[int]:
    """:func:`sequential.alarms` of the block bootstrap of increments ``s`` (``starts`` from
    :func:`block_starts`, ``n`` samples) at threshold ``h``, without forming the sample; only
    the first ``limit`` of them when it is given.

    Over a block the CUSUM maps its entry ``g <= h`` to ``max(g + S, R)`` and peaks at
    ``max(g + P, Q)``: with ``p`` the partial sums of ``s`` over the block's ``block + 1``
    points (``p[0] = 0``), ``S`` is its last, ``P`` its largest, ``R`` the last minus the
    smallest and ``Q`` the largest rise ``max_{a <= b} p[b] - p[a]`` (the end and the peak of
    a CUSUM started at 0 there). These come from the record's partial sums for every start at
    once, and only a block whose peak exceeds ``h`` is scanned sample by sample. Their rounding
    differs from the sample-wise scan's (by about 1e-12): an alarm moves only where ``g`` comes
    that close to ``h``.
    """
    s = np.asarray(s, float)
    p = np.concatenate(([0.0], np.cumsum(s)))
    top, low, rise = _window_extrema(p, block + 1)
    first = p[: len(top)]
    full = n // block
    b = starts[:full]
    # per block of the sample, in the sample's order
    total, peak_sum = p[b + block] - first[b], top[b] - first[b]
    end0, peak0 = p[b + block] - low[b], rise[b]
    out: list[int] = []
    g, i, size, last = 0.0, 0, 256, 0
    while i < full:
        j = min(full, i + size)
        sums = np.cumsum(total[i:j])
        # g at each block's end: T + max(g, running max of R - T), T the chunk's partial sums
        ends = sums + np.maximum.accumulate(np.maximum(end0[i:j] - sums, g))
        entry = np.concatenate(([g], ends[:-1]))
        over = np.maximum(entry + peak_sum[i:j], peak0[i:j]) > h
        if over.any():
            k = i + int(over.argmax())
            at = int(b[k])
            g = _scan_block(s[at : at + block], float(entry[k - i]), h, k * block, out)
            if limit is not None and len(out) >= limit:
                return out[:limit]
            # the next chunk about as long as the last gap between alarms
            i, size, last = k + 1, min(max(8, k - last), chunk), k
        else:
            g, i, size = float(ends[-1]), j, min(2 * size, chunk)
    if n > full * block:
        at = int(starts[full])
        _scan_block(s[at : at + n - full * block], g, h, full * block, out)
    return out if limit is None else out[:limit]


def _window_extrema(p: np.ndarray, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every ``w`` consecutive values of ``p``: their largest, their smallest and their
    largest rise ``max_{a <= b} p[b] - p[a]``, by doubling windows (``log2 w`` passes) joined
    left to right over the binary digits of ``w``."""
    levels = [(p, p, np.zeros(len(p)))]
    while 2 ** len(levels) <= w:
        mx, mn, du = levels[-1]
        half = 2 ** (len(levels) - 1)
        levels.append(
            (
                np.maximum(mx[:-half], mx[half:]),
                np.minimum(mn[:-half], mn[half:]),
                np.maximum(np.maximum(du[:-half], du[half:]), mx[half:] - mn[:-half]),
            )
        )
    count = len(p) - w + 1
    out: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    at = 0
    for k in range(len(levels) - 1, -1, -1):
        if not w >> k & 1:
            continue
        mx, mn, du = (x[at : at + count] for x in levels[k])
        if out is None:
            out = (mx, mn, du)
        else:
            omx, omn, odu = out
            out = (
                np.maximum(omx, mx),
                np.minimum(omn, mn),
                np.maximum(np.maximum(odu, du), mx - omn),
            )
        at += 1 << k
    assert out is not None
    return out


def _scan_block(s: np.ndarray, g: float, h: float, offset: int, out: list[int]) -> float:
    """The CUSUM over ``s`` from ``g``, restarting after each alarm (appended to ``out`` as
    ``offset + index``); returns ``g`` at the end."""
    _, g, crossed = sequential.restarted(s, g, h)
    out.extend(offset + int(k) for k in crossed)
    return g


@dataclass(frozen=True)
class Calibration:
    """Thresholds of the sequential tests and what the training record said about them."""

    tests: tuple[sequential.Cusum, ...]
    inflation: dict[str, float]
    mc_arl: dict[str, float]  # bootstrap ARL at the reduced threshold, per test
    supported: bool
    reason: str = ""
    worst_arl: float = math.inf
    params: dict[str, Any] = field(default_factory=dict)


def calibrate(
    z: np.ndarray,
    arl0: float,
    *,
    shift: float = 0.5,
    ratio: float = 2.0,
    block: int | None = None,
    seed: int = 0,
    disturbance: np.ndarray | None = None,
) -> Calibration:
    """Thresholds for a combined ARL0 of ``arl0`` from normalised training innovations ``z``.

    ``disturbance``: the equation error whitened by a short noise model (BIC's order, where a
    longer one whitens ``z``), standardised. What is left in it says how slow the disturbance
    is, and a long noise model's estimate whitens the disturbance only as far as the record
    shows it: where the mean CUSUMs' excursions on it are longer than ``n / 20`` samples, the
    record is too short for the disturbance (``docs/method.md``, "Slow loads: the noise
    order").

    Each threshold is the largest of: Siegmund's with the long-run variance, the bootstrap's
    (the simulation only ever raises a threshold: with few simulated alarms it cannot lower one
    safely), each then raised by what keeps the ARL at its target when the innovation variance
    and the inflation are each one standard error larger than their training estimates.
    """
    z = np.asarray(z, float)
    n = len(z)
    if n < 200:
        raise ValueError(f"{n} training innovations are too few to calibrate the tests (need 200)")
    if not np.all(np.isfinite(z)):
        raise ValueError("training innovations are not finite")
    white = sequential.design(arl0, shift=shift, ratio=ratio)
    share = len(white) * arl0
    inflation, lags, uncovered = {}, {}, {}
    for t in white:
        # at least 1: a CUSUM held at 0 makes its short excursions with the increments' own
        # variance, which a negative correlation (a long-run variance below it) does not reduce
        inflation[t.name], lags[t.name], need = excursion_inflation(t.increments(z), t, share)
        if need > lags[t.name]:
            uncovered[t.name] = need
    slow, shown_n = {}, n
    if disturbance is not None:
        shown: Floats = np.asarray(disturbance, float)
        shown_n = len(shown)
        for t in white:
            if t.kind == "mean":
                _, lag, need = excursion_inflation(t.increments(shown), t, share)
                if need > lag:
                    slow[t.name] = (need, lag)
    tests = sequential.design(arl0, shift=shift, ratio=ratio, inflation=inflation)
    # blocks as long as the longest excursion, so that the bootstrap keeps its correlation
    block = block or max(20, int(round(n ** (1 / 3))) * 4, *lags.values())
    rng = np.random.default_rng(seed)
    m = int(MC_ALARMS * share / MC_FACTOR)
    starts = block_starts(n, m, min(block, n), rng)
    # the variance that normalises z is estimated: its standard error from the z^2 correlation
    tau = long_run_variance(z * z) / max(float(np.var(z * z)), 1e-12)
    se = math.sqrt(2.0 * max(tau, 1.0) / n)
    out, mc = [], {}
    # the inflation is estimated too: its error is the Bartlett estimate's at its bandwidth
    rse = {name: inflation_se(lag, n) for name, lag in lags.items()}
    for t in tests:
        h1 = sequential.siegmund_threshold(share / MC_FACTOR, t.drift, t.spread, t.omega)
        hits = bootstrap_alarms(t.increments(z), starts, min(block, n), m, h1, limit=MC_MAX_ALARMS)
        # all m samples, or up to the last alarm counted
        arl1 = m / max(len(hits), 0.5) if len(hits) < MC_MAX_ALARMS else (hits[-1] + 1) / len(hits)
        mc[t.name] = arl1
        h = max(t.h, h1 + (math.log(share) - math.log(arl1)) / t.omega)
        robust = sequential.siegmund_threshold(share, *moments_at(t, 1.0 + se, 1.0 + rse[t.name]))
        out.append(t.with_threshold(h + max(robust - t.h, 0.0)))
    tests = tuple(out)
    worst = 1.0 / sum(1.0 / _arl_at(t, 1.0 + 2.0 * se, 1.0 + 2.0 * rse[t.name]) for t in tests)
    reasons = []
    if worst < arl0 / SUPPORT_FACTOR:
        reasons.append(
            f"{n} training samples cannot support arl0={arl0:g}: the innovation variance is known to "
            f"+-{100 * se:.1f} % and the inflation to +-{100 * max(rse.values()):.0f} % (1 s.e.), "
            f"and 2 s.e. too low would give an ARL of {worst:.0f} samples"
        )
    if uncovered:
        name, need = max(uncovered.items(), key=lambda item: item[1])
        reasons.append(
            f"{n} training samples are too few for the innovations' correlation: the {name} "
            f"CUSUM's excursions last about {need} samples, and {n} samples measure their "
            f"variance over {lags[name]} at most"
        )
    if slow:
        name, (need, lag) = max(slow.items(), key=lambda item: item[1][0])
        reasons.append(
            f"{shown_n} training samples are too few for the load disturbance: where a short "
            f"noise model leaves it, the {name} "
            f"CUSUM's excursions last about {need} samples, and the record measures their "
            f"variance over {lag} at most"
        )
    supported, reason = not reasons, "; ".join(reasons)
    return Calibration(
        tests,
        inflation,
        mc,
        supported,
        reason,
        worst,
        {
            "block": block,
            "bootstrap_samples": m,
            "variance_se": se,
            "bandwidth": lags,
            "inflation_se": rse,
            "disturbance_excursion": {name: need for name, (need, _) in slow.items()},
        },
    )


def moments_at(
    t: sequential.Cusum, factor: float, inflation: float = 1.0
) -> tuple[float, float, float]:
    """Drift, spread and adjustment coefficient of a test's increments when the innovations'
    variance is ``factor`` times the one they were normalised by and their inflation
    ``inflation`` times the one measured."""
    if inflation != 1.0:
        drift, spread, omega = moments_at(t, factor)
        return drift, spread * math.sqrt(inflation), omega / inflation
    f_corr = (t.spread / sequential.white_moments(t.kind, t.sign, t.design)[1]) ** 2
    if t.kind == "mean":
        return t.drift, t.spread * math.sqrt(factor), t.omega / factor
    r = t.design if t.sign > 0 else 1.0 / t.design
    a, c = -0.5 * math.log(r), 0.5 * (1.0 - 1.0 / r)
    drift = a + c * factor
    if drift >= 0:
        return drift, t.spread * factor, math.nan

    # E exp(w (a + c z^2)) = exp(w a) (1 - 2 w c f)^(-1/2) = 1, z ~ N(0, f), w != 0
    def g(w: float) -> float:
        return w * a - 0.5 * math.log(1.0 - 2.0 * w * c * factor)

    edge = 1.0 / (2.0 * c * factor) if c > 0 else math.inf
    lo, hi = 1e-6, min(edge * (1 - 1e-12), 1e3)
    omega = float(brentq(g, lo, hi)) if g(lo) * g(hi) < 0 else -2.0 * drift / (t.spread**2)
    return drift, t.spread * factor, omega / f_corr


def _arl_at(t: sequential.Cusum, factor: float, inflation: float = 1.0) -> float:
    """Siegmund's ARL of a test at its threshold when the innovation variance is ``factor`` and
    the inflation ``inflation`` times the estimates (:func:`moments_at`)."""
    drift, spread, omega = moments_at(t, factor, inflation)
    if drift >= 0:
        # no negative drift left: the statistic climbs to h at about the drift's pace
        return t.h / max(drift, 1e-12)
    return sequential.siegmund_arl(drift, spread, t.h, omega)
