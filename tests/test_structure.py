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
    assert s.nd >= 1  # the AR(1) equation error is seen
    assert len(s.criteria["delay"]) == 60 and set(s.criteria["noise_order_bic"]) >= {"0", "1"}


def test_the_regulating_loop_gets_its_dead_time_when_the_set_point_moves():
    # 5 samples of dead time + the hold; seed 11's set point moves by 0.005 only in its
    # training record, and then the dead time is not identifiable in closed loop (nk = 3)
    found = [
        select(*(lambda tr: (tr.u, tr.y))(regulating_fopdt(seed=s).run(5000))).nk
        for s in range(11, 16)
    ]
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


def _auto_spec(**model):
    from loopwatch import LoopSpec

    return LoopSpec.model_validate(
        {
            "model": {"na": "auto", "nb": "auto", "nk": "auto", **model},
            "training": {"samples": 5000},
        }
    )


@pytest.mark.slow
def test_detector_with_auto_orders_reports_its_choice_and_keeps_it_in_its_state():
    import msgpack

    from loopwatch import Detector

    tr = regulating_fopdt(seed=12).run(5000)
    spec = _auto_spec()
    det = Detector(spec).fit(tr.u, tr.y)
    chosen = det.params()["training"]["structure"]
    assert chosen["nk"] == det.model.nk == 6
    assert (chosen["na"], chosen["nb"]) == (len(det.model.a), len(det.model.b))
    assert len(chosen["criteria"]["delay"]) == 60
    back = Detector.from_state(msgpack.unpackb(msgpack.packb(det.to_state())), spec)
    assert back.params()["training"]["structure"] == chosen
    # a given order is kept, the others searched
    fixed = Detector(_auto_spec(na=1)).fit(tr.u, tr.y)
    assert len(fixed.model.a) == 1 and fixed.model.nk in (5, 6)  # first order: 5 fits best


def test_auto_orders_that_cannot_be_identified_fail_the_training_with_the_reason():
    from loopwatch.monitor.commissioning import train

    u, y = _plant(5000, 60)  # the dead time is at the search's bound
    reason = train(_auto_spec(), np.arange(5000.0), u, y)
    assert isinstance(reason, str) and "at the bound of its search (60 samples)" in reason
    reason = train(_auto_spec(), np.arange(5000.0), np.ones(5000), y)
    assert isinstance(reason, str) and "constant" in reason


def test_auto_is_refused_with_coefficients():
    from pydantic import ValidationError

    from loopwatch import LoopSpec

    with pytest.raises(ValidationError, match="'auto' orders are for an identified model"):
        LoopSpec.model_validate({"model": {"a": [-0.9], "b": [0.1], "nk": "auto"}})


def _lstsq_criterion(ud, yd, na, nb, nk, nd, split, start):
    """The criterion by ``lstsq`` on the formed regressors, as the search computed it before."""
    from loopwatch.core.noise import fit_ar, whiten

    n = len(yd)
    phi = np.column_stack(
        [-yd[start - i : n - i] for i in range(1, na + 1)]
        + [ud[start - nk - j : n - nk - j] for j in range(nb)]
    )
    target, m = yd[start:], split - start
    theta = np.linalg.lstsq(phi[:m], target[:m], rcond=None)[0]
    eps = target - phi @ theta
    if nd:
        d, _ = fit_ar(eps[:m], nd)
        theta = np.linalg.lstsq(whiten(d, phi[:m]), whiten(d, target[:m]), rcond=None)[0]
        eps = whiten(d, target - phi @ theta)[m - nd :]
    else:
        eps = eps[m:]
    return len(eps) * np.log(np.mean(eps * eps)) + (na + nb + nd) * np.log(len(eps))


@pytest.mark.parametrize("nd", [0, 1, 4])
def test_the_batched_criteria_are_the_least_squares_ones(nd):
    from loopwatch.core.structure import criteria

    # closed loop (collinear regressors at short delays) and an open-loop plant
    tr = regulating_fopdt(seed=3).run(3000)
    for u, y in ((tr.u, tr.y), _plant(3000, 9, seed=4)):
        ud, yd = u - u.mean(), y - y.mean()
        start, split = 40, 2000
        cands = [(2, 2, k) for k in range(1, 30)] + [(a, b, 6) for a in (0, 1, 3) for b in (1, 3)]
        got = criteria(ud, yd, cands, nd, split, start)
        want = [_lstsq_criterion(ud, yd, *c, nd, split, start) for c in cands]
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=0)
