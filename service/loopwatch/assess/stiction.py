"""Valve stiction: four methods and their combined verdict.

- :func:`bicoherence_test`: Choudhury, Shah and Thornhill (2004), *Diagnosis of poor
  control-loop performance using higher-order statistics*, Automatica 40. A linear loop driven
  by Gaussian noise has a flat squared bicoherence; a stick-slip limit cycle couples the phases
  of its harmonics. Non-Gaussianity index ``NGI = mean(bic2) - c_a / (2K)`` (``K`` segments,
  ``c_a`` the 95 % point of chi-squared with 2 degrees of freedom) and non-linearity index
  ``NLI = max(bic2) - (mean(bic2) + 2 std(bic2))``; the error is nonlinear when
  ``NGI > 0.001`` and ``NLI > 0.01`` (the book's thresholds, Choudhury et al. 2008).
- :func:`cross_correlation_test`: Horch (1999), *A simple method for detection of stiction in
  control valves*, Control Eng. Practice 7. In a self-regulating loop a sticking valve puts
  the controller output ``u`` and the measurement ``y`` a quarter period apart, so their
  cross-correlation is odd; a linear oscillation (tuning, disturbance through the loop at its
  crossover) keeps them in or out of phase, an even function. The figure is the asymmetry
  ``(tau_r + tau_l) / (tau_r - tau_l)`` of the first zero crossings on either side of lag 0,
  which is ``2 |phase| / pi``; stiction when it exceeds 0.5 (the phase nearer 90 degrees than
  0 or 180).
- :func:`curve_fit_test`: He, Wang, Pottmann and Qin (2007), *A curve fitting method for
  detecting valve stiction in oscillating control loops*, Ind. Eng. Chem. Res. 46. A PI
  controller integrates the error while the valve sticks, so ``u`` ramps: each half cycle of
  ``u`` is fitted by a triangle and by a sinusoid with the same freedom (peak position,
  amplitude, offset); ``SI = MSE_sin / (MSE_sin + MSE_tri)``, stiction above 0.6, none below
  0.4, undetermined between.

- :func:`qualitative_shape_test`: after Yamashita (2006), *An automatic method for detection of
  valve stiction in process control loops*, Control Eng. Practice 14. In a flow loop the
  measurement stands for the valve's position; a sticking valve leaves it still while the
  controller output moves. Each sample's movement over :data:`QS_LAG` samples is a symbol,
  increasing, decreasing or steady (within :data:`QS_BAND` noise standard deviations), for
  ``u`` and for ``y``; Yamashita's index ``rho_1 = (tau_IS + tau_DS) / (tau - tau_SS)`` is the
  share of the samples where something moves in which ``u`` moves and ``y`` does not. Defined
  without a limit cycle. The lag, the band and the threshold were fixed on the simulated
  cases (development seeds 100-139, not the benchmark's), not taken from the paper, whose
  symbolisation differs.

The combined verdict (:func:`combine`): when the loop oscillates, stiction when at least two of
the three limit-cycle methods (bicoherence, cross-correlation, curve fit) say so; when it does
not, the two shape methods have no verdict by definition, and the qualitative shape decides
(the bicoherence detects a non-linearity, not a valve: Choudhury et al. diagnose stiction only
with a second, shape step).

>>> rng = np.random.default_rng(0)
>>> k = np.arange(3600)
>>> ramp = 2.0 * np.abs(((k / 100.0) % 1.0) - 0.5) - 0.5  # a triangle, period 100
>>> curve_fit_test(ramp + 0.01 * rng.standard_normal(3600), 100.0)["verdict"]
True
>>> curve_fit_test(np.sin(2 * np.pi * k / 100.0), 100.0)["verdict"]
False
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy import sparse, stats

from .signals import Unassessable, cross_correlation, zero_crossings

# -- bicoherence -------------------------------------------------------------------------------

#: Choudhury's thresholds on the non-Gaussianity and non-linearity indices
NGI_THRESHOLD = 0.001
NLI_THRESHOLD = 0.01
#: significance of the bicoherence's critical value
BICOHERENCE_ALPHA = 0.05
#: segment length (FFT size) for records of at least LONG_RECORD samples, and below it
SEGMENT_LONG, SEGMENT_SHORT, LONG_RECORD = 128, 64, 2048
#: fewest segments (50 % overlap) for a bicoherence estimate
MIN_SEGMENTS = 8
#: added to the bicoherence's denominator, relative to its mean: bins without power would
#: otherwise give spurious values near 1 (Choudhury's conditioning)
CONDITIONING = 1e-3
#: the 95 % point of chi-squared with 2 degrees of freedom (once: scipy's ppf is slow to call)
_CHI2_CRITICAL = float(stats.chi2.ppf(1.0 - BICOHERENCE_ALPHA, 2))


@lru_cache(maxsize=4)
def _bifrequencies(segment: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Hann window and the principal domain's bifrequencies ``(f1, f2)``, ``f2 <= f1``."""
    half = segment // 2
    f1, f2 = np.meshgrid(np.arange(1, half), np.arange(1, half), indexing="ij")
    keep = (f2 <= f1) & (f1 + f2 <= half)
    out = np.hanning(segment), f1[keep], f2[keep]
    for a in out:
        a.flags.writeable = False  # shared by every call through the cache
    return out


def bicoherence(x: np.ndarray, segment: int) -> tuple[np.ndarray, int]:
    """Squared bicoherence over the principal domain (DC excluded) and the number of segments.

    Direct estimate: Hann-windowed segments of ``segment`` samples overlapping by half.
    """
    step = half = segment // 2
    k = (len(x) - segment) // step + 1
    if k < MIN_SEGMENTS:
        raise Unassessable(
            f"{len(x)} samples give {max(k, 0)} bicoherence segments of "
            f"{segment}, at least {MIN_SEGMENTS} needed"
        )
    window, i, j = _bifrequencies(segment)
    seg = np.lib.stride_tricks.sliding_window_view(x, segment)[::step][:k]
    seg = (seg - seg.mean(axis=1, keepdims=True)) * window
    spec = np.fft.rfft(seg, axis=1).T.copy()  # one row a frequency, one column a segment
    power = spec.real**2 + spec.imag**2
    # sum over segments of X(f1) X(f2) conj X(f1 + f2), one f2 at a time: contiguous slices
    # and a product with a vector instead of gathering every bifrequency's segments
    triple = np.empty((half + 1, half + 1), dtype=complex)
    for f in range(1, half // 2 + 1):
        lo, hi = f, half - f + 1
        triple[lo:hi, f] = (spec[lo:hi] * np.conj(spec[lo + f : hi + f])) @ spec[f]
    mean = triple[i, j] / k
    num = mean.real**2 + mean.imag**2
    den = (power @ power.T)[i, j] / k * np.mean(power, axis=1)[i + j]
    return num / (den + CONDITIONING * float(np.mean(den))), k


def bicoherence_test(e: np.ndarray) -> dict:
    """Choudhury's NGI and NLI of the control error (zero-mean, detrended)."""
    segment = SEGMENT_LONG if len(e) >= LONG_RECORD else SEGMENT_SHORT
    bic2, k = bicoherence(e, segment)
    critical = _CHI2_CRITICAL / (2.0 * k)
    mean = float(np.mean(bic2))
    ngi = mean - critical
    nli = float(np.max(bic2)) - (mean + 2.0 * float(np.std(bic2)))
    return {
        "verdict": bool(ngi > NGI_THRESHOLD and nli > NLI_THRESHOLD),
        "figure": nli,
        "ngi": ngi,
        "nli": nli,
        "segments": k,
    }


# -- cross-correlation -------------------------------------------------------------------------

#: Horch's asymmetry above which the cross-correlation counts as odd
ASYMMETRY_THRESHOLD = 0.5


def cross_correlation_test(u: np.ndarray, y: np.ndarray, period: float) -> dict:
    """Horch's test on detrended ``u`` and ``y``; ``period`` (samples) bounds the search."""
    n = len(u)
    c = cross_correlation(u, y)
    reach = min(int(np.ceil(period)), n - 2)
    right = zero_crossings(c[n - 1 : n + reach])
    left = zero_crossings(c[n - 1 - reach : n][::-1])
    if not len(right) or not len(left):
        return {
            "verdict": None,
            "figure": None,
            "reason": "the cross-correlation has no zero crossing within a period of lag 0",
        }
    tau_r, tau_l = float(right[0]), -float(left[0])
    asymmetry = abs(tau_r + tau_l) / (tau_r - tau_l)
    return {
        "verdict": bool(asymmetry > ASYMMETRY_THRESHOLD),
        "figure": asymmetry,
        "lags": [tau_l, tau_r],
    }


# -- curve fitting -----------------------------------------------------------------------------

#: He et al.'s bounds on the stiction index
SI_STICTION, SI_NONE = 0.6, 0.4
#: the signal is smoothed over this fraction of a period before its half cycles are cut
SMOOTHING = 0.1
#: half cycles shorter than this fraction of the period are noise, not cycles
MIN_HALF_CYCLE = 0.25
#: fewest complete half cycles for a verdict
MIN_HALF_CYCLES = 4
#: peak positions (fraction of the half cycle) tried by both shapes
_PEAKS = np.linspace(0.2, 0.8, 13)
#: most rows of shapes (one a sample of a distinct half-cycle length, 208 bytes) held at once:
#: bounds the memory on a long record whose half cycles are all of different lengths
_SHAPE_ROWS = 1 << 16


def _smooth(x: np.ndarray, width: int) -> np.ndarray:
    if width < 2:
        return x
    kernel = np.ones(width) / width
    return np.convolve(np.pad(x, width // 2, mode="edge"), kernel, mode="valid")[: len(x)]


def _runs(lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where each run of ``lengths`` starts when they are laid end to end, and each sample's
    index within its run."""
    starts = np.cumsum(lengths) - lengths
    return starts, np.arange(int(np.sum(lengths))) - np.repeat(starts, lengths)


def _shapes(lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangles (the first ``len(_PEAKS)`` columns, one a peak position) and peak-shifted half
    sines (the rest) of each of ``lengths`` samples, one row a sample, the lengths laid end to
    end; and the row where each starts."""
    starts, within = _runs(lengths)
    s = ((within + 0.5) / np.repeat(lengths, lengths))[:, None]
    p = _PEAKS[None, :]
    g = np.empty((len(s), 2 * len(_PEAKS)))
    # the rising side below the peak, the falling side above it: the smaller of the two lines
    np.minimum(s / p, (1.0 - s) / (1.0 - p), out=g[:, : len(_PEAKS)])
    # a half sine whose peak is moved to p by warping time: the same freedom as the triangle
    g[:, len(_PEAKS) :] = np.sin(np.pi * s ** (np.log(0.5) / np.log(p)))
    return g, starts


def _fit_errors(x: np.ndarray, a: np.ndarray, lengths: np.ndarray) -> tuple[float, float]:
    """Summed over the half cycles ``x[a:a + lengths]``, the least squared error of
    ``c * shape + d`` for the best triangle and for the best half sine of each."""
    unique = np.unique(lengths)
    ends = np.cumsum(unique)
    err_tri = err_sin = 0.0
    first = 0
    while first < len(unique):  # once, unless the distinct lengths' shapes exceed _SHAPE_ROWS
        done = int(ends[first] - unique[first])
        last = max(first, int(np.searchsorted(ends, done + _SHAPE_ROWS, side="right")) - 1)
        pick = (lengths >= unique[first]) & (lengths <= unique[last])
        tri, sine = _fit_errors_at_once(x, a[pick], lengths[pick])
        err_tri, err_sin, first = err_tri + tri, err_sin + sine, last + 1
    return err_tri, err_sin


def _fit_errors_at_once(x: np.ndarray, a: np.ndarray, lengths: np.ndarray) -> tuple[float, float]:
    """:func:`_fit_errors` with the shapes of every distinct length in one array."""
    unique, which = np.unique(lengths, return_inverse=True)
    g, first = _shapes(unique)
    sums = np.add.reduceat(g, first, axis=0)
    spread = np.add.reduceat(g * g, first, axis=0) - sums**2 / unique[:, None]
    starts, within = _runs(lengths)
    seg = x[np.repeat(a, lengths) + within]
    seg -= np.repeat(np.add.reduceat(seg, starts) / lengths, lengths)
    # one sparse row a half cycle, holding it against its length's shapes: all the dot
    # products in one product (a centred half cycle needs no centred shape)
    rows = np.repeat(first[which], lengths) + within
    cycles = sparse.csr_array((seg, rows, np.r_[starts, len(seg)]), shape=(len(a), len(g)))
    # the line's least-squares fit removes (x . g)^2 / (g . g) of x's sum of squares
    explained = (cycles @ g) ** 2 / spread[which]
    squares = np.add.reduceat(seg * seg, starts)
    peaks = len(_PEAKS)
    return (
        float(np.sum(squares - np.max(explained[:, :peaks], axis=1))),
        float(np.sum(squares - np.max(explained[:, peaks:], axis=1))),
    )


def curve_fit_test(u: np.ndarray, period: float) -> dict:
    """He et al.'s stiction index of the controller output ``u`` (detrended)."""
    x = _smooth(u - np.mean(u), max(int(SMOOTHING * period) | 1, 1))
    z = np.floor(zero_crossings(x)).astype(int) + 1
    a, b = z[:-1], z[1:]
    full = (b - a) >= max(MIN_HALF_CYCLE * period / 2, 3)
    a, b = a[full], b[full]
    if len(a) < MIN_HALF_CYCLES:
        return {
            "verdict": None,
            "figure": None,
            "reason": f"{len(a)} complete half cycles, at least {MIN_HALF_CYCLES} needed",
        }
    err_tri, err_sin = _fit_errors(x, a, b - a)
    si = err_sin / (err_sin + err_tri) if err_sin + err_tri > 0 else 0.5
    verdict = True if si > SI_STICTION else False if si < SI_NONE else None
    out = {"verdict": verdict, "figure": si, "half_cycles": int(len(a))}
    if verdict is None:
        out["reason"] = f"index between {SI_NONE} and {SI_STICTION}: undetermined"
    return out


# -- qualitative shape (Yamashita) --------------------------------------------------------------

#: samples over which a movement is taken; noise standard deviations within which it is steady
QS_LAG, QS_BAND = 5, 2.0
#: Yamashita's index above which the valve sticks (fixed on the simulated development seeds:
#: the midpoint of the healthy loops' largest, 0.37, and the sticking valves' smallest, 0.49)
QS_THRESHOLD = 0.43
#: fewest samples with a movement for a verdict
QS_MIN_MOVING = 30


def _movements(x: np.ndarray) -> np.ndarray:
    """+1, -1 or 0 (steady) for each sample's change over :data:`QS_LAG` samples; steady is
    within :data:`QS_BAND` times the change's noise, from a robust spread of the first
    differences (white noise: ``std(x_k - x_{k-L}) = std(x_k - x_{k-1})``)."""
    d1 = np.diff(x)
    spread = 1.4826 * float(np.median(np.abs(d1 - np.median(d1))))
    if spread == 0.0:  # a historian's repeated values: the median step is no change
        spread = float(np.std(d1))
    change = x[QS_LAG:] - x[:-QS_LAG]
    band = QS_BAND * spread
    return np.where(change > band, 1, np.where(change < -band, -1, 0))


def qualitative_shape_test(u: np.ndarray, y: np.ndarray) -> dict:
    """Yamashita's ``rho_1`` of detrended ``u`` and ``y``: the share of the moving samples in
    which ``u`` moves while ``y`` stays."""
    su, sy = _movements(u), _movements(y)
    moving = int(np.count_nonzero((su != 0) | (sy != 0)))
    if moving < QS_MIN_MOVING:
        return {
            "verdict": None,
            "figure": None,
            "reason": f"{moving} samples with a movement, at least {QS_MIN_MOVING} needed",
        }
    rho = int(np.count_nonzero((su != 0) & (sy == 0))) / moving
    return {"verdict": bool(rho > QS_THRESHOLD), "figure": rho, "moving": moving}


# -- combined ----------------------------------------------------------------------------------

#: limit-cycle methods that must call stiction for the combined verdict of an oscillating loop
VOTES_NEEDED = 2
#: the methods that vote when the loop oscillates, and the one that decides when it does not
LIMIT_CYCLE_METHODS = ("bicoherence", "cross_correlation", "curve_fit")
NON_OSCILLATING_METHOD = "qualitative_shape"


def combine(methods: dict[str, dict], oscillating: bool = True) -> dict:
    """``{detected, index, confidence, methods}`` from the methods' verdicts.

    Oscillating: stiction when at least :data:`VOTES_NEEDED` of the limit-cycle methods say so;
    not oscillating: the verdict of :data:`NON_OSCILLATING_METHOD` (false when it has none).
    ``index`` is the fraction of all the methods that call stiction, ``confidence`` the
    fraction of those with a verdict that agree with the combined one.

    >>> said = {"bicoherence": True, "cross_correlation": True, "curve_fit": False,
    ...         "qualitative_shape": False}
    >>> out = combine({m: {"verdict": v} for m, v in said.items()})
    >>> out["detected"], out["index"], out["confidence"]
    (True, 0.5, 0.5)
    >>> combine({"bicoherence": {"verdict": False}, "qualitative_shape": {"verdict": True}},
    ...         oscillating=False)["detected"]
    True
    """
    votes = [m["verdict"] for m in methods.values()]
    decided = [v for v in votes if v is not None]
    yes = sum(1 for v in decided if v)
    if oscillating:
        detected = (
            sum(1 for name in LIMIT_CYCLE_METHODS if methods.get(name, {}).get("verdict"))
            >= VOTES_NEEDED
        )
    else:
        detected = bool(methods.get(NON_OSCILLATING_METHOD, {}).get("verdict"))
    agree = sum(1 for v in decided if v == detected)
    return {
        "detected": detected,
        "index": round(yes / len(votes), 3),
        "confidence": round(agree / len(decided), 3) if decided else None,
        "methods": methods,
    }
