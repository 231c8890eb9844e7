"""The ARARX noise model, its whitening, and the undermodelling term under the noise filter."""

import numpy as np
import pytest
from scipy.signal import lfilter

from loopwatch.core.calibration import long_run_variance
from loopwatch.core.innovation import InnovationMonitor
from loopwatch.core.noise import (
    MAX_NOISE_POLE,
    ArarxModel,
    fit_ar,
    identify_ararx,
    noise_poles,
    select_noise_order,
    whiten,
)
from loopwatch.core.structure import select
from loopwatch.core.undermodelling import lagged_energy, weights
from loopwatch.sim.regulation import regulating_fopdt


def _ararx_record(n, d=(-0.8,), seed=0, a=0.9, b=0.2):
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.normal(size=n // 20 + 1), 20)[:n]
    v = lfilter([1.0], np.r_[1.0, d], 0.05 * rng.normal(size=n))
    y = lfilter([0.0, b], [1.0, -a], u) + lfilter([1.0], [1.0, -a], v)
    return u, y


def test_gls_recovers_process_and_noise_where_least_squares_is_biased():
    u, y = _ararx_record(20_000)
    m = identify_ararx(u, y, na=1, nb=1, nk=1, nd=1)
    assert m.arx.a[0] == pytest.approx(-0.9, abs=0.01)
    assert m.arx.b[0] == pytest.approx(0.2, abs=0.01)
    assert m.d[0] == pytest.approx(-0.8, abs=0.02)
    ls = identify_ararx(u, y, na=1, nb=1, nk=1, nd=0)
    assert abs(ls.arx.a[0] + 0.9) > 0.01  # plain least squares is biased here
    e = m.innovations(u, y)
    assert abs(np.corrcoef(e[1:], e[:-1])[0, 1]) < 0.03
    assert m.sigma2 == pytest.approx(0.05**2, rel=0.05)


def test_bic_picks_the_true_ar_order():
    rng = np.random.default_rng(4)
    x = lfilter([1.0], [1.0, -1.2, 0.5], rng.normal(size=20_000))
    order, bic, _, _ = select_noise_order(x, 8)
    assert order == 2 and set(bic) == set(range(9))
    d, s2 = fit_ar(x, 2)
    assert d == pytest.approx([-1.2, 0.5], abs=0.02) and s2 == pytest.approx(1.0, rel=0.03)


def _slow_load_equation_error(n, pole, seed):
    """A regulating loop's equation error: (1 - 0.95 q^-1) (AR(1) load + measurement noise)."""
    rng = np.random.default_rng(seed)
    load = lfilter([1.0], [1.0, -pole], 0.032 * np.sqrt(1 - pole**2) * rng.normal(size=n))
    return lfilter([1.0, -0.95], [1.0], load + 0.02 * rng.normal(size=n))


def test_the_noise_order_is_raised_until_a_slow_load_is_white():
    eps = _slow_load_equation_error(10_000, 0.99, 0)
    order, bic, ratios, held_out = select_noise_order(eps)
    short = min(bic, key=bic.__getitem__)
    assert short <= 10 < order <= 60
    limit = 1.0 + 2.0 * np.sqrt(4.0 * 497 / (3.0 * 9940))  # bandwidth n / 20 of 9,940 samples
    assert ratios[short] > 2.0 and ratios[order] <= limit
    assert all(ratios[p] > limit for p in ratios if p < order)
    # in a fresh record of the same load the long model's innovations are white at low
    # frequencies too, BIC's are not
    fresh = _slow_load_equation_error(100_000, 0.99, 1)
    lrv = {p: long_run_variance(whiten(fit_ar(eps, p)[0], fresh), 500) for p in (short, order)}
    var = {p: np.var(whiten(fit_ar(eps, p)[0], fresh)) for p in (short, order)}
    assert lrv[order] / var[order] < 1.5 < 2.0 < lrv[short] / var[short]


def test_a_correlation_the_held_out_part_does_not_show_keeps_bics_order():
    # the default regulating loop: a few set-point steps' transients correlate the training's
    # equation error over hundreds of samples, and the last 30 % of the record is white
    tr = regulating_fopdt(seed=1000).run(5000)
    s = select(tr.u, tr.y)
    limit = 1.0 + 2.0 * np.sqrt(4.0 / 60.0)  # two standard errors at a twentieth of the record
    assert s.criteria["noise_order_whiteness"][str(s.bic_noise_order)] > 2.0 > limit
    assert s.criteria["noise_order_held_out"] < limit
    assert s.nd == s.bic_noise_order


def test_an_order_at_the_stability_limit_is_not_a_candidate():
    eps = _slow_load_equation_error(20_000, 0.999, 2)
    order, bic, ratios, _ = select_noise_order(eps)
    short = min(bic, key=bic.__getitem__)
    for p in ratios:
        if p > short:
            assert np.max(np.abs(noise_poles(fit_ar(eps, p, start=60)[0]))) < MAX_NOISE_POLE
    assert order in ratios


def _wander(seed, n):
    return regulating_fopdt(seed=seed, load_pole=0.998, load_std=0.003).run(n)


def test_a_load_slower_than_the_record_leaves_the_loop_unsupported_not_whitened_away():
    # 5,000 samples hold 10 of the load's time constants: the long noise model whitens what
    # they show, and what BIC's order leaves of the load says that is too little
    tr = _wander(1090, 5000)
    mon = InnovationMonitor.fit(tr.u, tr.y, arl0=604_800, score=False)
    assert mon.structure.nd > 10 >= mon.structure.bic_noise_order
    assert not mon.supported
    assert "training samples are too few for the load disturbance" in mon.reason
    assert mon.calibration.params["disturbance_excursion"]


def test_a_raised_noise_order_at_the_stability_limit_falls_back_to_bics_and_says_so():
    tr = _wander(1092, 10_000)
    mon = InnovationMonitor.fit(tr.u, tr.y, arl0=604_800, score=False)
    s = mon.structure
    refused = s.criteria["noise_order_refused"]
    assert refused["order"] > s.nd == s.bic_noise_order == len(mon.model.d)
    assert refused["pole"] >= MAX_NOISE_POLE
    assert np.max(np.abs(noise_poles(mon.model.d))) < MAX_NOISE_POLE
    assert not mon.supported and "too few for the innovations' correlation" in mon.reason


def test_unstable_noise_filter_is_refused_with_the_reason():
    rng = np.random.default_rng(1)
    n = 5000
    u = np.repeat(rng.normal(size=n // 50), 50)
    # the equation error is a random walk: 1/D(q) needs a pole at 1
    y = lfilter([0.0, 0.2], [1.0, -0.9], u) + lfilter(
        [1.0], [1.0, -0.9], np.cumsum(0.05 * rng.normal(size=n))
    )
    with pytest.raises(ValueError, match="unstable or at the stability limit"):
        identify_ararx(u, y, na=1, nb=1, nk=1, nd=2)


def test_constant_input_and_short_records_are_refused():
    y = np.random.default_rng(0).normal(size=3000)
    with pytest.raises(ValueError, match="constant"):
        identify_ararx(np.ones(3000), y, na=1, nb=1, nk=1, nd=2)
    with pytest.raises(ValueError, match="too few"):
        identify_ararx(y[:10], y[:10], na=2, nb=2, nk=1, nd=1)


def test_whiten_is_the_fir_d_of_q():
    x = np.arange(6.0)
    assert whiten((0.5, -1.0), x).tolist() == (x[2:] + 0.5 * x[1:-1] - x[:-2]).tolist()
    assert noise_poles((-0.5,)).tolist() == [0.5]
    assert isinstance(ArarxModel, type)


def test_undermodelling_carries_over_to_the_filtered_input():
    """docs/method.md: an FIR error ``eta`` on u, filtered by D, is the same FIR on u_f = D u,
    so var(D eps)(k) = sigma_e2 + alpha sum lambda^i u_f(k-i)^2 (and not with the raw u)."""
    rng = np.random.default_rng(7)
    n, lags, alpha, lam, s2 = 400, 10, 0.04, 0.7, 0.01
    d = np.array([-1.3, 0.6])  # 1/D(q): a resonant AR(2) noise
    u = np.where(rng.random(n) < 0.05, 1.0, 0.0).cumsum() % 2 + 0.3 * rng.normal(size=n)
    uf = lfilter(np.r_[1.0, d], [1.0], u)  # D(q) u, zero initial conditions
    reps = 4000
    acc = np.zeros(n)
    for _ in range(reps):
        eta = rng.normal(size=lags) * np.sqrt(alpha * weights(lam, lags))
        e = np.sqrt(s2) * rng.normal(size=n)
        eps = lfilter(np.r_[0.0, eta], [1.0], u) + lfilter([1.0], np.r_[1.0, d], e)
        ef = lfilter(np.r_[1.0, d], [1.0], eps)
        # the identity itself, exact for causal filters from rest
        np.testing.assert_allclose(ef, lfilter(np.r_[0.0, eta], [1.0], uf) + e, atol=1e-9)
        acc += ef**2
    predicted = s2 + alpha * lagged_energy(uf**2, lam, lags)
    raw = s2 + alpha * lagged_energy(u**2, lam, lags)
    ratio = (acc / reps)[lags:] / predicted[lags:]
    # Monte Carlo: each sample's mean square has a relative error of about sqrt(2 / reps)
    assert abs(ratio.mean() - 1.0) < 0.01
    assert np.quantile(np.abs(ratio - 1.0), 0.95) < 4.5 * np.sqrt(2.0 / reps)
    wrong = (acc / reps)[lags:] / raw[lags:]
    assert np.quantile(np.abs(wrong - 1.0), 0.95) > 0.2  # the raw-input law does not fit
