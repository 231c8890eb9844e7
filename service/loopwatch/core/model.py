"""The nominal reduced-order ARX model and its residual, eq. (7) of the paper.

``A(q) y(t) = B(q) u(t)`` with ``A = 1 + a1 q^-1 + ... + a_na q^-na`` and
``B = q^-nk (b1 + b2 q^-1 + ...)``, on the deviations ``y - y0`` and ``u - u0`` from the operating
point. The residual is the equation error ``eps(t) = A(q) y(t) - B(q) u(t)``.

>>> import numpy as np
>>> rng = np.random.default_rng(0)
>>> u = rng.normal(size=2000)
>>> y = np.zeros(2000)
>>> for k in range(1, 2000):
...     y[k] = 0.8 * y[k - 1] + 0.5 * u[k - 1] + 0.01 * rng.normal()
>>> m = identify(u, y, na=1, nb=1, nk=1, u0=0.0, y0=0.0)
>>> [round(c, 2) for c in m.a], [round(c, 2) for c in m.b]
([-0.8], [0.5])
>>> eps = m.residuals(u, y)
>>> len(eps) == 2000 - m.lag, round(float(eps.std()), 3)
(True, 0.01)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from loopwatch.core.arrays import Floats


@dataclass(frozen=True, slots=True)
class ArxModel:
    """ARX coefficients, input delay and operating point."""

    a: tuple[float, ...]
    b: tuple[float, ...]
    nk: int
    u0: float = 0.0
    y0: float = 0.0

    @property
    def lag(self) -> int:
        """Samples of history needed before the first residual can be formed."""
        return max(len(self.a), self.nk + len(self.b) - 1, 0)

    @property
    def u_lags(self) -> int:
        """How many past inputs (``u(t-1), u(t-2), ...``) the residual uses."""
        return max(self.nk + len(self.b) - 1, 0)

    def residuals(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Residuals ``eps(k)`` for ``k = lag, ..., len(y) - 1`` (the first ``lag`` lack history)."""
        return equation_error(
            self, np.asarray(u, float) - self.u0, np.asarray(y, float) - self.y0, self.lag
        )

    def as_dict(self) -> dict[str, Any]:
        return {"a": list(self.a), "b": list(self.b), "nk": self.nk, "u0": self.u0, "y0": self.y0}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ArxModel:
        return cls(
            tuple(float(c) for c in d["a"]),
            tuple(float(c) for c in d["b"]),
            int(d["nk"]),
            float(d["u0"]),
            float(d["y0"]),
        )


def equation_error(model: ArxModel, ud: Floats, yd: Floats, start: int) -> Floats:
    """``A(q) yd - B(q) ud`` at indices ``start ..`` of deviation arrays (``start >= model.lag``).

    One vector operation per coefficient, so that the cost is that of the model order, not of a
    general filter.
    """
    n = len(yd)
    eps: Floats = yd[start:].copy()
    for i, ai in enumerate(model.a, start=1):
        eps += ai * yd[start - i : n - i]
    for j, bj in enumerate(model.b):
        lag = model.nk + j
        eps -= bj * ud[start - lag : n - lag]
    return eps


def identify(
    u: np.ndarray,
    y: np.ndarray,
    *,
    na: int,
    nb: int,
    nk: int,
    u0: float | None = None,
    y0: float | None = None,
) -> ArxModel:
    """Least-squares ARX identification from training data.

    With no operating point given, the means of ``u`` and ``y`` are used.

    Raises
    ------
    ValueError
        When the data are too short, or not exciting enough to determine the coefficients
        (a rank-deficient regressor, for instance a constant input).
    """
    u = np.asarray(u, float)
    y = np.asarray(y, float)
    u0 = float(u.mean()) if u0 is None else float(u0)
    y0 = float(y.mean()) if y0 is None else float(y0)
    ud, yd = u - u0, y - y0
    lag = max(na, nk + nb - 1)
    n = len(y) - lag
    if n < 2 * (na + nb) + 10:
        raise ValueError(
            f"{len(y)} training samples are too few to identify na={na}, nb={nb}, nk={nk}"
        )
    columns = [-yd[lag - i : len(y) - i] for i in range(1, na + 1)]
    columns += [ud[lag - nk - j : len(y) - nk - j] for j in range(nb)]
    phi = np.column_stack(columns)
    theta, _, rank, sv = np.linalg.lstsq(phi, yd[lag:], rcond=None)
    if rank < phi.shape[1] or sv[-1] <= 1e-10 * sv[0]:
        raise ValueError(
            "the training data do not excite the model enough to identify it "
            f"(regressor rank {rank} of {phi.shape[1]}); is the input constant?"
        )
    return ArxModel(
        tuple(float(c) for c in theta[:na]), tuple(float(c) for c in theta[na:]), nk, u0, y0
    )
