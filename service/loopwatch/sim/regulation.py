"""A loop in regulation: FOPDT under SIMC PI, random set-point steps, AR(1) load disturbance.

The plant kind of issue 11 on which the paper's test fails: the output carries a coloured load
disturbance ``d(k) = phi d(k-1) + s_d v(k)`` (``v`` white, from its own generator so that a
faulty run equals the fault-free one before the fault) besides the white measurement noise, and
the set point steps at random times (on average every ``mean_hold`` samples).

>>> loop = regulating_fopdt(seed=1)
>>> tr = loop.run(3000)
>>> len(tr), round(float(np.corrcoef(tr.y[1:] - tr.r[1:], tr.y[:-1] - tr.r[:-1])[0, 1]), 1)
(3000, 0.7)
"""

from __future__ import annotations

import numpy as np

from loopwatch.sim import plants

_BLOCK = 4096


class LoadDisturbedLoop(plants.ClosedLoop):
    """A :class:`loopwatch.plants.ClosedLoop` with an AR(1) disturbance added at the output.

    The disturbance enters where a sensor bias does (the output, before the controller sees
    it), so it is simulated as a time-varying part of that offset.
    """

    def __init__(
        self, *args, load_pole: float, load_std: float, load_seed: int | None, **kwargs
    ) -> None:
        if not -1.0 < load_pole < 1.0:
            raise ValueError(f"load_pole must be in (-1, 1), got {load_pole}")
        if not load_std >= 0.0:
            raise ValueError(f"load_std must be >= 0, got {load_std}")
        super().__init__(*args, **kwargs)
        self.load_pole, self.load_std = float(load_pole), float(load_std)
        self._load_rng = np.random.default_rng(load_seed)
        self._load_v: list[float] = []
        self._load = 0.0

    def step(self) -> tuple[float, float, float, float]:
        if not self._load_v:
            self._load_v = (self.load_std * self._load_rng.standard_normal(_BLOCK))[::-1].tolist()
        new = self.load_pole * self._load + self._load_v.pop()
        # the offset is the plant's own bias state: move it by the disturbance's increment
        self._bias += new - self._load
        self._load = new
        return super().step()


def regulating_fopdt(
    seed: int = 0,
    *,
    gain: float = 2.0,
    tau: float = 20.0,
    delay: int = 5,
    noise_std: float = 0.02,
    load_pole: float = 0.95,
    load_std: float = 0.01,
    mean_hold: int = 2500,
) -> LoadDisturbedLoop:
    """FOPDT under SIMC PI in regulation (see the module docstring); the defaults of issue 11.

    Set-point levels uniform on [0, 1], hold times uniform on [mean_hold/2, 3 mean_hold/2].
    """
    base = plants.fopdt(seed=seed, gain=gain, tau=tau, delay=delay, noise_std=noise_std)
    ref = plants.random_steps(
        0.0, 1.0, min_hold=mean_hold // 2, max_hold=3 * mean_hold // 2, seed=seed + 7_000_003
    )
    return LoadDisturbedLoop(
        base.process_b,
        base.process_a,
        base.c0,
        base.c1,
        reference=ref,
        noise_std=noise_std,
        seed=seed,
        fault_defaults={"stiction": 0.02 / abs(gain), "deadband": 0.02 / abs(gain)},
        load_pole=load_pole,
        load_std=load_std,
        load_seed=seed + 9_000_011,
        name="fopdt_regulation",
    )
