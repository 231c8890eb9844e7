"""A loop as the daemon holds it: its runner, its input and its Zenoh entities."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from loopwatch.daemon.ingest import Inlet
    from loopwatch.monitor.runner import LoopRunner


class LoopHandle:
    """A runner and its Zenoh entities (slots: a daemon holds thousands)."""

    __slots__ = (
        "runner",
        "source",
        "inlet",
        "stats_pub",
        "alarms_pub",
        "health_pub",
        "liveliness",
        "health_last",
        "flushed",
        "generation",
        "seq",
    )

    def __init__(self, runner: LoopRunner, source: str, inlet: Inlet, generation: int):
        self.runner = runner
        self.source = source
        self.inlet = inlet
        self.stats_pub: Any = None
        self.alarms_pub: Any = None
        self.health_pub: Any = None
        self.liveliness: Any = None
        self.health_last: dict[tuple, tuple[float, int]] | None = None  # made when first needed
        self.flushed = -1  # the sample count of the last state saved
        self.generation = generation
        self.seq = 0

    @property
    def loop(self) -> str:
        return self.runner.loop
