"""The streaming kernel over a batch, in numpy: what :mod:`loopwatch.core.innovation_kernel`'s
``update`` gives sample by sample, for many samples at once, and the kernel's state after them.

:func:`run` reads the kernel's cells (:func:`~loopwatch.core.innovation_kernel.export`), the
histories the filters need, and computes the batch in numpy: the equation error and the filters
term by term in the kernel's order, the input's lagged energy and change sums exactly (as the
kernel's own exact sums every L samples), the CUSUMs by their max-plus path
(:func:`~loopwatch.core.sequential.cusum_path`), restarted after each crossing. Its numbers
equal the kernel's to rounding (the sums in another order): ``tests/test_innovation_batch.py``
holds it to the kernel sample by sample, and the kernel built from the state it returns goes on
as the per-sample kernel would.

A kernel whose histories are not yet full (the first ``model.lag`` samples) is left to the
per-sample path: :func:`run` returns None for it.
"""

from __future__ import annotations

import math

import numpy as np

from loopwatch.core import innovation_kernel, sequential
from loopwatch.core.innovation import InnovationMonitor
from loopwatch.core.undermodelling import lagged_energy

#: ``(innovation, variance, z, alarm mask, variance statistic, mean statistic)``, as arrays
Rows = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def run(
    monitor: InnovationMonitor,
    state: innovation_kernel.InnovationState,
    u: np.ndarray,
    y: np.ndarray,
    tested: np.ndarray,
) -> tuple[Rows, innovation_kernel.InnovationState] | None:
    """The kernel of ``monitor`` in ``state`` over samples ``u, y`` (``tested`` False: the
    filters carry on, the CUSUMs stand): its rows and its state after them; None where the
    kernel's histories are still filling. Raises ValueError for a non-finite sample."""
    m, arx = monitor.model, monitor.model.arx
    if int(state["filled"]) < m.lag or len(u) == 0:
        return None
    bad = ~np.isfinite(u + y)
    if bad.any():
        k = int(bad.argmax())
        raise ValueError(f"non-finite sample u={float(u[k])!r}, y={float(y[k])!r}")
    n, na, nd, nk, nb = len(u), len(arx.a), len(m.d), arx.nk, len(arx.b)
    nr = nk + nb - 1
    ud, yd = np.asarray(u, float) - arx.u0, np.asarray(y, float) - arx.y0
    # the histories, oldest first: past inputs (named cells or the ring), outputs, eps
    if "uring" in state:
        ring, pr = state["uring"], int(state["pr"])
        past_u = [float(ring[(pr - j) % len(ring)]) for j in range(nr, 0, -1)]
    else:
        past_u = [float(state[f"u_{j}"]) for j in range(max(nd, nr), 0, -1)]
    u_all = np.concatenate((past_u, ud))
    y_all = np.concatenate(([float(state[f"y_{j}"]) for j in range(na, 0, -1)], yd))
    h0 = len(past_u)
    # the kernel's sums, term by term in its order: the same numbers
    eps = y_all[na:]
    for i, c in enumerate(arx.a, 1):
        eps = eps + c * y_all[na - i : na - i + n]
    for j, c in enumerate(arx.b):
        eps = eps - c * u_all[h0 - nk - j : h0 - nk - j + n]
    p_all = np.concatenate(([float(state[f"p_{j}"]) for j in range(nd, 0, -1)], eps))
    e, uf = eps, ud
    for i, c in enumerate(m.d, 1):
        e = e + c * p_all[nd - i : nd - i + n]
        uf = uf + c * u_all[h0 - i : h0 - i + n]
    noise = monitor.noise
    lags, hold_change, window, change = innovation_kernel.layout(monitor)
    pu = int(state.get("pu", 0))
    new: innovation_kernel.InnovationState = dict(state)
    xx = None
    if change or hold_change:
        x = np.diff(np.r_[float(state["q"]), uf])
        xx = x * x
        new["q"] = float(uf[-1])
    if lags:
        sq = xx if change else uf * uf
        assert sq is not None
        sq_all = np.r_[_chronological(state["er"], pu), sq]
        # one sample ahead: the energy the next sample starts from, the kernel's s
        energy = lagged_energy(sq_all, float(noise.lam), lags, ahead=1)
        var = noise.sigma_w2 + noise.alpha * energy[lags:-1]
        new["er"], new["s"], new["h"] = sq_all[-lags:].tolist(), float(energy[-1]), 0.0
    else:
        var = np.full(n, noise.sigma_w2)
    far = np.zeros(n, bool)
    if math.isfinite(monitor.variance_max):
        far |= var > monitor.variance_max
    if hold_change:
        assert xx is not None
        c_all = np.r_[_chronological(state["cr"], pu), xx]
        # the sums of the last L changes with this one: the lagged sums one sample on
        csum = lagged_energy(c_all, 1.0, window, ahead=1)[window + 1 :]
        far |= csum > monitor.change_max
        new["cr"], new["c"], new["hc"] = c_all[-window:].tolist(), float(csum[-1]), 0.0
    if window:
        new["pu"] = 0
    sd = np.sqrt(var)
    z = e / sd
    bias = monitor._allowance(uf, sd)
    held = ~tested | (far if monitor.hold_outside else False)
    mask = np.where(tested & far, innovation_kernel.OUTSIDE_TRAINING, 0).astype(np.int64)
    stats = {"variance": np.zeros(n), "mean": np.zeros(n)}
    for i, t in enumerate(monitor.calibration.tests):
        s = t.increments(monitor._read(t, z, e, bias))
        s[held] = 0.0
        path, g, crossed = sequential.restarted(s, float(state[f"g_{i}"]), t.h)
        new[f"g_{i}"] = g
        mask[crossed] |= 1 << i
        np.maximum(stats[t.kind], path * (1.0 / t.h), out=stats[t.kind])
    # the histories after the batch, newest first in the named cells
    for j in range(1, na + 1):
        new[f"y_{j}"] = float(y_all[len(y_all) - j])
    for j in range(1, nd + 1):
        new[f"p_{j}"] = float(p_all[len(p_all) - j])
    for j in range(1, len(past_u) + 1):
        if f"u_{j}" in state:
            new[f"u_{j}"] = float(u_all[len(u_all) - j])
    if "uring" in state:
        new["uring"], new["pr"] = u_all[len(u_all) - nr :].tolist(), 0
    return (e, var, z, mask, stats["variance"], stats["mean"]), new


def _chronological(ring: list[float], at: int) -> np.ndarray:
    """A ring whose oldest value is at index ``at``, oldest first."""
    return np.asarray(ring[at:] + ring[:at], float)
