"""Tests of loopwatch.sim.plants against independent computations."""

from __future__ import annotations

import doctest
import math
import time

import numpy as np
import pytest
from scipy import signal

from loopwatch.sim import plants
from loopwatch.sim.plants import (
    FAULT_KINDS,
    PLANTS,
    Backlash,
    ClosedLoop,
    Fault,
    StictionValve,
    Trace,
    constant,
    dc_motor,
    fopdt,
    make_plant,
    random_steps,
    simulate,
    sopdt,
    square_wave,
)

# Paper, eq. (12) and (14), typed in again rather than imported.
B12 = [0.0, 0.0, 0.059, -0.0272]
A12 = [1.0, -1.7558, 0.7923]
DC_GAIN_12 = (0.059 - 0.0272) / (1 - 1.7558 + 0.7923)


def step_ref(before: float, after: float, at: int = 10):
    return lambda k: before if k < at else after


# ---- references ------------------------------------------------------------


def test_square_wave_levels_and_period():
    r = square_wave()
    vals = np.array([r(k) for k in range(800)])
    assert np.all(vals[:200] == 0.5) and np.all(vals[200:400] == 1.0)
    assert np.array_equal(vals[:400], vals[400:])
    with pytest.raises(ValueError):
        square_wave(period=1)


def test_constant_and_random_steps():
    assert constant(0.3)(12345) == 0.3
    r1, r2 = (
        random_steps(0.2, 0.9, min_hold=50, max_hold=80, seed=5),
        random_steps(0.2, 0.9, min_hold=50, max_hold=80, seed=5),
    )
    # Random access in a different order must give the same signal.
    late_first = [r2(k) for k in range(2999, -1, -1)][::-1]
    vals = np.array([r1(k) for k in range(3000)])
    assert np.array_equal(vals, late_first)
    assert vals.min() >= 0.2 and vals.max() <= 0.9
    changes = np.flatnonzero(np.diff(vals)) + 1
    holds = np.diff(np.r_[0, changes])
    assert len(changes) > 10
    assert holds.min() >= 50 and holds.max() <= 80
    r3 = random_steps(0.2, 0.9, min_hold=50, max_hold=80, seed=6)
    assert not np.array_equal(vals, [r3(k) for k in range(3000)])


# ---- the DC motor loop -----------------------------------------------------


def test_dc_motor_polynomials_and_controller():
    loop = dc_motor()
    np.testing.assert_array_equal(loop.process_b, B12)
    np.testing.assert_array_equal(loop.process_a, A12)
    assert loop.controller == (0.0308, -0.000621)
    assert loop.dc_gain == pytest.approx(DC_GAIN_12, rel=1e-12)


def test_dc_motor_settles_to_reference_without_noise():
    loop = dc_motor(noise_std=0.0, reference=step_ref(0.5, 0.8))
    tr = loop.run(3000)
    assert tr.y[-1] == pytest.approx(0.8, abs=1e-9)
    assert tr.u[-1] == pytest.approx(0.8 / DC_GAIN_12, abs=1e-9)
    # The step really happened and was tracked, not a trivially idle loop.
    assert tr.y[50] < 0.8 - 0.05


@pytest.mark.parametrize("kind", sorted(PLANTS))
def test_process_recursion_matches_lfilter(kind):
    # References starting at 0 give zero initial conditions, as lfilter assumes.
    loop = make_plant(kind, noise_std=0.0, reference=square_wave(0.0, 1.0, 200))
    tr = loop.run(1500)
    x = signal.lfilter(np.r_[0.0, loop.process_b], loop.process_a, tr.u)
    np.testing.assert_allclose(tr.y, x, rtol=0, atol=1e-12)
    assert np.ptp(tr.y) > 0.5


def test_noise_is_white_with_given_std():
    loop = dc_motor(seed=3, reference=square_wave(0.0, 1.0, 200))
    tr = loop.run(20000)
    w = tr.y - signal.lfilter(np.r_[0.0, loop.process_b], loop.process_a, tr.u)
    assert w.std() == pytest.approx(0.01, rel=0.03)
    assert abs(np.corrcoef(w[:-1], w[1:])[0, 1]) < 0.03


def test_step_and_run_agree_and_time_axis():
    a = dc_motor(seed=4, dt=0.5)
    rows = [a.step() for _ in range(300)]
    assert all(type(v) is float for v in rows[7])
    tr = dc_motor(seed=4, dt=0.5).run(300)
    np.testing.assert_array_equal(np.array(rows), np.column_stack([tr.t, tr.u, tr.y, tr.r]))
    np.testing.assert_array_equal(tr.t, 0.5 * np.arange(300))
    assert len(tr) == 300 and tr.dt == 0.5 and a.k == 300
    assert all(arr.dtype == np.float64 for arr in (tr.t, tr.u, tr.y, tr.r))
    # run() continues the stream.
    tail = a.run(10)
    assert tail.t[0] == 150.0 and a.k == 310


def test_determinism():
    t1, t2 = simulate("dc_motor", 2000, seed=11), simulate("dc_motor", 2000, seed=11)
    for name in ("t", "u", "y", "r"):
        np.testing.assert_array_equal(getattr(t1, name), getattr(t2, name))
    t3 = simulate("dc_motor", 2000, seed=12)
    assert not np.array_equal(t1.y, t3.y)


def test_run_is_fast():
    loop = dc_motor()
    t0 = time.perf_counter()
    tr = loop.run(20000)
    assert time.perf_counter() - t0 < 0.5
    assert len(tr) == 20000


def test_time_scale_and_gain_variants():
    base_poles = np.roots(A12)
    for ts, g in [(0.7, 1.0), (1.5, 2.0)]:
        loop = dc_motor(time_scale=ts, gain=g, noise_std=0.0)
        new_poles = np.roots(loop.process_a)
        np.testing.assert_allclose(
            np.sort_complex(new_poles), np.sort_complex(base_poles ** (1 / ts)), atol=1e-10
        )
        assert loop.dc_gain == pytest.approx(g * DC_GAIN_12, rel=1e-10)
        assert loop.controller == (0.0308, -0.000621)
        loop.reference = step_ref(0.5, 0.8, 0)
        tr = loop.run(6000)
        assert tr.y[-1] == pytest.approx(0.8, abs=1e-6)


def test_actuator_limits_with_anti_windup():
    u_max = 0.8  # steady output at most 0.8 * 0.871 < 1.0
    loop = dc_motor(noise_std=0.0, reference=lambda k: 1.0 if k < 2000 else 0.5, u_max=u_max)
    tr = loop.run(2300)
    assert tr.u.max() <= u_max
    assert tr.u[1990] == u_max
    # A wound-up integrator would stay on the limit long after the drop.
    assert tr.u[2005] < u_max


# ---- faults ----------------------------------------------------------------


@pytest.mark.parametrize("plant", sorted(PLANTS))
@pytest.mark.parametrize("kind", FAULT_KINDS)
def test_fault_acts_only_from_at(plant, kind):
    at, n = 600, 1500
    clean = simulate(plant, n, seed=7)
    faulty = simulate(plant, n, seed=7, faults=[Fault(kind, at=at)])
    for name in ("u", "y", "r"):
        np.testing.assert_array_equal(getattr(faulty, name)[:at], getattr(clean, name)[:at])
    assert not np.allclose(faulty.y[at:], clean.y[at:], rtol=0, atol=1e-6)


def test_dc_motor_poles_fault_keeps_state_continuous():
    at, n = 700, 1600
    loop = dc_motor(noise_std=0.0, reference=square_wave(0.0, 1.0, 400))
    resolved = loop.schedule(Fault("poles", at=at))
    assert resolved.magnitude is None
    np.testing.assert_array_equal(loop.faulty_denominator(), [1.0, -1.70, 0.75])
    tr = loop.run(n)
    np.testing.assert_array_equal(loop.current_a, [1.0, -1.70, 0.75])
    np.testing.assert_array_equal(loop.process_a, A12)
    # Independent recursion on the recorded input, switching coefficients at `at`.
    x = np.zeros(n)
    u = tr.u
    for k in range(n):
        a1, a2 = (-1.7558, 0.7923) if k < at else (-1.70, 0.75)
        x[k] = (
            -a1 * (x[k - 1] if k >= 1 else 0)
            - a2 * (x[k - 2] if k >= 2 else 0)
            + 0.059 * (u[k - 3] if k >= 3 else 0)
            - 0.0272 * (u[k - 4] if k >= 4 else 0)
        )
    np.testing.assert_allclose(tr.y, x, atol=1e-12)
    # The faulty loop is slower but still reaches each level.
    ends = [999, 1199, 1399, 1599]  # last sample of each half period after the fault
    assert np.all(np.abs(tr.y[ends] - tr.r[ends]) < 0.03)
    assert set(tr.r[ends]) == {0.0, 1.0}


def test_generic_poles_fault_scales_dominant_time_constant():
    f = fopdt()
    np.testing.assert_allclose(f.faulty_denominator(), [1.0, -math.exp(-1 / 30.0)], rtol=1e-12)
    np.testing.assert_allclose(f.faulty_denominator(2.0), [1.0, -math.exp(-1 / 40.0)], rtol=1e-12)
    s = sopdt()
    new = np.sort(np.roots(s.faulty_denominator()).real)
    np.testing.assert_allclose(new, np.sort([math.exp(-1 / 5.0), math.exp(-1 / 22.5)]), rtol=1e-9)
    # A custom loop with a complex pair moves both members of the pair.
    loop = ClosedLoop([0.1], [1.0, -1.6, 0.8], 0.1, -0.05)
    p_old = np.roots(loop.process_a)
    p_new = np.roots(loop.faulty_denominator(1.5))
    np.testing.assert_allclose(np.abs(p_new), np.abs(p_old) ** (1 / 1.5), rtol=1e-9)


def test_gain_bias_drift_noise_semantics():
    at = 500
    loop = dc_motor(seed=2, reference=square_wave(0.0, 1.0, 400))
    clean = loop.run(1000)
    x = signal.lfilter(np.r_[0.0, loop.process_b], loop.process_a, clean.u)
    w = clean.y - x

    def faulty(spec):
        lp = dc_motor(seed=2, reference=square_wave(0.0, 1.0, 400))
        lp.schedule(Fault.parse(spec, at=at))
        return lp, lp.run(1000)

    lp, tr = faulty("gain")
    np.testing.assert_allclose(lp.current_b, 1.3 * np.array(B12))
    # Up to the process delay the output only sees the sensor fault itself.
    lp, tr = faulty("bias")
    np.testing.assert_allclose(tr.y[at : at + 3] - clean.y[at : at + 3], 0.05, atol=1e-12)
    lp, tr = faulty("drift:0.002")
    np.testing.assert_allclose(
        tr.y[at : at + 3] - clean.y[at : at + 3], [0.002, 0.004, 0.006], atol=1e-12
    )
    lp, tr = faulty("noise")
    np.testing.assert_allclose(tr.y[at : at + 3] - x[at : at + 3], 3.0 * w[at : at + 3], atol=1e-12)


def test_default_magnitudes():
    m = dc_motor()
    assert [m.default_magnitude(k) for k in FAULT_KINDS] == [None, 1.3, 0.05, 1e-4, 3.0, 0.02, 0.02]
    f = fopdt()  # noise 0.02, K = 2
    assert f.default_magnitude("poles") == 1.5
    assert f.default_magnitude("bias") == pytest.approx(0.1)
    assert f.default_magnitude("drift") == pytest.approx(2e-4)
    assert f.default_magnitude("stiction") == pytest.approx(0.01)
    assert m.schedule(Fault("stiction", at=10)).jump == pytest.approx(0.01)
    with pytest.raises(ValueError, match="bogus"):
        m.default_magnitude("bogus")


def test_fault_scheduled_in_the_past_acts_from_next_sample():
    a, b = dc_motor(seed=1), dc_motor(seed=1)
    a.run(300)
    b.run(300)
    b.schedule(Fault("bias", at=100, magnitude=0.1))
    ta, tb = a.run(5), b.run(5)
    assert tb.y[0] - ta.y[0] == pytest.approx(0.1)


def test_fault_parse():
    assert Fault.parse("poles") == Fault("poles", 0, None)
    assert Fault.parse(" Gain:1.5 ") == Fault("gain", 0, 1.5)
    assert Fault.parse("bias:0.1@250") == Fault("bias", 250, 0.1)
    assert Fault.parse("drift", at=40).at == 40
    assert Fault.parse("stiction:0.04:0.01") == Fault("stiction", 0, 0.04, 0.01)


@pytest.mark.parametrize(
    "text",
    [
        "bogus",
        "gain:abc",
        "gain:1:2",
        "noise:-1",
        "poles:0",
        "bias@soon",
        "stiction:0.01:0.02",
        "gain:nan",
        "",
    ],
)
def test_fault_parse_errors_name_the_text(text):
    with pytest.raises(ValueError) as exc:
        Fault.parse(text)
    assert repr(text) in str(exc.value)


def test_fault_constructor_validation():
    with pytest.raises(ValueError, match="bogus"):
        Fault("bogus")
    with pytest.raises(ValueError):
        Fault("gain", at=-1)
    with pytest.raises(ValueError):
        Fault("gain", at=1.5)
    with pytest.raises(ValueError):
        Fault("gain", magnitude=1.2, jump=0.1)
    assert Fault("bias", at=np.int64(3)).at == 3


# ---- actuator models -------------------------------------------------------


def test_backlash_triangle():
    bl = Backlash(0.2, 0.0)
    up = [bl(u) for u in np.linspace(0, 1, 101)[1:]]
    assert up[-1] == pytest.approx(0.9)  # lags by half the band
    down = [bl(u) for u in np.linspace(1, 0, 101)[1:]]
    # After the reversal the output holds until the demand has fallen by 0.2.
    assert all(v == pytest.approx(0.9) for v in down[:20])
    assert down[21] < 0.9 and down[-1] == pytest.approx(0.1)


def test_stiction_valve_stick_slip():
    S, J = 0.2, 0.1
    valve = StictionValve(S, J, 0.0)
    ramp = np.round(np.arange(1, 101) * 0.01, 10)
    out = np.array([valve(u) for u in ramp])
    # From rest, it breaks free once the demand moves more than S, then
    # runs along u - (S - J)/2.
    assert np.all(out[ramp <= S] == 0.0)
    moving = ramp > S + 1e-9
    np.testing.assert_allclose(out[moving], ramp[moving] - (S - J) / 2)
    # Demand pauses then continues: stuck until it moves more than J, then a jump of J.
    pos = out[-1]
    demand = [1.0, 1.0] + list(1.0 + np.arange(1, 16) * 0.015)
    out2 = np.array([valve(u) for u in demand])
    first_move = np.flatnonzero(out2 != pos)[0]
    assert demand[first_move] - 1.0 == pytest.approx(0.105)  # first excursion beyond J
    assert out2[first_move] - pos == pytest.approx(0.105)
    assert np.all(out2[:first_move] == pos)
    # Reversal: stuck until the demand has come back by more than S.
    pos, top = out2[-1], demand[-1]
    back = top - np.arange(1, 40) * 0.015
    out3 = np.array([valve(u) for u in back])
    first_move = np.flatnonzero(out3 != pos)[0]
    assert top - back[first_move] > S and top - back[first_move - 1] <= S
    np.testing.assert_allclose(out3[first_move:], back[first_move:] + (S - J) / 2)
    with pytest.raises(ValueError):
        StictionValve(0.1, 0.2, 0.0)


def test_stiction_makes_controller_hunt():
    clean = simulate("dc_motor", 8000, seed=0, reference=0.8)
    sticky = simulate("dc_motor", 8000, seed=0, reference=0.8, faults=["stiction:0.05@0"])
    assert sticky.u.std() > 5 * clean.u.std()


# ---- the other plants ------------------------------------------------------


def test_fopdt_discretisation_and_tuning():
    loop = fopdt()
    num, den, _ = signal.cont2discrete(([2.0], [20.0, 1.0]), 1.0, method="zoh")
    np.testing.assert_allclose(loop.process_a, den, rtol=1e-12)
    np.testing.assert_allclose(
        loop.process_b, np.r_[np.zeros(5), num.ravel()[1:]], rtol=1e-12, atol=1e-15
    )
    assert loop.dc_gain == pytest.approx(2.0)
    theta = 5.5  # five samples plus half a sample for the hold
    kc, ti = 20.0 / (2.0 * 2 * theta), min(20.0, 8 * theta)
    assert loop.controller == pytest.approx((kc * (1 + 1 / ti), -kc))
    assert fopdt(controller=(0.5, -0.4)).controller == (0.5, -0.4)


@pytest.mark.parametrize("tau1, tau2", [(15.0, 5.0), (8.0, 8.0)])
def test_sopdt_discretisation(tau1, tau2):
    loop = sopdt(gain=1.5, tau1=tau1, tau2=tau2, delay=3, dt=2.0)
    num, den, _ = signal.cont2discrete(([1.5], np.polymul([tau1, 1], [tau2, 1])), 2.0, method="zoh")
    np.testing.assert_allclose(loop.process_a, den, rtol=1e-9)
    np.testing.assert_allclose(
        loop.process_b, np.r_[np.zeros(3), num.ravel()[1:]], rtol=1e-7, atol=1e-12
    )
    assert loop.dc_gain == pytest.approx(1.5)


@pytest.mark.parametrize("kind", ["fopdt", "sopdt"])
def test_other_plants_stable_and_tracking(kind):
    loop = make_plant(kind, seed=5)
    tr = loop.run(12000)
    assert np.all(np.isfinite(tr.y)) and np.abs(tr.y).max() < 2.0
    assert abs(np.mean(tr.y - tr.r)) < 0.01
    # Settled on each level at the end of every half period.
    period = 300 if kind == "fopdt" else 400
    half = period // 2
    for start in range(0, 12000, half):
        seg = slice(start + half - 40, start + half)
        assert abs(np.mean(tr.y[seg] - tr.r[seg])) < 0.02
    assert np.ptp(tr.r) == 1.0


def test_make_plant_and_simulate_interfaces():
    with pytest.raises(ValueError, match="nope"):
        make_plant("nope")
    assert set(PLANTS) == {"dc_motor", "fopdt", "sopdt", "integrating"}
    assert all(isinstance(make_plant(k), ClosedLoop) for k in PLANTS)
    loop = sopdt(seed=3)
    loop.schedule(Fault("gain", at=100, magnitude=1.2))
    manual = loop.run(400)
    via = simulate("sopdt", 400, seed=3, faults=["gain:1.2@100"])
    np.testing.assert_array_equal(manual.y, via.y)
    tr = simulate(dc_motor(seed=1), 50)
    assert isinstance(tr, Trace) and len(tr) == 50
    with pytest.raises(TypeError):
        simulate(dc_motor(), 10, noise_std=0.1)


def test_trace_validation():
    with pytest.raises(ValueError):
        Trace(np.zeros(3), np.zeros(3), np.zeros(2), np.zeros(3))


def test_module_doctests():
    res = doctest.testmod(plants, optionflags=doctest.ELLIPSIS)
    assert res.attempted > 0 and res.failed == 0
