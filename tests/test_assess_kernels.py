"""The assessments' fast computations against their plain textbook forms, on simulated records:
the bicoherence against its direct estimate, the curve fit against a least squares per half cycle
and shape, the Harris index's AR fit against the SVD's least squares."""

from __future__ import annotations

import numpy as np
import pytest

from loopwatch.assess import harris, stiction
from loopwatch.assess.signals import detrend
from loopwatch.sim.assess_cases import simulate_case

RECORDS = ("stiction_S3_J1", "external_60", "healthy_white", "aggressive")


def _error(name: str) -> np.ndarray:
    case = simulate_case(name, 3)
    return detrend(case.r - case.y, "e", 1)


def _direct_bicoherence(x: np.ndarray, segment: int) -> np.ndarray:
    """Every bifrequency's segments gathered, averaged: the estimator as written in the paper."""
    step, half = segment // 2, segment // 2
    k = (len(x) - segment) // step + 1
    seg = np.array([x[s * step : s * step + segment] for s in range(k)])
    spec = np.fft.rfft((seg - seg.mean(axis=1, keepdims=True)) * np.hanning(segment), axis=1)
    out = []
    for f1 in range(1, half):
        for f2 in range(1, f1 + 1):
            if f1 + f2 > half:
                continue
            pair, total = spec[:, f1] * spec[:, f2], spec[:, f1 + f2]
            num = abs(np.mean(pair * np.conj(total))) ** 2
            out.append((num, np.mean(abs(pair) ** 2) * np.mean(abs(total) ** 2)))
    num, den = np.array(out).T
    return num / (den + stiction.CONDITIONING * den.mean())


@pytest.mark.parametrize("name", RECORDS)
@pytest.mark.parametrize("segment", [64, 128])
def test_the_bicoherence_is_its_direct_estimate(name, segment):
    x = _error(name)
    fast, k = stiction.bicoherence(x, segment)
    assert k == (len(x) - segment) // (segment // 2) + 1
    np.testing.assert_allclose(fast, _direct_bicoherence(x, segment), rtol=0, atol=1e-12)


def _fit_error(x: np.ndarray, shape: np.ndarray) -> float:
    """Least squared error of ``c * shape + d`` by a least squares of its own."""
    design = np.c_[shape, np.ones_like(shape)]
    coef, *_ = np.linalg.lstsq(design, x, rcond=None)
    return float(np.sum((x - design @ coef) ** 2))


def _plain_fit_errors(x, a, lengths) -> tuple[float, float]:
    err_tri = err_sin = 0.0
    for start, n in zip(a, lengths):
        seg, s = x[start : start + n], (np.arange(n) + 0.5) / n
        tri = [np.where(s <= p, s / p, (1 - s) / (1 - p)) for p in stiction._PEAKS]
        sine = [np.sin(np.pi * s ** (np.log(0.5) / np.log(p))) for p in stiction._PEAKS]
        err_tri += min(_fit_error(seg, g) for g in tri)
        err_sin += min(_fit_error(seg, g) for g in sine)
    return err_tri, err_sin


def test_the_curve_fit_is_a_least_squares_per_half_cycle_and_shape():
    rng = np.random.default_rng(5)
    x = np.cumsum(rng.standard_normal(3000))
    # lengths repeated and not, the shortest the test admits (3), half cycles that overlap
    lengths = np.r_[rng.integers(3, 90, 40), [17] * 5, 3]
    a = rng.integers(0, len(x) - 90, len(lengths))
    fast = stiction._fit_errors(x, a, lengths)
    np.testing.assert_allclose(fast, _plain_fit_errors(x, a, lengths), rtol=1e-10)


@pytest.mark.parametrize("rows", [50, 1000])
def test_the_curve_fit_in_parts_is_the_curve_fit_at_once(rows, monkeypatch):
    # a long record's shapes are taken a bounded number of rows at a time: one length a part
    # (50, under most lengths), or several
    rng = np.random.default_rng(6)
    x = np.cumsum(rng.standard_normal(20000))
    lengths = rng.integers(3, 300, 120)
    a = rng.integers(0, len(x) - 300, len(lengths))
    at_once = stiction._fit_errors(x, a, lengths)
    monkeypatch.setattr(stiction, "_SHAPE_ROWS", rows)
    np.testing.assert_allclose(stiction._fit_errors(x, a, lengths), at_once, rtol=1e-12)
    np.testing.assert_allclose(at_once, _plain_fit_errors(x, a, lengths), rtol=1e-10)


@pytest.mark.parametrize("name", RECORDS)
def test_the_curve_fit_index_of_a_record_is_the_plain_fits(name):
    case = simulate_case(name, 3)
    u = detrend(case.u, "u", 1)
    period = 60.0 if name == "external_60" else 80.0
    out = stiction.curve_fit_test(u, period)
    assert out["figure"] is not None, out
    x = stiction._smooth(u - np.mean(u), max(int(stiction.SMOOTHING * period) | 1, 1))
    z = np.floor(stiction.zero_crossings(x)).astype(int) + 1
    a, b = z[:-1], z[1:]
    full = (b - a) >= max(stiction.MIN_HALF_CYCLE * period / 2, 3)
    err_tri, err_sin = _plain_fit_errors(x, a[full], (b - a)[full])
    assert out["figure"] == pytest.approx(err_sin / (err_sin + err_tri), rel=1e-10)


def _lagged(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(
        np.lib.stride_tricks.sliding_window_view(x, harris.AR_ORDER + 1)[:, ::-1]
    )


@pytest.mark.parametrize("name", RECORDS)
def test_the_ar_fit_is_the_svd_least_squares(name):
    case = simulate_case(name, 3)
    e = case.r - case.y
    lagged = _lagged(e - e.mean())
    svd, *_ = np.linalg.lstsq(lagged[:, 1:], lagged[:, 0], rcond=None)
    np.testing.assert_allclose(harris._ar_coefficients(lagged), svd, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("noise", [0.0, 1e-6])
def test_an_ill_conditioned_ar_fit_falls_back_to_the_svd(noise):
    # a sine is an AR(2): without noise the 25-lag normal equations are singular (no Cholesky
    # factor); with 1e-6 of noise they factor, but their solution is 1e-4 off the SVD's
    k = np.arange(3600)
    x = np.sin(2 * np.pi * k / 50.0) + noise * np.random.default_rng(0).standard_normal(len(k))
    lagged = _lagged(x)
    svd, *_ = np.linalg.lstsq(lagged[:, 1:], lagged[:, 0], rcond=None)
    np.testing.assert_array_equal(harris._ar_coefficients(lagged), svd)
    assert 0.0 <= harris.harris_index(x, 3) < 1e-10
