"""Simulated loops for each assessment verdict: healthy, oscillating by tuning or disturbance,
sticking valve at several (S, J), deadband.

Every case is the same first-order-plus-dead-time flow-like loop (gain 1, time constant 5 s,
dead time 2 samples of 1 s, SIMC PI), run for a warm-up and then :data:`SAMPLES` samples, with a
disturbance ``d`` added to the measurement. ``d`` enters the error exactly as ``-d`` on the
reference would, so the loop is simulated with the reference ``r - d`` and ``d`` is added to
the recorded ``y`` afterwards. The valve is :class:`~loopwatch.sim.plants.StictionValve`, the
two-parameter (S, J) model of Choudhury et al. (2005), or :class:`~loopwatch.sim.plants.Backlash`.

>>> case = simulate_case("external_150", seed=0)
>>> len(case.u), case.truth
(3600, {'oscillating': True, 'stiction': False})
>>> round(case.period_s)
150
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from loopwatch.sim.plants import Fault, fopdt, random_steps

#: recorded samples per run (the daemon's default horizon), after WARM_UP samples
SAMPLES, WARM_UP = 3600, 400
#: the plant
GAIN, TAU, DELAY, SAMPLE_TIME = 1.0, 5.0, 1, 1.0
#: operating point (u and y in %)
LEVEL = 50.0
#: white measurement noise and the coloured (AR(1)) load disturbance's pole and std
NOISE, AR_POLE, AR_STD = 0.05, 0.97, 0.1
#: set-point step in the warm-up (at sample 50), so that a valve does not start stuck in place
KICK = 1.0
#: closed-loop time constant of the lambda-tuned (SIMC) PI: lambda = tau, the usual industrial
#: choice for flow loops
LAMBDA = TAU
#: pole radius of the aggressively tuned loop (a stable but barely damped mode)
AGGRESSIVE_RADIUS = 0.99


@dataclass(frozen=True)
class Case:
    """One simulated record and what it truly is."""

    name: str
    u: np.ndarray
    y: np.ndarray
    r: np.ndarray
    sample_time: float
    dead_time: int
    truth: dict
    period_s: float | None


def _coloured(rng: np.random.Generator, n: int) -> np.ndarray:
    w = rng.standard_normal(n) * AR_STD * np.sqrt(1.0 - AR_POLE**2)
    d = np.empty(n)
    acc = 0.0
    for k in range(n):
        acc = AR_POLE * acc + w[k]
        d[k] = acc
    return d


def _closed_loop_poles(c0: float, c1: float) -> np.ndarray:
    p = np.exp(-SAMPLE_TIME / TAU)
    b0 = GAIN * (1.0 - p)
    # A(q)(1 - q^-1) + B(q)(c0 + c1 q^-1), in powers of q^-1
    char = np.zeros(DELAY + 3)
    char[:3] += np.convolve([1.0, -p], [1.0, -1.0])
    char[DELAY + 1 : DELAY + 3] += b0 * np.array([c0, c1])
    return np.roots(char)


def aggressive_controller(c0: float, c1: float) -> tuple[tuple[float, float], float]:
    """The PI scaled until its slowest-decaying mode has radius :data:`AGGRESSIVE_RADIUS`, and
    that mode's period in samples."""
    low, high = 1.0, 20.0
    for _ in range(60):
        mid = 0.5 * (low + high)
        if np.max(np.abs(_closed_loop_poles(mid * c0, mid * c1))) < AGGRESSIVE_RADIUS:
            low = mid
        else:
            high = mid
    poles = _closed_loop_poles(low * c0, low * c1)
    mode = poles[np.argmax(np.abs(poles))]
    return (low * c0, low * c1), 2.0 * np.pi / abs(float(np.angle(mode)))


#: name -> description; simulate_case builds each case from its name
CASES = {
    "healthy_white": "SIMC PI, white measurement noise only",
    "healthy_coloured": "SIMC PI, AR(1) load disturbance (pole 0.97) and white noise",
    "healthy_steps": "SIMC PI, random set-point steps, AR(1) disturbance and white noise",
    "aggressive": "PI gain raised until a closed-loop mode has radius 0.99, AR(1) disturbance",
    "external_60": "SIMC PI, sinusoidal disturbance of period 60 s, amplitude 1, AR(1) and noise",
    "external_150": "SIMC PI, sinusoidal disturbance of period 150 s, amplitude 1, AR(1) and noise",
    "stiction_S1_J0.5": "sticking valve S = 1 %, J = 0.5 %, AR(1) disturbance and noise",
    "stiction_S2_J1": "sticking valve S = 2 %, J = 1 %, AR(1) disturbance and noise",
    "stiction_S3_J1": "sticking valve S = 3 %, J = 1 %, AR(1) disturbance and noise",
    "stiction_S2_J0.2": "sticking valve S = 2 %, J = 0.2 %, AR(1) disturbance and noise",
    "stiction_S3_J3": "sticking valve S = J = 3 % (pure stick-slip), AR(1) disturbance and noise",
    "deadband_2": "backlash of 2 % (S = 2, J = 0), AR(1) disturbance and noise",
}


def simulate_case(name: str, seed: int = 0) -> Case:
    """Run one case with one seed."""
    if name not in CASES:
        raise ValueError(f"unknown case {name!r}; expected one of {sorted(CASES)}")
    rng = np.random.default_rng(seed)
    total = SAMPLES + WARM_UP
    d = _coloured(rng, total) if name != "healthy_white" else np.zeros(total)
    period = None
    if name.startswith("external_"):
        period = float(name.split("_")[1])
        phase = rng.uniform(0, 2 * np.pi)
        d = d + np.sin(2 * np.pi * np.arange(total) * SAMPLE_TIME / period + phase)
    steps = random_steps(LEVEL - 5, LEVEL + 5, min_hold=300, max_hold=900, seed=seed)
    setpoint = (
        np.array([steps(k) for k in range(total)])
        if name == "healthy_steps"
        else np.full(total, LEVEL)
    )
    setpoint[50:] += KICK
    reference = setpoint - d
    loop = fopdt(
        seed,
        gain=GAIN,
        tau=TAU,
        delay=DELAY,
        noise_std=NOISE,
        dt=SAMPLE_TIME,
        tauc=LAMBDA,
        reference=lambda k: float(reference[k]),
    )
    if name == "aggressive":
        (c0, c1), period_samples = aggressive_controller(loop.c0, loop.c1)
        loop.c0, loop.c1 = c0, c1
        period = period_samples * SAMPLE_TIME
    if name.startswith("stiction_"):
        s, j = (float(p[1:]) for p in name.split("_")[1:])
        loop.schedule(Fault("stiction", at=0, magnitude=s, jump=j))
    if name.startswith("deadband_"):
        loop.schedule(Fault("deadband", at=0, magnitude=float(name.split("_")[1])))
    trace = loop.run(total)
    keep = slice(WARM_UP, None)
    valve = name.startswith(("stiction_", "deadband_"))
    # a sticking valve's loop may or may not limit-cycle: no oscillation verdict is expected
    truth = {
        "oscillating": None if valve else name.startswith(("aggressive", "external_")),
        "stiction": valve,
    }
    return Case(
        name,
        trace.u[keep],
        trace.y[keep] + d[keep],
        setpoint[keep],
        SAMPLE_TIME,
        DELAY + 1,
        truth,
        period,
    )
