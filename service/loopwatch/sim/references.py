"""Reference (set-point) signals of the simulated loops: functions of the sample index."""

from __future__ import annotations

import bisect
import operator
from collections.abc import Callable

import numpy as np

RefFn = Callable[[int], float]


def square_wave(low: float = 0.5, high: float = 1.0, period: int = 400) -> RefFn:
    """Square-wave reference, ``low`` for the first half of each period.

    Parameters
    ----------
    low, high : float
        Levels of the wave.
    period : int
        Period in samples (must be >= 2).

    Returns
    -------
    callable
        ``r(k) -> float``.

    Examples
    --------
    >>> r = square_wave(0.0, 1.0, period=4)
    >>> [r(k) for k in range(6)]
    [0.0, 0.0, 1.0, 1.0, 0.0, 0.0]
    """
    period = operator.index(period)
    if period < 2:
        raise ValueError(f"square_wave period must be >= 2, got {period}")
    low, high = float(low), float(high)
    half = period / 2.0

    def r(k: int) -> float:
        return low if (k % period) < half else high

    return r


def constant(value: float) -> RefFn:
    """Constant reference ``r(k) = value``."""
    value = float(value)

    def r(k: int) -> float:
        return value

    return r


def random_steps(
    low: float = 0.5,
    high: float = 1.0,
    *,
    min_hold: int = 100,
    max_hold: int = 400,
    seed: int = 0,
) -> RefFn:
    """Piecewise-constant reference with random levels and hold times.

    Levels are uniform on ``[low, high]``, hold times uniform integers on
    ``[min_hold, max_hold]``.  The reference has its own generator, so it
    does not disturb the plant's noise stream, and it may be evaluated at
    any ``k`` in any order.

    Examples
    --------
    >>> r = random_steps(seed=3)
    >>> r(10) == random_steps(seed=3)(10)
    True
    """
    min_hold, max_hold = operator.index(min_hold), operator.index(max_hold)
    if not 1 <= min_hold <= max_hold:
        raise ValueError(f"need 1 <= min_hold <= max_hold, got {min_hold}, {max_hold}")
    rng = np.random.default_rng(seed)
    starts: list[int] = [0]
    levels: list[float] = [float(rng.uniform(low, high))]

    def r(k: int) -> float:
        if k < 0:
            raise ValueError(f"reference index must be >= 0, got {k}")
        # Segments are generated lazily so the signal is unbounded in k.
        while starts[-1] <= k:
            starts.append(starts[-1] + int(rng.integers(min_hold, max_hold + 1)))
            levels.append(float(rng.uniform(low, high)))
        return levels[bisect.bisect_right(starts, k) - 1]

    return r


class Reference:
    """Namespace for the reference constructors (same as the module functions)."""

    square_wave = staticmethod(square_wave)
    constant = staticmethod(constant)
    random_steps = staticmethod(random_steps)
