"""The fitter: training runs on a thread of its own, off the sample path."""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

from loopwatch.daemon.shell import Collaborator, Context

if TYPE_CHECKING:
    from loopwatch.daemon.handle import LoopHandle
    from loopwatch.monitor.runner import Output


class Fitter(Collaborator):
    """Fits one loop at a time; ``publish`` puts out what commissioning gives."""

    def __init__(self, ctx: Context, publish: Callable[[LoopHandle, Output], None]):
        self.ctx = ctx
        self.publish = publish
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="loopwatch-fit")

    def submit(self, h: LoopHandle) -> None:
        if not self.ctx.stopping.is_set():
            self._pool.submit(self._fit, h)

    def stop(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def _fit(self, h: LoopHandle) -> None:
        try:
            started = time.perf_counter()
            trained = h.runner.train()
            # published under the runner's lock, so that the backlog's stats precede those of
            # samples that arrive meanwhile
            with h.runner.lock:
                self.publish(h, h.runner.commission(trained))
            self.ctx.log.info(
                "loop_fitted",
                loop=h.loop,
                state=h.runner.state,
                reason=h.runner.reason,
                seconds=round(time.perf_counter() - started, 3),
            )
        except Exception as exc:
            self.ctx.failed("fit_failed", exc, loop=h.loop)
