"""The ARARX noise model, its whitening, and the undermodelling term under the noise filter."""

import numpy as np
import pytest
from scipy.signal import lfilter

from loopwatch.core.noise import (
    ArarxModel,
    fit_ar,
    identify_ararx,
    noise_poles,
    select_noise_order,
    whiten,
)
from loopwatch.core.undermodelling import lagged_energy, weights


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
    order, bic = select_noise_order(x, 8)
    assert order == 2 and set(bic) == set(range(9))
    d, s2 = fit_ar(x, 2)
    assert d == pytest.approx([-1.2, 0.5], abs=0.02) and s2 == pytest.approx(1.0, rel=0.03)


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
