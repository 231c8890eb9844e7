"""Loop assessments: service factor, saturation, variability, oscillation, stiction, Harris index.

Pure functions of one loop's recorded signals (numpy and scipy only); see ``docs/assessments.md``
for the methods, their references and thresholds, and their measured rates.
"""

from .report import assess, score
from .signals import Unassessable

__all__ = ["assess", "score", "Unassessable"]
