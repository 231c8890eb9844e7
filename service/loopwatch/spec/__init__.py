"""The registry's schema (:class:`LoopSpec` and its sections) and its YAML files."""

from loopwatch.spec.loop import (
    AlarmSpec,
    AssessSpec,
    LoopSpec,
    ModelSpec,
    QualitySpec,
    TestSpec,
    TrainingSpec,
    UndermodellingSpec,
    is_loop_id,
)

__all__ = [
    "AlarmSpec",
    "AssessSpec",
    "LoopSpec",
    "ModelSpec",
    "QualitySpec",
    "TestSpec",
    "TrainingSpec",
    "UndermodellingSpec",
    "is_loop_id",
]
