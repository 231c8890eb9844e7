"""Assessing: the loops' assessments refreshed on a thread of their own, off the sample path.

Once a second it visits the loops; for each whose horizon is due (``assess.every`` new samples,
see :class:`~loopwatch.monitor.assessor.Assessor`) it copies the horizon under the loop's lock,
computes the assessments without any lock (a few milliseconds a loop over 3,600 samples,
``benchmarks/README.md``), and hands the result back under the lock; the changed verdicts go out
as loop events. A sample never waits for an assessment longer than the copy.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from loopwatch.daemon.shell import Collaborator, Context
from loopwatch.monitor.assessor import compute

if TYPE_CHECKING:
    from loopwatch.daemon.placement import Placement
    from loopwatch.daemon.publishing import Publishing


class Assessing(Collaborator):
    """The thread that refreshes the loops' assessments. Its lock is each runner's own."""

    def __init__(
        self, ctx: Context, *, placement: Placement, publishing: Publishing, interval: float = 1.0
    ):
        self.ctx = ctx
        self.placement = placement
        self.publishing = publishing
        self.interval = interval

    def start(self) -> None:
        self.ctx.thread(self._run, "loopwatch-assess")

    def _run(self) -> None:
        while not self.ctx.stopping.wait(self.interval):
            for h in self.placement.handles():
                if self.ctx.stopping.is_set():
                    return
                try:
                    snap = h.runner.assessment_due()
                    if snap is None:
                        continue
                    out = h.runner.assessed(compute(snap))
                    with h.runner.lock:
                        self.publishing.publish(h, out, stats=False)
                except Exception as exc:
                    self.ctx.failed("assess_failed", exc, loop=h.loop)
