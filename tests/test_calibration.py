"""Calibration on correlated training innovations, checked by Monte Carlo on fresh data."""

import numpy as np
import pytest
from scipy.signal import lfilter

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


def test_anticorrelated_innovations_keep_the_arl_their_long_run_variance_would_lose():
    # white measurement noise through A(q), partly whitened: an MA whose root is near 1. Its
    # long-run variance is a small fraction of its variance; a CUSUM held at 0 still makes its
    # short excursions with the variance (with the ratio as inflation the ARL was 2-5 samples)
    target = 2000.0
    train, fresh = _ma1(8000, -0.9, 1), _ma1(1_000_000, -0.9, 2)
    assert cal.long_run_variance(train) < 0.05 * np.var(train)
    calibrated = cal.calibrate(train, target, seed=0)
    assert calibrated.inflation["mean_up"] == calibrated.inflation["mean_down"] == 1.0
    assert _combined_arl(calibrated.tests, fresh) > 0.7 * target


def _slow(n, pole, share, seed):
    """White innovations plus a slow AR(1) part with ``share`` of their variance: what a load
    disturbance the noise model does not whiten leaves in them."""
    rng = np.random.default_rng(seed)
    x = lfilter([1.0], [1.0, -pole], rng.normal(size=n + 5000))[5000:]
    return (rng.normal(size=n) + x * np.sqrt(share * (1.0 - pole * pole))) / np.sqrt(1.0 + share)


def test_a_slow_part_of_the_innovations_is_measured_over_the_cusums_excursion():
    # its correlation lasts hundreds of samples: the mean CUSUMs' excursions to their
    # thresholds sum it over as long, and the ARL held only with the bandwidth that long (with
    # the default bandwidth of 4 n^(1/3) = 136 samples it was about 7,000 here)
    target = 20_000.0
    calibrated = cal.calibrate(_slow(40_000, 0.995, 0.1, 1), target, seed=0)
    assert calibrated.supported
    bandwidth = calibrated.params["bandwidth"]
    assert bandwidth["mean_up"] > cal.default_lag(40_000)
    # the mean tests: the bandwidth covers the excursion to the threshold it gives
    for t in sequential.design(target, inflation=calibrated.inflation)[:2]:
        assert bandwidth[t.name] >= t.h / -t.drift
    assert _combined_arl(calibrated.tests, _slow(1_000_000, 0.995, 0.1, 2)) > 0.7 * target


def test_the_inflations_own_error_is_in_the_thresholds(monkeypatch):
    # docs/method.md, "The inflation's own error": twelve training records of the same slow
    # process, each calibrated; the mean tests' inflation, at the bandwidths of 700-1,000
    # samples they need, is known to 22-26 %, and without that error in the thresholds 4 of the
    # 9 supported records' ARLs fell short of the target (0.71-0.91 of it); with it every one
    # holds
    target = 20_000.0
    fresh = _slow(1_000_000, 0.99, 0.1, 999)

    def arls() -> list[float]:
        cals = [cal.calibrate(_slow(20_000, 0.99, 0.1, 100 + s), target, seed=0) for s in range(12)]
        return [_combined_arl(c.tests, fresh) / target for c in cals if c.supported]

    held = arls()
    assert len(held) >= 6 and min(held) > 0.9
    monkeypatch.setattr(cal, "inflation_se", lambda bandwidth, n: 0.0)
    assert sum(a < 0.9 for a in arls()) >= 2


def test_a_record_too_short_for_the_innovations_correlation_cannot_support_its_arl():
    c = cal.calibrate(_slow(5000, 0.999, 0.05, 1), 2000.0, seed=0)
    assert not c.supported
    assert "5000 training samples are too few for the innovations' correlation" in c.reason
    assert c.params["bandwidth"]["mean_up"] == 250  # n / 20, short of the excursion


def test_a_disturbance_slower_than_the_record_is_refused_though_the_innovations_are_white():
    # a long noise model whitens what 5,000 samples show of a slow load; what a short one
    # leaves of it says the record is too short for the load
    z = _ma1(5000, 0.0, 4)
    slow = _slow(5000, 0.999, 0.05, 1)
    assert cal.calibrate(z, 2000.0, seed=0).supported
    c = cal.calibrate(z, 2000.0, seed=0, disturbance=slow)
    assert not c.supported
    assert "5000 training samples are too few for the load disturbance" in c.reason
    assert set(c.params["disturbance_excursion"]) == {"mean_up", "mean_down"}
    # a disturbance the record holds many times over says nothing against it
    quick = cal.calibrate(z, 2000.0, seed=0, disturbance=_ma1(5000, 0.3, 5))
    assert quick.supported and quick.params["disturbance_excursion"] == {}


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


@pytest.mark.parametrize(
    ("size", "block", "n", "seed"),
    [(5000, 68, 100_000, 0), (700, 1, 10_001, 1), (700, 700, 9_999, 2), (3000, 37, 50_003, 3)],
)
def test_bootstrap_alarms_are_those_of_the_formed_sample(size, block, n, seed):
    z = _ma1(size, 0.5, seed)
    zb = cal.block_bootstrap(z, n, block, np.random.default_rng(seed))
    starts = cal.block_starts(size, n, block, np.random.default_rng(seed))
    for t in sequential.design(2000.0):
        # the design's threshold (rare alarms) and low ones (several alarms in a block)
        for h in (t.h, 0.5 * t.h, 2.0):
            expected = t.alarms(zb, h)
            got = cal.bootstrap_alarms(t.increments(z), starts, block, n, h)
            assert got == expected, (t.name, h)
            first = cal.bootstrap_alarms(t.increments(z), starts, block, n, h, limit=3)
            assert first == expected[:3], (t.name, h)
    assert len(cal.bootstrap_alarms(z - 0.25, starts, block, n, 4.0)) > 10


def test_a_bootstrap_that_alarms_often_stops_at_its_count_and_keeps_its_thresholds(monkeypatch):
    # white innovations with a burst of three 8-sigma samples every 300 (one alone cannot
    # alarm: the increments' cap): the variance tests cross thousands of times in the bootstrap
    # at the reduced threshold
    z = np.random.default_rng(5).normal(size=5000)
    for k in range(3):
        z[k::300] += 8.0
    z = (z - z.mean()) / z.std()
    capped = cal.calibrate(z, 604_800, seed=0)
    m = capped.params["bootstrap_samples"]
    cap = cal.MC_MAX_ALARMS
    assert m / capped.mc_arl["variance_up"] > cap  # the count was reached: the spacing's ARL
    monkeypatch.setattr(cal, "MC_MAX_ALARMS", 10**9)
    full = cal.calibrate(z, 604_800, seed=0)
    assert m / full.mc_arl["variance_up"] > 3 * cap  # all m samples: several times the count
    assert capped.mc_arl["variance_up"] != full.mc_arl["variance_up"]  # from the first alarms
    for a, b in zip(capped.tests, full.tests):
        # the first alarms' spacing estimates the same ARL: the thresholds agree to its error
        assert a.h == pytest.approx(b.h, rel=0.005), a.name


def test_window_extrema_against_their_definition():
    p = np.cumsum(np.random.default_rng(4).normal(size=200) - 0.1)
    for w in (1, 2, 7, 64, 69):
        top, low, rise = cal._window_extrema(p, w)
        assert len(top) == len(p) - w + 1
        for st in range(0, len(top), 7):
            x = p[st : st + w]
            best = max(x[b] - x[a] for a in range(w) for b in range(a, w))
            assert (top[st], low[st], rise[st]) == (x.max(), x.min(), best)
