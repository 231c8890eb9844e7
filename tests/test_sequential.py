"""CUSUMs and Siegmund's approximation, checked by Monte Carlo on white data."""

import dataclasses
import math

import numpy as np
import pytest

from loopwatch.core import sequential
from loopwatch.core.sequential import (
    alarms,
    cusum_path,
    design,
    run_lengths,
    siegmund_arl,
    siegmund_threshold,
)


def _loop_cusum(s, h):
    g, out = 0.0, []
    for k, x in enumerate(s):
        g = max(0.0, g + x)
        if g > h:
            out.append(k)
            g = 0.0
    return out


def test_vectorised_cusum_equals_the_recursion():
    s = np.random.default_rng(0).normal(-0.2, 1.0, size=30_000)
    assert alarms(s, 3.0, block=1000) == _loop_cusum(s, 3.0)
    assert alarms(s, 3.0) == _loop_cusum(s, 3.0)
    # a chunk that starts from a carried g0 > 0
    np.testing.assert_allclose(cusum_path(np.array([-0.5, -1.0, 2.0]), 1.0), [0.5, 0.0, 2.0])
    g = cusum_path(s[:500])
    ref, acc = [], 0.0
    for x in s[:500]:
        acc = max(0.0, acc + x)
        ref.append(acc)
    np.testing.assert_allclose(g, ref, atol=1e-9)


def test_a_tests_chunked_alarms_equal_the_whole_records():
    # Cusum.alarms forms the increments chunk by chunk, in reused buffers: the same indices as
    # alarms() on the whole record's increments, with the held samples' increments at 0
    rng = np.random.default_rng(5)
    z = rng.normal(size=70_001) * np.repeat(rng.uniform(0.7, 1.6, size=71), 1000)[:70_001]
    held = rng.random(len(z)) < 0.1
    for t in design(arl0=2_000):
        assert t.alarms(z) == alarms(t.increments(z), t.h)
        assert t.alarms(z, 0.5 * t.h) == alarms(t.increments(z), 0.5 * t.h)
        assert t.alarms(z, held=held) == alarms(np.where(held, 0.0, t.increments(z)), t.h)
        assert len(t.alarms(z)) > 0
    assert design(arl0=2_000)[0].alarms(np.zeros(0)) == []


@pytest.mark.parametrize("name", ["mean_up", "mean_down", "variance_up", "variance_down"])
def test_siegmund_thresholds_hold_their_arl_on_white_data(name):
    # a target small enough to count many run lengths: 400 alarms expected per test
    (t,) = [c for c in design(arl0=500.0) if c.name == name]  # each test gets 4 x 500
    z = np.random.default_rng(11).normal(size=800_000)
    # the approximation is of the increments without their cap (a test with no threshold)
    rl = run_lengths(dataclasses.replace(t, h=math.inf).increments(z), t.h)
    measured = rl.mean()
    # the approximation errs on the safe side for the skewed variance increments (measured
    # up to about 25 % longer); the Monte Carlo standard error of ~400 roughly exponential run
    # lengths is about 5 %
    assert 0.8 * 2000.0 < measured < 1.4 * 2000.0, (name, measured, len(rl))
    # the cap at half the threshold only lengthens the run lengths: here, where the threshold
    # is low, the variance increase's by about a fifth
    capped = run_lengths(t.increments(z), t.h).mean()
    assert measured <= capped < 2.0 * measured, (name, measured, capped)


def test_gaussian_moments_are_wrong_for_the_variance_tests():
    """The adjustment coefficient matters: Gaussian moments give a much lower real ARL."""
    (t,) = [c for c in design(arl0=500.0) if c.name == "variance_up"]
    h_gauss = siegmund_threshold(2000.0, t.drift, t.spread)  # omega = -2 mu / sigma^2
    z = np.random.default_rng(2).normal(size=400_000)
    assert run_lengths(t.increments(z), h_gauss).mean() < 0.6 * 2000.0


def test_threshold_inverts_the_arl():
    h = siegmund_threshold(1e6, -0.25, 1.0, 0.5)
    assert siegmund_arl(-0.25, 1.0, h, 0.5) == pytest.approx(1e6, rel=1e-6)
    assert siegmund_arl(0.0, 1.0, 2.0) == pytest.approx((2.0 + sequential.OVERSHOOT) ** 2)


def test_combined_arl_is_split_between_the_tests():
    tests = design(arl0=10_000)
    assert 1.0 / sum(1.0 / t.arl() for t in tests) == pytest.approx(10_000, rel=1e-6)
    wider = design(arl0=10_000, inflation={"mean_up": 2.0})
    assert wider[0].h > tests[0].h and wider[1].h == tests[1].h


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="negative drift"):
        siegmund_threshold(100.0, 0.1, 1.0)
    with pytest.raises(ValueError, match="spread"):
        siegmund_arl(-0.1, 0.0, 1.0)
    with pytest.raises(ValueError, match="shift > 0"):
        design(1000.0, shift=0.0)
    with pytest.raises(ValueError, match="inflation"):
        design(1000.0, inflation={"mean_up": -1.0})
    assert math.isinf(siegmund_arl(-5.0, 0.1, 1e4))


def test_no_single_sample_alarms_alone():
    # a spike of the measurement: no increment is more than half the threshold, so from rest
    # one sample cannot alarm; two reach the threshold (over it or not by rounding), a third
    # crosses it
    for t in design(arl0=604_800)[:3]:  # the variance decrease's increment is below 0.35
        spike = np.zeros(200)
        spike[100] = 1e3 * t.sign
        assert alarms(t.increments(spike), t.h) == [], t.name
    up = next(t for t in design(arl0=604_800) if t.name == "variance_up")
    burst = np.zeros(200)
    burst[100:103] = 1e3
    assert alarms(up.increments(burst), up.h) in ([101], [102])
