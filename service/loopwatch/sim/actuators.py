"""Valve models between the controller's output and the process: stiction and backlash."""

from __future__ import annotations


class StictionValve:
    """Two-parameter stick-slip valve (deadband+stickband ``S``, slip jump ``J``).

    Our own formulation of the behaviour described by Choudhury et al. (2005):
    while moving, the position runs along ``v = u - d (S - J) / 2`` (``d`` =
    direction of motion).  When the demand stops or reverses the valve sticks
    where it is.  It breaks free once the demand has moved more than ``S``
    from where it stuck in the reverse direction, or more than ``J`` in the
    same direction, and then jumps back onto the moving line, a jump of
    ``J``.  ``J = 0`` is pure deadband-like sticking, ``J = S`` jumps straight
    to the demand.  A demand that creeps monotonically onto its final value
    never stops the valve, so a noise-free overdamped loop can settle without
    the stick-slip hunting that measurement noise provokes.

    Parameters
    ----------
    s, j : float
        ``S >= 0`` and ``0 <= J <= S`` in units of ``u``.
    u0 : float
        Demand (= position) when the valve starts sticking.
    """

    def __init__(self, s: float, j: float, u0: float) -> None:
        if not (0 <= j <= s):
            raise ValueError(f"stiction needs 0 <= J <= S, got S={s}, J={j}")
        self.s, self.j = float(s), float(j)
        self.v = float(u0)
        self._half_db = (self.s - self.j) / 2.0
        self._u_prev = float(u0)
        self._u_stuck = float(u0)
        self._dir = 0.0
        self._stuck = True

    def __call__(self, u: float) -> float:
        du = u - self._u_prev
        self._u_prev = u
        if not self._stuck:
            if (du > 0 and self._dir > 0) or (du < 0 and self._dir < 0):
                self.v = u - self._dir * self._half_db
                return self.v
            self._stuck = True
            self._u_stuck = u - du
        diff = u - self._u_stuck
        # Continuing the last motion only needs the static friction (J) to be
        # overcome; reversing must also cross the deadband, hence S.
        threshold = self.j if diff * self._dir > 0 else self.s
        if abs(diff) > threshold:
            self._stuck = False
            self._dir = 1.0 if diff > 0 else -1.0
            self.v = u - self._dir * self._half_db
        return self.v


class Backlash:
    """Backlash (deadband) of total width ``band``.

    The position only moves when the demand is more than ``band / 2`` away
    from it, and then lags the demand by ``band / 2``; after a reversal the
    demand must travel ``band`` before the position follows.
    """

    def __init__(self, band: float, u0: float) -> None:
        if band < 0:
            raise ValueError(f"backlash band must be >= 0, got {band}")
        self.half = float(band) / 2.0
        self.v = float(u0)

    def __call__(self, u: float) -> float:
        if u > self.v + self.half:
            self.v = u - self.half
        elif u < self.v - self.half:
            self.v = u + self.half
        return self.v
