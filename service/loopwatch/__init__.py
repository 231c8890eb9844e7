"""loopwatch: control-loop performance monitoring with a reduced-model change detector.

The detector is that of "Monitoring the control loop on the basis of a reduced process model":
the residuals of a low-order ARX model are normalised by a variance that adds the stochastic
embedding's input-dependent undermodelling term to the noise, and a chi-squared test on a
window of N of them decides whether the process has changed.
"""

from loopwatch.core.detector import Batch, Detector, NotFittedError
from loopwatch.core.estimation import EstimationError, NoiseEstimate
from loopwatch.core.model import ArxModel
from loopwatch.spec import LoopSpec

__all__ = [
    "ArxModel",
    "Batch",
    "Detector",
    "EstimationError",
    "LoopSpec",
    "NoiseEstimate",
    "NotFittedError",
]
__version__ = "0.1.0"
