"""The array types of the detector's annotations: float64 signals and boolean decisions."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

#: A 1-D (or stacked) array of float64: signals, residuals, statistics.
Floats = npt.NDArray[np.float64]
#: A boolean array: decisions, masks.
Flags = npt.NDArray[np.bool_]
