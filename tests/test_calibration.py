"""Calibration on correlated training innovations, checked by Monte Carlo on fresh data."""

import numpy as np
import pytest

from loopwatch.core import calibration as cal
from loopwatch.core import sequential


def _ma1(n, c, seed):
    e = np.random.default_rng(seed).normal(size=n + 1)
    return (e[1:] + c * e[:-1]) / np.sqrt(1.0 + c * c)


def _combined_arl(tests, z):
    rate = sum(len(sequential.alarms(t.increments(z), t.h)) for t in tests) / len(z)
    return 1.0 / rate if rate else np.inf


def test_long_run_variance_and_bootstrap():
    x = _ma1(200_000, 0.8, 0)
    assert cal.long_run_variance(x) == pytest.approx((1.8**2) / 1.64, rel=0.05)
    b = cal.block_bootstrap(np.arange(100.0), 1000, 10, np.random.default_rng(0))
    assert len(b) == 1000 and np.all(np.diff(b.reshape(100, 10), axis=1) == 1.0)
    with pytest.raises(ValueError, match="block length"):
        cal.block_bootstrap(np.arange(5.0), 10, 6, np.random.default_rng(0))


def test_calibration_holds_the_arl_where_the_white_design_does_not():
    target = 2000.0
    train = _ma1(8000, 0.6, 1)  # correlated training innovations
    fresh = _ma1(1_000_000, 0.6, 2)  # the same process, unseen
    calibrated = cal.calibrate(train, target, seed=0)
    white = sequential.design(target)
    arl_cal = _combined_arl(calibrated.tests, fresh)
    arl_white = _combined_arl(white, fresh)
    assert arl_white < 0.6 * target  # the white design is liberal here
    assert arl_cal > 0.7 * target  # the calibrated one holds (or is above)
    assert all(c.h >= w.h for c, w in zip(calibrated.tests, white))
    assert calibrated.supported and calibrated.inflation["mean_up"] > 1.3


def test_a_short_record_cannot_support_a_long_arl():
    c = cal.calibrate(_ma1(300, 0.3, 3), 1e7, seed=0)
    assert not c.supported
    assert "300 training samples cannot support arl0=1e+07" in c.reason
    ok = cal.calibrate(_ma1(20_000, 0.0, 3), 2000.0, seed=0)
    assert ok.supported and ok.reason == ""


def test_bad_training_innovations_are_refused():
    with pytest.raises(ValueError, match="too few"):
        cal.calibrate(np.zeros(50), 1000.0)
    z = _ma1(1000, 0.0, 0)
    z[5] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        cal.calibrate(z, 1000.0)
