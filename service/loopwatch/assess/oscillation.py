"""Oscillation of the control error: Thornhill's regularity of the ACF's zero crossings.

Thornhill, Huang and Zhang (2003), *Detection of multiple oscillations in control loops*,
J. Process Control 13: the intervals between zero crossings of the error's autocorrelation
function are half periods. With ``z_1 < z_2 < ...`` the crossings (lag 0 excluded), the periods
are ``T_i = z_{i+2} - z_i``; the oscillation is *regular* when ``r = mean(T) / (3 std(T))``
exceeds 1, that is when the period's spread is below a third of its mean. A noise-driven ACF
crosses zero at random lags, so its ``r`` is small. Using the ACF rather than the signal
makes the crossings insensitive to white measurement noise, which only affects lag 0.

The ACF of noise also crosses zero, every few lags and fairly regularly, so a half cycle only
counts while the ACF's extremum in it is significant: beyond ``2 sqrt((1 + 2 sum rho_k^2) / n)``
(Bartlett's standard error of a sample ACF whose true value is zero beyond the first
crossing, the sum running up to that crossing). The crossings are taken up to the first
insignificant half cycle.

>>> rng = np.random.default_rng(1)
>>> e = np.sin(2 * np.pi * np.arange(3600) / 150.0) + 0.3 * rng.standard_normal(3600)
>>> o = oscillation(e, 1.0)
>>> o["detected"], round(o["period_s"]), round(o["amplitude"], 1)
(True, 150, 1.0)
>>> oscillation(rng.standard_normal(3600), 1.0)["detected"]
False
"""

from __future__ import annotations

import numpy as np

from .signals import Detrended, autocorrelation, zero_crossings

#: Thornhill's threshold on the regularity r
REGULARITY_THRESHOLD = 1.0
#: zero crossings of the ACF used (Thornhill uses the first ten or so intervals)
CROSSINGS = 11
#: fewest significant crossings: three full periods of the ACF (five T_i)
MIN_CROSSINGS = 7
#: an ACF extremum counts when beyond this many of its standard errors
SIGNIFICANCE = 2.0
#: fewest samples for an oscillation assessment
MIN_SAMPLES = 100
#: the amplitude is that of the fundamental: the power within this factor of its frequency
BAND = 1.5
#: the period's spread is floored at this fraction of its mean (a noise-free sine has none)
MIN_SPREAD = 1e-3


def oscillation(e: np.ndarray | Detrended, sample_time: float) -> dict:
    """``{detected, period_s, amplitude, regularity, crossings}`` of the control error ``e``
    (an array, or its :class:`Detrended` when the caller shares it with other assessments).

    ``period_s`` and ``amplitude`` are given whenever the ACF has enough crossings to measure
    them, also when the oscillation is not regular enough to be ``detected``.

    Raises
    ------
    Unassessable
        When ``e`` is too short or constant.
    """
    x = (e if isinstance(e, Detrended) else Detrended(e, "the control error")).at_least(MIN_SAMPLES)
    rho = autocorrelation(x)
    z = significant_crossings(rho, len(x))
    if len(z) < MIN_CROSSINGS:
        return {
            "detected": False,
            "period_s": None,
            "amplitude": None,
            "regularity": None,
            "crossings": int(len(z)),
        }
    periods = z[2:] - z[:-2]
    mean = float(np.mean(periods))
    spread = max(float(np.std(periods)), MIN_SPREAD * mean)
    regularity = mean / (3.0 * spread)
    return {
        "detected": bool(regularity > REGULARITY_THRESHOLD),
        "period_s": mean * sample_time,
        "amplitude": fundamental_amplitude(x, 1.0 / mean),
        "regularity": regularity,
        "crossings": int(len(z)),
    }


def significant_crossings(rho: np.ndarray, n: int) -> np.ndarray:
    """The ACF's first :data:`CROSSINGS` crossings, up to its first insignificant half cycle."""
    z = zero_crossings(rho[: len(rho) * 3 // 4], start=1)[: CROSSINGS + 1]
    if len(z) < 2:
        return z
    first = int(np.floor(z[0]))
    bound = SIGNIFICANCE * np.sqrt((1.0 + 2.0 * float(rho[1 : first + 1] @ rho[1 : first + 1])) / n)
    cells = np.ceil(z).astype(int)
    for i in range(len(z) - 1):
        if np.max(np.abs(rho[cells[i] : cells[i + 1]]), initial=0.0) <= bound:
            return z[: i + 1]
    return z[:CROSSINGS]


def fundamental_amplitude(x: np.ndarray, frequency: float) -> float:
    """Amplitude of the sinusoid carrying the power of ``x`` within :data:`BAND` of ``frequency``.

    ``frequency`` in cycles per sample; for a pure sinusoid this is its amplitude.
    """
    n = len(x)
    power = np.abs(np.fft.rfft(x)) ** 2 / n**2
    power[1:] *= 2.0  # one-sided: every bin but DC (and Nyquist, negligible here) counts twice
    f = np.fft.rfftfreq(n)
    band = (f >= frequency / BAND) & (f <= frequency * BAND)
    return float(np.sqrt(2.0 * np.sum(power[band])))
