"""The paper's mathematics, pure: the ARX residual (eq. 7), the undermodelling variance (eq. 10),
its maximum-likelihood estimation, the window statistic and its decision (eqs. 8 and 11), the
O(1) streaming kernel, and the :class:`Detector` that puts them together. numpy and scipy only."""

from loopwatch.core.detector import Batch, Detector, NotFittedError
from loopwatch.core.estimation import EstimationError, NoiseEstimate
from loopwatch.core.model import ArxModel

__all__ = ["ArxModel", "Batch", "Detector", "EstimationError", "NoiseEstimate", "NotFittedError"]
