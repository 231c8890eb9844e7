"""The local-approach score test: its level on data the model describes, and its power."""

import numpy as np
import pytest
from scipy.signal import lfilter

from loopwatch.core.local import ScoreTest, score_directions
from loopwatch.core.noise import identify_ararx


def _record(n, seed, gain=1.0):
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.normal(size=n // 25 + 1), 25)[:n]
    v = lfilter([1.0], [1.0, -0.5], 0.05 * rng.normal(size=n))
    return u, lfilter([0.0, 0.1 * gain], [1.0, -0.9], u) + lfilter([1.0], [1.0, -0.9], v)


def test_level_on_blocks_of_a_correctly_modelled_loop():
    u, y = _record(10_000, 0)
    m = identify_ararx(u, y, na=1, nb=1, nk=1, nd=1)
    test = ScoreTest.fit(m, u, y, block=200, arl0=200 / 0.05)  # level 0.05 per block
    assert test.dof == 2 and test.level == pytest.approx(0.05)
    stats = test.statistics(m, *_record(200 * 600, 1))
    rejected = float(np.mean(stats > test.threshold))
    assert 0.02 < rejected < 0.09  # binomial s.e. about 0.009


def test_a_gain_change_moves_the_score_not_only_the_variance():
    u, y = _record(10_000, 2)
    m = identify_ararx(u, y, na=1, nb=1, nk=1, nd=1)
    test = ScoreTest.fit(m, u, y, block=500, arl0=1e6)
    uf, yf = _record(5000, 3, gain=1.3)
    assert np.all(test.statistics(m, uf, yf) > test.threshold)
    e = m.innovations(uf, yf)
    assert abs(e.var() / m.sigma2 - 1.0) < 0.25  # the variance has hardly moved
    assert score_directions(m, uf, yf).shape == (len(e), 2)


def test_unexcited_regressor_and_short_records_are_refused():
    u, y = _record(10_000, 4)
    m = identify_ararx(u, y, na=1, nb=1, nk=1, nd=1)
    with pytest.raises(ValueError, match="too few"):
        ScoreTest.fit(m, u[:1000], y[:1000], block=500, arl0=1e6)
    with pytest.raises(ValueError, match="singular"):
        ScoreTest.fit(m, np.full(10_000, m.arx.u0), y, block=500, arl0=1e6)
    with pytest.raises(ValueError, match="must exceed"):
        ScoreTest.fit(m, u, y, block=500, arl0=100)
