"""Structure selection: orders, dead time up to a bound, and noise order."""

import numpy as np
import pytest
from scipy.signal import lfilter

from loopwatch.core.structure import select
from loopwatch.sim.regulation import regulating_fopdt


def _plant(n, nk, seed=0, noise=0.05):
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.normal(size=n // 40 + 1), 40)[:n] + 0.2 * rng.normal(size=n)
    b = np.zeros(nk + 1)
    b[nk] = 0.15
    v = lfilter([1.0], [1.0, -0.7], noise * rng.normal(size=n))
    return u, lfilter(b, [1.0, -0.85], u) + lfilter([1.0], [1.0, -0.85], v)


@pytest.mark.parametrize("nk", [1, 9, 37])
def test_dead_time_and_noise_order_are_found(nk):
    s = select(*_plant(5000, nk))
    assert (s.na, s.nb, s.nk) == (1, 1, nk)
    assert s.nd >= 1                                    # the AR(1) equation error is seen
    assert len(s.criteria["delay"]) == 60 and set(s.criteria["noise_order_bic"]) >= {"0", "1"}


def test_the_regulating_loop_gets_its_dead_time_when_the_set_point_moves():
    # 5 samples of dead time + the hold; seed 11's set point moves by 0.005 only in its
    # training record, and then the dead time is not identifiable in closed loop (nk = 3)
    found = [select(*(lambda tr: (tr.u, tr.y))(regulating_fopdt(seed=s).run(5000))).nk
             for s in range(11, 16)]
    assert found.count(6) >= 4, found


def test_unidentifiable_training_is_refused_with_the_reason():
    u, y = _plant(5000, 59)
    with pytest.raises(ValueError, match="at the bound"):
        select(u, y, max_delay=59)
    with pytest.raises(ValueError, match="constant"):
        select(np.ones(5000), y)
    with pytest.raises(ValueError, match="too few"):
        select(u[:300], y[:300])
    with pytest.raises(ValueError, match="not finite"):
        select(np.r_[u[:-1], np.nan], y)
