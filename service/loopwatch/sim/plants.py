"""Simulated control loops with injectable faults.

The reference plant is the DC motor-generator of Section 5 of the paper
("Monitoring the control loop on the basis of a reduced process model"):

* process (12), output-error structure, with its extra ``q^-2`` delay::

      x(t) = 1.7558 x(t-1) - 0.7923 x(t-2) + 0.059 u(t-3) - 0.0272 u(t-4)
      y(t) = x(t) + w(t),   w ~ N(0, 0.01^2)

* PI controller (14) in velocity form::

      u(t) = u(t-1) + 0.0308 e(t) - 0.000621 e(t-1),   e = r - y

The paper gives neither the reference nor the faulty poles; we use a square
wave between 0.5 and 1.0 with a period of 400 samples, and the faulty
denominator ``1 - 1.70 q^-1 + 0.75 q^-2``.

Two further loops of a different kind are provided, a first-order and a
second-order plus dead-time process under SIMC-tuned PI controllers, so that
a detector can be checked on more than the one plant it was designed on.

Conventions
-----------
* A process numerator ``b`` lists the coefficients of ``u(t-1), u(t-2), ...``
  (leading zeros are dead time); the denominator ``a`` starts with 1.  The
  equivalent :func:`scipy.signal.lfilter` call is ``lfilter([0, *b], a, u)``.
* ``u`` in a :class:`Trace` is the *controller output* (what a DCS records),
  not the actuator position; the two differ only under a stiction or deadband
  fault.
* Sample ``k`` is at time ``t = k * dt``.  A fault with ``at=k0`` first acts
  on sample ``k0``.  Noise is drawn the same way whatever the faults, so a
  faulty run is identical to the fault-free run with the same seed before
  ``at``.
* Loops start in the steady state of ``r(0)`` so there is no start-up
  transient to discard.

Examples
--------
>>> from loopwatch.sim.plants import dc_motor
>>> loop = dc_motor(seed=1)
>>> fault = loop.schedule("poles@1200")
>>> trace = loop.run(2000)
>>> len(trace), loop.k
(2000, 2000)
>>> print(loop.current_a)
[ 1.   -1.7   0.75]
>>> round(float(trace.y[1100:1200].mean()), 1)   # settled on the high level
1.0
"""

from __future__ import annotations

import bisect
import math
import operator
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from loopwatch.sim.actuators import Backlash, StictionValve
from loopwatch.sim.faults import FAULT_KINDS, Fault
from loopwatch.sim.references import (
    Reference,
    RefFn,
    constant,
    random_steps,
    square_wave,
)

__all__ = [
    "FAULT_KINDS",
    "PAPER_MODEL",
    "PLANTS",
    "Backlash",
    "ClosedLoop",
    "Fault",
    "Reference",
    "StictionValve",
    "Trace",
    "constant",
    "dc_motor",
    "fopdt",
    "make_plant",
    "random_steps",
    "simc_pi",
    "simulate",
    "sopdt",
    "square_wave",
]


# Paper, eq. (12) and (14), and the faulty denominator we chose for it.
DC_MOTOR_B = (0.0, 0.0, 0.059, -0.0272)
DC_MOTOR_A = (1.0, -1.7558, 0.7923)
DC_MOTOR_FAULTY_A = (1.0, -1.70, 0.75)
DC_MOTOR_PI = (0.0308, -0.000621)
#: The paper's reduced model (13) of the DC motor-generator, as a registry's ``model:`` section.
PAPER_MODEL = {"a": [-0.8930], "b": [0.1067], "nk": 1}

# Standard normals are drawn in blocks because a per-sample generator call
# dominates the cost of a step; block draws give the same stream either way.
_NOISE_BLOCK = 4096


# --------------------------------------------------------------------------
# Trace
# --------------------------------------------------------------------------


@dataclass
class Trace:
    """Sampled loop signals: time, controller output, measurement, reference."""

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    r: np.ndarray
    dt: float = 1.0

    def __post_init__(self) -> None:
        for name in ("t", "u", "y", "r"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        n = len(self.t)
        if any(len(getattr(self, name)) != n for name in ("u", "y", "r")):
            raise ValueError("Trace arrays must have equal lengths")
        self.dt = float(self.dt)

    def __len__(self) -> int:
        return len(self.t)


# --------------------------------------------------------------------------
# Polynomial helpers
# --------------------------------------------------------------------------


def _as_poly(coeffs: Iterable[float], name: str) -> np.ndarray:
    arr = np.asarray(list(coeffs), dtype=np.float64)
    if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be a non-empty 1-D list of finite numbers")
    return arr


def _map_poles(a: np.ndarray, exponent: float, *, dominant_only: bool = False) -> np.ndarray:
    """Denominator with poles ``p -> p**exponent`` (all, or only the slowest).

    ``p**exponent`` scales the equivalent continuous pole ``log(p)/dt``, i.e.
    divides the time constants by ``exponent``; the principal branch keeps
    conjugate pairs conjugate.
    """
    if len(a) < 2:
        raise ValueError("process has no poles to move")
    poles = np.roots(a).astype(complex)
    mags = np.abs(poles)
    if dominant_only:
        sel = np.isclose(mags, mags.max(), rtol=1e-9, atol=1e-12)
    else:
        sel = np.ones(len(poles), dtype=bool)
    for i in np.flatnonzero(sel):
        p = poles[i]
        if abs(p.imag) < 1e-12 and p.real < 0:
            raise ValueError(f"cannot rescale the time constant of a negative real pole {p.real:g}")
        if p != 0:
            poles[i] = p**exponent
    new = np.poly(poles)
    if np.max(np.abs(new.imag)) > 1e-9:
        raise ValueError("pole mapping gave complex polynomial coefficients")
    return new.real * a[0]


def _first_order_zoh(tau: float, dt: float) -> float:
    return math.exp(-dt / tau)


def simc_pi(
    gain: float, tau: float, theta: float, dt: float, tauc: float | None = None
) -> tuple[float, float]:
    """SIMC PI for ``K e^{-theta s}/(tau s + 1)``, in velocity form ``(c0, c1)``.

    ``Kc = tau / (K (tauc + theta))``, ``Ti = min(tau, 4 (tauc + theta))``,
    ``tauc = theta`` by default, and with a backward-Euler integral
    ``u(t) = u(t-1) + Kc (1 + dt/Ti) e(t) - Kc e(t-1)``. ``tau = inf`` is the integrating
    process ``K e^{-theta s} / s`` (``K`` its slope per time unit): ``Kc = 1 / (K (tauc +
    theta))``, ``Ti = 4 (tauc + theta)``.
    """
    if gain == 0 or tau <= 0 or theta < 0 or dt <= 0:
        raise ValueError("SIMC tuning needs K != 0, tau > 0, theta >= 0, dt > 0")
    closed = closed_loop_time(theta, tauc)
    if closed <= 0:
        raise ValueError("SIMC tuning needs tauc + theta > 0")
    kc = (1.0 if math.isinf(tau) else tau) / (gain * closed)
    ti = min(tau, 4.0 * closed)
    return kc * (1.0 + dt / ti), -kc


def closed_loop_time(theta: float, tauc: float | None = None) -> float:
    """SIMC's ``tauc + theta`` (``tauc = theta`` by default)."""
    return (theta if tauc is None else float(tauc)) + theta


# --------------------------------------------------------------------------
# Closed loop
# --------------------------------------------------------------------------


class ClosedLoop:
    """Streaming simulator of a discrete process under a velocity-form PI.

    Per sample ``k``: the process output ``x(k)`` from past actuator outputs,
    ``y(k) = x(k) + offset + noise``, ``e = r(k) - y(k)``, ``u(k) = u(k-1) +
    c0 e(k) + c1 e(k-1)`` clamped to ``[u_min, u_max]`` (clamping the stored
    value is the anti-windup), then the actuator turns ``u(k)`` into the
    position the process sees from ``k+1``.

    Parameters
    ----------
    process_b : sequence of float
        Coefficients of ``u(t-1), u(t-2), ...``.
    process_a : sequence of float
        Denominator ``1, a1, a2, ...`` (normalised if ``a[0] != 1``).
    c0, c1 : float
        PI coefficients.
    reference : callable or float, optional
        ``r(k)``; a number means a constant; default :func:`square_wave`.
    noise_std : float
        Std of the white measurement noise.
    dt : float
        Sample time.
    seed : int or None
        Seed of ``numpy.random.default_rng``.
    u_min, u_max : float or None
        Actuator limits on the controller output.
    faulty_a : sequence of float, optional
        Denominator used by a ``poles`` fault without a magnitude (the
        plant's own choice); otherwise the generic dominant-pole rule applies.
    fault_defaults : dict, optional
        Per-kind default magnitudes, overriding the generic ones.
    steady_start : bool
        Start in the steady state of ``r(0)`` (else all states zero).
    name : str
        Label.
    """

    def __init__(
        self,
        process_b: Sequence[float],
        process_a: Sequence[float],
        c0: float,
        c1: float,
        *,
        reference: RefFn | float | None = None,
        noise_std: float = 0.0,
        dt: float = 1.0,
        seed: int | None = 0,
        u_min: float | None = None,
        u_max: float | None = None,
        faulty_a: Sequence[float] | None = None,
        fault_defaults: dict[str, float] | None = None,
        steady_start: bool = True,
        name: str = "custom",
    ) -> None:
        b = _as_poly(process_b, "process_b")
        a = _as_poly(process_a, "process_a")
        if a[0] == 0:
            raise ValueError("process_a[0] must be non-zero")
        b, a = b / a[0], a / a[0]
        for arr in (a, b):
            arr.setflags(write=False)
        self.process_b, self.process_a = b, a
        self.c0, self.c1 = float(c0), float(c1)
        if noise_std < 0 or not math.isfinite(noise_std):
            raise ValueError(f"noise_std must be finite and >= 0, got {noise_std}")
        if dt <= 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        if u_min is not None and u_max is not None and u_min > u_max:
            raise ValueError(f"u_min {u_min} > u_max {u_max}")
        self.noise_std = float(noise_std)
        self.dt = float(dt)
        self.u_min = None if u_min is None else float(u_min)
        self.u_max = None if u_max is None else float(u_max)
        if reference is None:
            reference = square_wave()
        elif not callable(reference):
            reference = constant(float(reference))
        self.reference: RefFn = reference
        self.name = name
        self._faulty_a = None if faulty_a is None else _as_poly(faulty_a, "faulty_a")
        self._fault_defaults = dict(fault_defaults or {})
        unknown = set(self._fault_defaults) - set(FAULT_KINDS)
        if unknown:
            raise ValueError(f"unknown fault kinds in fault_defaults: {sorted(unknown)}")

        self._rng = np.random.default_rng(seed)
        self._noise: list[float] = []
        self._noise_i = 0

        self.k = 0
        self._pending: list[Fault] = []
        self.active_faults: list[Fault] = []
        # Working copies that faults modify; lists of floats are much
        # faster than numpy arrays for the few-term recursions of one step.
        self._a = [float(v) for v in a[1:]]
        self._b = [float(v) for v in b]
        self._noise_scale = 1.0
        self._bias = 0.0
        self._drift_rate = 0.0
        self._drift = 0.0
        self._actuators: list[Callable[[float], float]] = []

        u0, x0 = 0.0, 0.0
        g = self.dc_gain
        if steady_start and math.isfinite(g) and g != 0:
            u0 = self._clamp(float(reference(0)) / g)
            x0 = g * u0
        self._u_prev = u0
        self._e_prev = float(reference(0)) - x0 if steady_start else 0.0
        self._v_prev = u0
        # Most recent first; a poles fault with a longer denominator pads the
        # x history with its oldest value (see _activate).
        self._xh = [x0] * max(len(self._a), 1)
        self._vh = [u0] * max(len(self._b), 1)

    # ---- properties -----------------------------------------------------

    @property
    def dc_gain(self) -> float:
        """Steady-state gain ``B(1)/A(1)`` of the nominal process (inf for an integrator)."""
        sa, sb = float(self.process_a.sum()), float(self.process_b.sum())
        if abs(sa) < 1e-12:
            return math.inf if sb else math.nan
        return sb / sa

    @property
    def controller(self) -> tuple[float, float]:
        """PI coefficients ``(c0, c1)``."""
        return self.c0, self.c1

    @property
    def current_a(self) -> np.ndarray:
        """Denominator in force now (after any poles fault)."""
        return np.r_[1.0, self._a]

    @property
    def current_b(self) -> np.ndarray:
        """Numerator in force now (after any gain fault)."""
        return np.asarray(self._b, dtype=np.float64)

    def __repr__(self) -> str:
        return (
            f"ClosedLoop(name={self.name!r}, b={self.process_b.tolist()}, "
            f"a={self.process_a.tolist()}, c0={self.c0}, c1={self.c1}, "
            f"noise_std={self.noise_std}, dt={self.dt}, k={self.k})"
        )

    # ---- faults ---------------------------------------------------------

    def default_magnitude(self, kind: str) -> float | None:
        """Magnitude a fault of ``kind`` gets when none is given.

        ``None`` for ``poles`` on a plant with its own faulty denominator.
        """
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {kind!r}; expected one of {FAULT_KINDS}")
        if kind in self._fault_defaults:
            return self._fault_defaults[kind]
        # Offsets scale with the noise so they are a few sigma whatever the
        # plant; a noise-free loop borrows the paper's sigma.
        sigma = self.noise_std if self.noise_std > 0 else 0.01
        g = self.dc_gain
        # Valve faults: the input change that moves the output by 0.02.
        valve = 0.02 / abs(g) if math.isfinite(g) and g != 0 else 0.02
        return {
            "poles": None if self._faulty_a is not None else 1.5,
            "gain": 1.3,
            "bias": 5.0 * sigma,
            "drift": sigma / 100.0,
            "noise": 3.0,
            "stiction": valve,
            "deadband": valve,
        }[kind]

    def faulty_denominator(self, magnitude: float | None = None) -> np.ndarray:
        """Denominator a ``poles`` fault switches to.

        ``magnitude=None`` gives the plant's own choice if it has one, else
        the dominant pole(s) with time constant times 1.5.
        """
        if magnitude is None:
            if self._faulty_a is not None:
                return self._faulty_a.copy()
            magnitude = self.default_magnitude("poles")
        if magnitude is None or magnitude <= 0:
            raise ValueError(f"poles fault magnitude must be > 0, got {magnitude}")
        return _map_poles(self.process_a, 1.0 / float(magnitude), dominant_only=True)

    def schedule(self, fault: Fault | str) -> Fault:
        """Add a fault; one whose ``at`` is already past acts from the next sample.

        Returns the fault with its magnitude (and stiction jump) resolved.
        """
        if isinstance(fault, str):
            fault = Fault.parse(fault)
        if not isinstance(fault, Fault):
            raise TypeError(f"expected a Fault or a fault spec string, got {type(fault).__name__}")
        m = fault.magnitude if fault.magnitude is not None else self.default_magnitude(fault.kind)
        j = fault.jump
        if fault.kind == "stiction" and j is None:
            j = m / 2.0
        resolved = replace(fault, magnitude=m, jump=j)
        if fault.kind == "poles":
            # Fail at scheduling time, not in the middle of a run.
            self.faulty_denominator(m)
        bisect.insort(self._pending, resolved, key=lambda f: f.at)
        return resolved

    def _activate(self, f: Fault) -> None:
        m = f.magnitude
        if f.kind == "poles":
            new = self.faulty_denominator(m)
            self._a = [float(v) for v in new[1:]]
            if len(self._a) > len(self._xh):
                self._xh += [self._xh[-1]] * (len(self._a) - len(self._xh))
        elif f.kind == "gain":
            self._b = [v * m for v in self._b]
        elif f.kind == "bias":
            self._bias += m
        elif f.kind == "drift":
            self._drift_rate += m
        elif f.kind == "noise":
            self._noise_scale *= m
        elif f.kind == "stiction":
            self._actuators.append(StictionValve(m, f.jump, self._v_prev))
        elif f.kind == "deadband":
            self._actuators.append(Backlash(m, self._v_prev))
        self.active_faults.append(f)

    # ---- simulation -----------------------------------------------------

    def _clamp(self, u: float) -> float:
        if self.u_max is not None and u > self.u_max:
            return self.u_max
        if self.u_min is not None and u < self.u_min:
            return self.u_min
        return u

    def step(self) -> tuple[float, float, float, float]:
        """Simulate one sample and return ``(t, u, y, r)`` as floats."""
        k = self.k
        while self._pending and self._pending[0].at <= k:
            self._activate(self._pending.pop(0))

        xh, vh = self._xh, self._vh
        x = 0.0
        for ai, xi in zip(self._a, xh):
            x -= ai * xi
        for bj, vj in zip(self._b, vh):
            x += bj * vj

        if self._noise_i >= len(self._noise):
            self._noise = self._rng.standard_normal(_NOISE_BLOCK).tolist()
            self._noise_i = 0
        w = self._noise[self._noise_i]
        self._noise_i += 1

        self._drift += self._drift_rate
        y = x + self._bias + self._drift + self._noise_scale * self.noise_std * w
        r = float(self.reference(k))
        e = r - y
        u = self._clamp(self._u_prev + self.c0 * e + self.c1 * self._e_prev)
        v = u
        for act in self._actuators:
            v = act(v)

        xh.insert(0, x)
        xh.pop()
        vh.insert(0, v)
        vh.pop()
        self._u_prev, self._e_prev, self._v_prev = u, e, v
        self.k = k + 1
        return k * self.dt, u, y, r

    def run(self, n: int) -> Trace:
        """Simulate ``n`` further samples."""
        n = operator.index(n)
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        out = np.empty((n, 4), dtype=np.float64)
        step = self.step
        for i in range(n):
            out[i] = step()
        return Trace(
            out[:, 0].copy(), out[:, 1].copy(), out[:, 2].copy(), out[:, 3].copy(), self.dt
        )


# --------------------------------------------------------------------------
# Plants
# --------------------------------------------------------------------------


def _controller(
    controller: Sequence[float] | None, default: tuple[float, float]
) -> tuple[float, float]:
    if controller is None:
        return default
    c = tuple(float(v) for v in controller)
    if len(c) != 2:
        raise ValueError(f"controller must be a pair (c0, c1), got {controller!r}")
    return c  # type: ignore[return-value]


def dc_motor(
    seed: int | None = 0,
    *,
    gain: float = 1.0,
    time_scale: float = 1.0,
    noise_std: float = 0.01,
    reference: RefFn | float | None = None,
    dt: float = 1.0,
    controller: Sequence[float] | None = None,
    u_min: float | None = None,
    u_max: float | None = None,
) -> ClosedLoop:
    """The paper's DC motor-generator, process (12) under PI (14).

    Parameters
    ----------
    seed : int or None
        Noise seed.
    gain : float
        Multiplies the process DC gain.
    time_scale : float
        Time constants times ``time_scale`` (poles ``p -> p**(1/time_scale)``,
        numerator rescaled to keep the DC gain); the faulty denominator is
        mapped the same way.
    noise_std : float
        Measurement noise std (paper: 0.01).
    reference : callable or float, optional
        Default square wave 0.5/1.0, period 400.
    dt : float
        Sample time (the model is discrete; ``dt`` only labels ``t``).
    controller : (c0, c1), optional
        Default PI (14), ``(0.0308, -0.000621)``.
    u_min, u_max : float, optional
        Controller-output limits.

    Returns
    -------
    ClosedLoop

    Examples
    --------
    >>> trace = dc_motor(seed=0).run(4000)
    >>> len(trace), round(float(trace.y[-100:].mean()), 1)
    (4000, 1.0)
    """
    if time_scale <= 0:
        raise ValueError(f"time_scale must be > 0, got {time_scale}")
    a = np.asarray(DC_MOTOR_A)
    b = np.asarray(DC_MOTOR_B) * gain
    a_fault = np.asarray(DC_MOTOR_FAULTY_A)
    if time_scale != 1.0:
        a_new = _map_poles(a, 1.0 / time_scale)
        b = b * a_new.sum() / a.sum()
        a = a_new
        a_fault = _map_poles(a_fault, 1.0 / time_scale)
    valve = 0.02 / abs(gain) if gain else 0.02
    return ClosedLoop(
        b,
        a,
        *_controller(controller, DC_MOTOR_PI),
        reference=reference,
        noise_std=noise_std,
        dt=dt,
        seed=seed,
        u_min=u_min,
        u_max=u_max,
        faulty_a=a_fault,
        fault_defaults={"stiction": valve, "deadband": valve},
        name="dc_motor",
    )


#: The keywords that every SIMC-tuned plant (:func:`fopdt`, :func:`sopdt`) takes beyond its
#: process and sample time, with their defaults: measurement noise std, reference (default a square
#: wave), controller ``(c0, c1)`` overriding the SIMC tuning, SIMC's closed-loop time constant
#: (default the effective dead time), controller-output limits.
SIMC_OPTIONS: dict[str, object] = {
    "noise_std": 0.02,
    "reference": None,
    "controller": None,
    "tauc": None,
    "u_min": None,
    "u_max": None,
}


def _simc_loop(
    name: str,
    b: list[float],
    a: list[float],
    *,
    gain: float,
    tau: float,
    theta: float,
    dt: float,
    period: int,
    seed: int | None,
    options: dict,
    faulty_a: list[float] | None = None,
) -> ClosedLoop:
    """A process under SIMC PI, the keywords of :data:`SIMC_OPTIONS` checked and defaulted."""
    unknown = set(options) - set(SIMC_OPTIONS)
    if unknown:
        raise TypeError(f"{name}() got unexpected keyword arguments {sorted(unknown)}")
    o = {**SIMC_OPTIONS, **options}
    pi = _controller(o["controller"], simc_pi(gain, tau, theta, dt, o["tauc"]))
    reference = o["reference"] if o["reference"] is not None else square_wave(0.0, 1.0, period)
    # the valve's faults in input units: 2 % of the move that shifts the output by 1 (for an
    # integrating process, over the closed loop's time tauc + theta)
    valve = 0.02 / abs(gain * closed_loop_time(theta, o["tauc"]) if math.isinf(tau) else gain)
    return ClosedLoop(
        b,
        a,
        *pi,
        reference=reference,
        noise_std=o["noise_std"],
        dt=dt,
        seed=seed,
        u_min=o["u_min"],
        u_max=o["u_max"],
        name=name,
        faulty_a=faulty_a,
        fault_defaults={"stiction": valve, "deadband": valve},
    )


def fopdt(
    seed: int | None = 0,
    *,
    gain: float = 2.0,
    tau: float = 20.0,
    delay: int = 5,
    dt: float = 1.0,
    **options: object,
) -> ClosedLoop:
    """First-order plus dead time ``K e^{-theta s}/(tau s + 1)`` under SIMC PI.

    Zero-order-hold discretisation: ``x(t) = p x(t-1) + K (1-p) u(t-1-delay)``,
    ``p = exp(-dt/tau)``, ``theta = delay * dt``.  The PI is SIMC-tuned
    (:func:`simc_pi`) with ``theta + dt/2``, the half sample standing for the
    hold.  White measurement noise.

    Parameters
    ----------
    gain, tau : float
        Process gain ``K`` and time constant (time units).
    delay : int
        Dead time in samples, beyond the hold's one sample.
    dt : float
        Sample time.
    **options
        Those of :data:`SIMC_OPTIONS`; the default reference is a square wave 0/1, period 300.

    Returns
    -------
    ClosedLoop
    """
    delay = operator.index(delay)
    if delay < 0 or tau <= 0 or gain == 0:
        raise ValueError("fopdt needs delay >= 0, tau > 0, gain != 0")
    p = _first_order_zoh(tau, dt)
    b = [0.0] * delay + [gain * (1.0 - p)]
    return _simc_loop(
        "fopdt",
        b,
        [1.0, -p],
        gain=gain,
        tau=tau,
        theta=delay * dt + dt / 2.0,
        dt=dt,
        period=300,
        seed=seed,
        options=options,
    )


def _sopdt_zoh(gain: float, tau1: float, tau2: float, dt: float) -> tuple[list[float], list[float]]:
    """ZOH discretisation of ``K/((tau1 s+1)(tau2 s+1))`` as (b1, b2), (1, a1, a2)."""
    p1, p2 = _first_order_zoh(tau1, dt), _first_order_zoh(tau2, dt)
    a = [1.0, -(p1 + p2), p1 * p2]
    if math.isclose(tau1, tau2, rel_tol=1e-6):
        # Partial fractions break down for a double pole; this is the limit.
        p, h = p1, dt / tau1
        b = [gain * (1.0 - p - h * p), gain * (p * p - p + h * p)]
    else:
        c = gain / (tau1 - tau2)
        g1, g2 = tau1 * (1.0 - p1), tau2 * (1.0 - p2)
        b = [c * (g1 - g2), c * (g2 * p1 - g1 * p2)]
    return b, a


def sopdt(
    seed: int | None = 0,
    *,
    gain: float = 1.0,
    tau1: float = 15.0,
    tau2: float = 5.0,
    delay: int = 3,
    dt: float = 1.0,
    **options: object,
) -> ClosedLoop:
    """Second-order plus dead time ``K e^{-theta s}/((tau1 s+1)(tau2 s+1))`` under SIMC PI.

    Exact zero-order-hold discretisation of the two real poles, ``delay``
    extra samples of dead time.  The PI uses SIMC on the half-rule
    first-order approximation: ``tau = tau1 + tau2/2``, ``theta = delay*dt +
    tau2/2 + dt/2`` (``tau1 >= tau2`` assumed; they are swapped otherwise).

    Parameters
    ----------
    gain, tau1, tau2 : float
        Process gain and time constants (time units).
    delay : int
        Dead time in samples, beyond the hold's one sample.
    dt : float
        Sample time.
    **options
        Those of :data:`SIMC_OPTIONS`; the default reference is a square wave 0/1, period 400.

    Returns
    -------
    ClosedLoop
    """
    delay = operator.index(delay)
    if delay < 0 or tau1 <= 0 or tau2 <= 0 or gain == 0:
        raise ValueError("sopdt needs delay >= 0, tau1, tau2 > 0, gain != 0")
    tau1, tau2 = max(tau1, tau2), min(tau1, tau2)
    b2, a = _sopdt_zoh(gain, tau1, tau2, dt)
    b = [0.0] * delay + b2
    return _simc_loop(
        "sopdt",
        b,
        a,
        gain=gain,
        tau=tau1 + tau2 / 2.0,
        theta=delay * dt + tau2 / 2.0 + dt / 2.0,
        dt=dt,
        period=400,
        seed=seed,
        options=options,
    )


def integrating(
    seed: int | None = 0,
    *,
    rate: float = 0.05,
    delay: int = 3,
    dt: float = 1.0,
    **options: object,
) -> ClosedLoop:
    """An integrating process ``K e^{-theta s} / s`` (a level) under SIMC PI.

    Zero-order hold: ``x(t) = x(t-1) + K dt u(t-1-delay)``; the PI is SIMC's for integrating
    processes (:func:`simc_pi` with ``tau = inf``) with ``theta = delay * dt + dt / 2``.
    White measurement noise. Its ``poles`` fault (an integrator's pole cannot be scaled) is a
    leak: the level self-regulates, with a time constant of 10 closed-loop times.

    Parameters
    ----------
    rate : float
        ``K``: the output's slope per unit of input, per time unit.
    delay : int
        Dead time in samples, beyond the hold's one sample.
    dt : float
        Sample time.
    **options
        Those of :data:`SIMC_OPTIONS`; the default reference is a square wave 0/1, period 300.

    Returns
    -------
    ClosedLoop
    """
    delay = operator.index(delay)
    if delay < 0 or rate == 0:
        raise ValueError("integrating needs delay >= 0, rate != 0")
    theta = delay * dt + dt / 2.0
    leak = _first_order_zoh(10.0 * closed_loop_time(theta, options.get("tauc")), dt)  # type: ignore[arg-type]
    return _simc_loop(
        "integrating",
        [0.0] * delay + [rate * dt],
        [1.0, -1.0],
        gain=rate,
        tau=math.inf,
        theta=theta,
        dt=dt,
        period=300,
        seed=seed,
        options=options,
        faulty_a=[1.0, -leak],
    )


PLANTS: dict[str, Callable[..., ClosedLoop]] = {
    "dc_motor": dc_motor,
    "fopdt": fopdt,
    "sopdt": sopdt,
    "integrating": integrating,
}


def make_plant(kind: str, **kwargs) -> ClosedLoop:
    """Build a registered plant by name (see :data:`PLANTS`)."""
    try:
        ctor = PLANTS[kind]
    except (KeyError, TypeError):
        raise ValueError(f"unknown plant kind {kind!r}; expected one of {sorted(PLANTS)}") from None
    return ctor(**kwargs)


def simulate(
    kind_or_plant: str | ClosedLoop,
    n: int,
    *,
    seed: int | None = 0,
    faults: Iterable[Fault | str] = (),
    **plant_kwargs,
) -> Trace:
    """Run ``n`` samples of a named plant (or a given loop) with faults.

    With a :class:`ClosedLoop` instance ``seed`` is not used (the loop has
    its own generator) and plant keywords are refused; it continues from its
    current sample.

    Examples
    --------
    >>> tr = simulate("fopdt", 600, seed=2, faults=["gain:1.5@300"])
    >>> len(tr), float(tr.t[-1])
    (600, 599.0)
    """
    if isinstance(kind_or_plant, ClosedLoop):
        if plant_kwargs:
            raise TypeError(
                f"plant keywords {sorted(plant_kwargs)} given with a ClosedLoop instance"
            )
        loop = kind_or_plant
    else:
        loop = make_plant(kind_or_plant, seed=seed, **plant_kwargs)
    for f in faults:
        loop.schedule(f)
    return loop.run(n)
