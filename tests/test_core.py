"""The detector core against independent computations."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import lfilter
from scipy.stats import chi2, multivariate_normal, norm

from loopwatch import Detector, LoopSpec, NotFittedError
from loopwatch.core import kernel
from loopwatch.core.estimation import estimate, marginal_nll
from loopwatch.core.model import ArxModel, identify
from loopwatch.core.undermodelling import lag_matrix, lagged_energy, lagged_energy_by_pieces
from loopwatch.core.window import chi2_thresholds, scaled_thresholds, window_sums


def arx_data(n=4000, seed=0, a=(-0.7, 0.1), b=(0.5, 0.25), nk=2, noise=0.05):
    rng = np.random.default_rng(seed)
    u = rng.normal(size=n) + 2.0
    e = noise * rng.normal(size=n)
    # y = B/A u + 1/A e, simulated by an independent routine
    y = lfilter(np.r_[np.zeros(nk), b], np.r_[1.0, a], u - 2.0) + lfilter([1.0], np.r_[1.0, a], e)
    return u, y + 5.0, e


def spec(**kw):
    base = {
        "model": {"a": [-0.893], "b": [0.1067], "nk": 1},
        "undermodelling": {"lags": 20},
        "training": {"samples": 3000},
        "test": {"window": 500, "level": 0.05},
    }
    for key, value in kw.items():
        base[key] = {**base.get(key, {}), **value} if isinstance(value, dict) else value
    return LoopSpec.model_validate(base)


# -- model -------------------------------------------------------------------------------------


def test_identify_recovers_arx_coefficients_and_operating_point():
    u, y, e = arx_data()
    m = identify(u, y, na=2, nb=2, nk=2)
    assert np.allclose(m.a, (-0.7, 0.1), atol=0.02)
    assert np.allclose(m.b, (0.5, 0.25), atol=0.02)
    # the residual of the true model is the innovation itself
    true = ArxModel((-0.7, 0.1), (0.5, 0.25), 2, 2.0, 5.0)
    assert np.allclose(true.residuals(u, y), e[true.lag :], atol=1e-9)


def test_identify_rejects_an_input_that_excites_nothing():
    with pytest.raises(ValueError, match="excite"):
        identify(np.ones(500), np.arange(500.0) % 7, na=1, nb=1, nk=1)


def test_residual_uses_current_input_when_nk_is_zero():
    m = ArxModel((), (2.0,), 0)
    assert m.residuals(np.array([1.0, 2.0]), np.array([3.0, 3.0])).tolist() == [1.0, -1.0]


# -- undermodelling ----------------------------------------------------------------------------


def test_lagged_energy_is_the_direct_sum():
    rng = np.random.default_rng(3)
    u2 = rng.exponential(size=300)
    lam, lags = 0.83, 7
    direct = [sum(lam**i * u2[k - i] for i in range(1, lags + 1) if k - i >= 0) for k in range(300)]
    assert np.allclose(lagged_energy(u2, lam, lags), direct, rtol=1e-13, atol=0)


@pytest.mark.parametrize("lags", [1, 7, 8, 9, 16, 20, 33])
@pytest.mark.parametrize("n", [0, 1, 2, 5, 17, 400])
def test_lagged_energy_by_short_pieces_is_the_same_sum(lags, n):
    # the record pass's energy: convolutions of at most 8 taps, shifted and added; every term
    # is >= 0, so the other order of the sum moves it by a few units in the last place only
    rng = np.random.default_rng(lags * 1000 + n)
    u2 = rng.exponential(size=n) * np.repeat(10.0 ** rng.integers(-3, 3, size=n // 10 + 1), 10)[:n]
    ref = lagged_energy(u2, 0.91, lags)
    got = lagged_energy_by_pieces(u2, 0.91, lags)
    assert got.shape == ref.shape
    assert np.all(np.abs(got - ref) <= 8 * np.spacing(ref)), np.max(
        np.abs(got - ref) / np.spacing(ref)
    )
    assert lagged_energy_by_pieces(u2, 0.91, 0).tolist() == [0.0] * n


@pytest.mark.parametrize("lam", [0.3, 0.95, 0.999999])
def test_streaming_variance_recursion_matches_direct_sum_over_a_wide_dynamic_range(lam):
    # Inputs switching between amplitudes 1e2 and 1e-1 (1e6 in energy) stress a recursion that
    # subtracts; the periodic re-summation keeps it within 1e-9 of the direct sum.
    rng = np.random.default_rng(4)
    u_hist = rng.normal(size=30)
    u = np.where((np.arange(6000) // 700) % 2 == 0, 1e2, 1e-1) * rng.normal(size=6000)
    y = rng.normal(size=6000)
    model = ArxModel((-0.9,), (0.1,), 1)
    state = {**kernel.empty_state(model, 30, 50), "u2": (u_hist**2).tolist()}
    update = kernel.build(model, 1e-4, 1e-3, lam, 30, 50, state)
    got = np.array([update(float(a), float(b))[1] for a, b in zip(u, y)])
    energy = lagged_energy(np.concatenate((u_hist**2, u**2)), lam, 30)[30:]
    want = 1e-4 + 1e-3 * energy
    assert np.max(np.abs(got - want) / want) < 1e-9


# -- estimation --------------------------------------------------------------------------------


def test_woodbury_marginal_likelihood_equals_the_dense_formula():
    rng = np.random.default_rng(5)
    n, lags = 60, 6
    u = rng.normal(size=n + lags)
    eps = rng.normal(size=n)
    phi = lag_matrix(u, lags, lags)
    for sw, al, lam in [(0.5, 0.2, 0.7), (1e-3, 10.0, 0.3), (2.0, 1e-6, 0.99)]:
        cov = sw * np.eye(n) + phi @ np.diag(al * lam ** np.arange(1, lags + 1)) @ phi.T
        dense = -multivariate_normal(np.zeros(n), cov).logpdf(eps) - 0.5 * n * math.log(2 * math.pi)
        fast = marginal_nll(sw, al, lam, phi.T @ phi, phi.T @ eps, float(eps @ eps), n)
        assert fast == pytest.approx(dense, rel=1e-10)


def test_diagonal_estimate_reports_alpha_at_zero_when_there_is_no_undermodelling():
    rng = np.random.default_rng(6)
    u = rng.normal(size=5000)
    eps = 0.1 * rng.normal(size=4990)
    est = estimate(eps, u, 10)
    assert est.sigma_w2 == pytest.approx(0.01, rel=0.05)
    assert est.alpha < 1e-4 * 0.01
    assert any("alpha" in b for b in est.on_bound)


def test_known_noise_variance_is_fixed_and_lags_zero_disregards_undermodelling():
    rng = np.random.default_rng(7)
    u = rng.normal(size=3000)
    eps = rng.normal(size=2980) * 0.2
    fixed = estimate(eps, u, 20, noise_variance=0.03)
    assert fixed.sigma_w2 == 0.03
    none = estimate(eps[-2000:], u[-2000:], 0)
    assert none.alpha == 0.0 and none.sigma_w2 == pytest.approx(float(np.mean(eps[-2000:] ** 2)))


def test_estimation_rejects_bad_training_data():
    with pytest.raises(ValueError, match="not finite"):
        estimate(np.full(200, np.nan), np.ones(210), 10)
    with pytest.raises(ValueError, match="all zero"):
        estimate(np.zeros(200), np.ones(210), 10)
    with pytest.raises(ValueError, match="unknown estimator"):
        estimate(np.ones(200), np.ones(210), 10, estimator="bayes")


# -- the test ------------------------------------------------------------------------------------


@pytest.mark.parametrize("window,level", [(1, 0.05), (500, 0.05), (50, 0.001)])
def test_chi2_thresholds_are_scipys_quantiles(window, level):
    th = chi2_thresholds(window, level)
    assert th.lower == chi2.ppf(level / 2, window) and th.upper == chi2.ppf(1 - level / 2, window)
    assert th.mean_upper == pytest.approx(norm.ppf(1 - level / 2) * math.sqrt(window))


def test_window_sums_equal_a_sliding_sum():
    rng = np.random.default_rng(8)
    hist, x = rng.normal(size=7), rng.normal(size=100)
    ext = np.concatenate((hist, x))
    want = [ext[k + 1 : k + 8].sum() for k in range(100)]
    assert np.allclose(window_sums(hist, x, 7, block=13), want, rtol=1e-12)


def test_iid_normal_residuals_reject_at_the_nominal_level():
    # an independent check of decision (11): on white unit-variance z, windows reject at `level`
    rng = np.random.default_rng(9)
    th = chi2_thresholds(20, 0.05)
    z = rng.normal(size=(20000, 20))
    s = (z * z).sum(axis=1)
    assert 0.04 < np.mean((s < th.lower) | (s > th.upper)) < 0.06


def test_scaled_calibration_matches_correlated_residuals():
    # Gaussian MA(1) residuals with lag-1 correlation -0.44, as the paper's loop leaves them. Their
    # squares correlate at rho^2 = 0.19, so var S is about 1.39 * 2N and chi2(N) rejects near 9%
    # at a nominal 5%; the scaled thresholds bring the rate back near the level.
    rng = np.random.default_rng(10)
    n, window, level = 400_000, 100, 0.05
    w = rng.normal(size=n + 1)
    z = (w[1:] - 0.6 * w[:-1]) / math.sqrt(1.36)
    train, test = z[:20000], z[20000:]
    sums = window_sums(np.zeros(window), test * test, window)[window::window]
    for calibration, band in (("chi2", (0.06, 0.13)), ("scaled", (0.025, 0.08))):
        th = (
            chi2_thresholds(window, level)
            if calibration == "chi2"
            else scaled_thresholds(train, window, level)
        )
        rate = np.mean((sums < th.lower) | (sums > th.upper))
        assert band[0] <= rate <= band[1], (calibration, rate)


# -- the detector ------------------------------------------------------------------------------


def fitted(seed=0, **kw):
    u, y, _ = arx_data(seed=seed)
    s = spec(model={"a": None, "b": None, "na": 2, "nb": 2, "nk": 2}, **kw)
    return Detector(s).fit(u[:3000], y[:3000]), u[3000:], y[3000:]


def test_update_before_fit_is_a_clear_error():
    det = Detector(spec())
    with pytest.raises(NotFittedError):
        det.update(1.0, 2.0)
    with pytest.raises(NotFittedError):
        det.process([1.0], [2.0])


def test_non_finite_samples_are_rejected_without_touching_the_state():
    det, u, y = fitted()
    before = det.to_state()
    for bad in ((math.nan, 1.0), (1.0, math.inf), (-math.inf, math.inf)):
        with pytest.raises(ValueError, match="non-finite"):
            det.update(*bad)
    assert det.to_state() == before
    with pytest.raises(ValueError, match="sample 1 is not finite"):
        det.process([1.0, math.nan], [1.0, 1.0])


@settings(max_examples=25, deadline=None)
@given(
    cuts=st.lists(st.integers(0, 900), min_size=1, max_size=6),
    window=st.sampled_from([1, 7, 200]),
    lags=st.sampled_from([0, 3, 20]),
)
def test_streaming_equals_batch(cuts, window, lags):
    """Any interleaving of update() and process() gives the numbers of one process()."""
    u, y, _ = arx_data(n=4000, seed=11)
    s = spec(
        model={"a": [-0.7, 0.1], "b": [0.5, 0.25], "nk": 2, "u0": 2.0, "y0": 5.0},
        undermodelling={"lags": lags},
        test={"window": window},
    )
    ref = Detector(s).fit(u[:3000], y[:3000])
    mixed = Detector.from_state(ref.to_state())
    want = ref.process(u[3000:], y[3000:])
    got = {k: [] for k in ("residual", "variance", "statistic", "mean_statistic", "alarm")}
    k, streaming = 3000, True
    for cut in sorted(cuts) + [1000]:
        end = 3000 + cut
        if end <= k:
            continue
        if streaming:
            for a, b in zip(u[k:end], y[k:end]):
                mixed.update(float(a), float(b))
                for f in got:
                    got[f].append(getattr(mixed, f))
        else:
            out = mixed.process(u[k:end], y[k:end])
            for f in got:
                got[f].extend(getattr(out, f).tolist())
        k, streaming = end, not streaming
    for f in ("residual", "variance", "statistic", "mean_statistic"):
        np.testing.assert_allclose(got[f], getattr(want, f), rtol=1e-9, atol=1e-9, equal_nan=True)
    assert np.array_equal(got["alarm"], want.alarm)


def test_state_round_trips_through_msgpack_and_continues_exactly():
    det, u, y = fitted(seed=12, test={"window": 50})
    for a, b in zip(u[:123], y[:123]):
        det.update(float(a), float(b))
    clone = Detector.from_state(msgpack.unpackb(msgpack.packb(det.to_state())))
    assert clone.params() == det.params()
    for a, b in zip(u[123:400], y[123:400]):
        r1, r2 = det.step(float(a), float(b)), clone.step(float(a), float(b))
        assert r1 == r2 or (r1[:2] == r2[:2] and math.isnan(r1[2]) and math.isnan(r2[2]))


def test_unfitted_state_round_trips_and_wrong_versions_are_refused():
    det = Detector(spec())
    clone = Detector.from_state(msgpack.unpackb(msgpack.packb(det.to_state())))
    assert not clone.fitted and clone.spec == det.spec
    with pytest.raises(ValueError, match="version"):
        Detector.from_state({**det.to_state(), "version": 99})


def test_statistic_is_nan_until_the_window_is_full_then_reset_empties_it():
    det, u, y = fitted(test={"window": 10})
    stats = [det.update(float(a), float(b)).statistic for a, b in zip(u[:12], y[:12])]
    assert all(math.isnan(s) for s in stats[:9]) and not any(math.isnan(s) for s in stats[9:])
    det.reset_window()
    assert math.isnan(det.update(float(u[12]), float(y[12])).statistic)


@pytest.mark.parametrize("phase", [0, 17, 49])
def test_a_filling_window_saved_at_any_ring_phase_fills_after_the_samples_it_lacks(phase):
    # an older version kept a filling window wherever its ring stood: the state says so in
    # "phase", and the restored window must still be full exactly N samples after it began
    det, u, y = fitted(seed=3, test={"window": 50})
    det.reset_window()
    for a, b in zip(u[:20], y[:20]):
        det.update(float(a), float(b))
    state = det.to_state()
    assert state["kernel"]["filled"] == 20
    state["kernel"]["phase"][1] = phase
    clone = Detector.from_state(state)
    for k, (a, b) in enumerate(zip(u[20:200], y[20:200])):
        r1, r2 = det.step(float(a), float(b)), clone.step(float(a), float(b))
        assert r1[:2] == r2[:2]
        assert math.isnan(r2[2]) == (k < 29), k  # the 50th sample since the reset is the first
        assert math.isnan(r1[2]) or r1[2:] == pytest.approx(r2[2:], rel=1e-12)
    assert clone.to_state()["kernel"]["filled"] == 50


def test_window_of_one_is_the_squared_normalised_residual():
    det, u, y = fitted(test={"window": 1})
    residual, variance, statistic, _ = det.step(float(u[0]), float(y[0]))
    assert statistic == pytest.approx(residual**2 / variance, rel=1e-12)
    assert (det.thresholds.lower, det.thresholds.upper) == pytest.approx(
        tuple(chi2.ppf([0.025, 0.975], 1))
    )


def test_marginal_likelihood_inflates_alpha_under_feedback_on_the_papers_loop():
    # The paper's closed loop: u(t-1) carries w(t-1) through the controller, so the marginal
    # (open-loop) likelihood explains noise with undermodelling. Measured: alpha about 6-40
    # against about 1e-5 for the diagonal likelihood.
    from loopwatch.sim import plants

    train = plants.dc_motor(seed=0).run(3000)
    fits = {}
    for est in ("diagonal", "marginal"):
        s = spec(undermodelling={"lags": 20, "estimator": est}, training={"samples": 3000})
        fits[est] = Detector(s).fit(train.u, train.y)
    d, m = fits["diagonal"].noise, fits["marginal"].noise
    assert 1e-6 < d.alpha < 1e-4 and m.alpha > 1.0
    assert m.alpha / d.alpha > 1e5
    assert any("lambda at its upper bound" in b for b in d.on_bound)
    # the thresholds that follow: marginal variances far above the residuals' real ones
    test = plants.dc_motor(seed=1).run(5000)
    for est, det in fits.items():
        out = det.process(test.u, test.y)
        ratio = float(np.mean(out.residual**2 / out.variance))
        assert (0.3 < ratio < 3.0) if est == "diagonal" else ratio < 0.05, (est, ratio)


def test_update_returns_the_detector_with_read_only_results():
    det, u, y = fitted(test={"window": 5})
    r = det.step(float(u[0]), float(y[0]))  # the bare kernel: the attributes stay as they were
    assert math.isnan(det.residual) and det.alarm is False
    assert det.update(float(u[1]), float(y[1])) is det
    assert math.isfinite(det.residual) and det.variance > 0 and math.isnan(r[2])
    for _ in range(5):
        det.update(float(u[2]), float(y[2]))
    assert math.isfinite(det.statistic) and math.isfinite(det.mean_statistic)
    assert det.alarm == det.thresholds.rejects(det.statistic, det.mean_statistic)[0]
    for name in ("residual", "variance", "statistic", "mean_statistic", "alarm", "mean_alarm"):
        with pytest.raises(AttributeError):
            setattr(det, name, 0.0)
    with pytest.raises(NotFittedError):
        Detector(spec()).step(1.0, 2.0)
    twin = Detector.from_state(det.to_state())  # never updated: its results are its own
    assert math.isnan(twin.residual) and twin.update(float(u[3]), float(y[3])) is twin


@pytest.mark.parametrize("window", [5, 100])  # the window's exact re-summation: Python's, numpy's
def test_the_attributes_are_what_the_bare_kernel_of_a_twin_returns(window):
    det, u, y = fitted(test={"window": window})
    twin = Detector.from_state(det.to_state())  # its step() has the daemon's rings, an array
    for a, b in zip(u[:12].tolist(), y[:12].tolist()):
        got = det.update(a, b)
        want = twin.step(a, b)
        assert (got.residual, got.variance) == want[:2]
        np.testing.assert_equal((got.statistic, got.mean_statistic), want[2:])
    # a vectorised pass goes on from the same state; the residual stays the last update()'s
    residual = det.residual
    det.process(u[12:40], y[12:40])
    twin.process(u[12:40], y[12:40])
    assert det.residual == residual
    for a, b in zip(u[40:400].tolist(), y[40:400].tolist()):  # past both rings' wrap
        np.testing.assert_equal(det.update(a, b).statistic, twin.step(a, b)[2])
    assert math.isfinite(det.statistic)
    det.reset_window()
    assert math.isnan(det.statistic) and math.isfinite(det.residual)


def test_process_with_a_tested_mask_restarts_the_window_after_untested_runs():
    det, u, y = fitted(test={"window": 20})
    twin = Detector.from_state(det.to_state())
    tested = np.ones(200, bool)
    tested[50:60] = False
    out = det.process(u[:200], y[:200], tested=tested)
    assert np.isnan(out.statistic[50:60]).all() and not out.alarm[50:60].any()
    # after the untested run the window fills again from empty: 19 samples without a statistic
    assert np.isnan(out.statistic[60:79]).all() and np.isfinite(out.statistic[79:]).all()
    # the model's history went on through the untested run: residuals as without the mask
    ref = twin.process(u[:200], y[:200])
    np.testing.assert_allclose(out.residual[60:], ref.residual[60:], rtol=1e-12)
    with pytest.raises(ValueError, match="tested has shape"):
        det.process(u[:3], y[:3], tested=[True])
