"""Assessing: the loops' assessments refreshed off the sample path, computed in a process of
their own.

Once a second a thread visits the loops; for each whose horizon is due (``assess.every`` new
samples, see :class:`~loopwatch.monitor.assessor.Assessor`) it copies the horizon under the
loop's lock, has the assessments computed without any lock, and hands the result back under the
lock; the changed verdicts go out as loop events. The computation runs in a worker process
(:class:`Worker`, spawned on the first refresh): a few milliseconds of numpy and Python a loop
over 3,600 samples, which on a thread of the daemon would hold the interpreter's lock that the
sample path needs (``benchmarks/README.md``, "Loop assessments"). A sample never waits for an
assessment longer than the copy.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import signal
import threading
from typing import TYPE_CHECKING, Any

from loopwatch.daemon.shell import Collaborator, Context
from loopwatch.monitor.assessor import Snapshot, compute

if TYPE_CHECKING:
    from loopwatch.daemon.placement import Placement
    from loopwatch.daemon.publishing import Publishing

#: the longest one refresh may take in the worker before it is restarted (a horizon of a
#: million samples takes a few seconds)
TIMEOUT = 60.0


class WorkerFailed(RuntimeError):
    """The worker process raised, died, or did not answer in time."""


class Worker:
    """A process that computes :func:`~loopwatch.monitor.assessor.compute` for snapshots, one
    at a time; started on the first call and again after it died. Its waits release the
    interpreter's lock and end when ``stopping`` is set."""

    def __init__(self, stopping: threading.Event, timeout: float = TIMEOUT):
        self.stopping = stopping
        self.timeout = timeout
        self._proc: Any = None
        self._conn: multiprocessing.connection.Connection | None = None

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else int(self._proc.pid)

    def compute(self, snap: Snapshot) -> dict[str, Any] | None:
        conn = self._start()
        try:
            conn.send(snap)
            waited = 0.0
            while not conn.poll(0.1):  # in slices, so that a stopping daemon is not held up
                waited += 0.1
                if self.stopping.is_set() or waited >= self.timeout:
                    raise WorkerFailed("stopping" if self.stopping.is_set() else "timed out")
            ok, value = conn.recv()
        except (OSError, EOFError, WorkerFailed) as exc:
            self.close()  # a fresh process for the next refresh
            raise WorkerFailed(
                f"the assessment worker failed: {type(exc).__name__}: {exc}"
            ) from exc
        if not ok:
            raise WorkerFailed(value)
        return value

    def _start(self) -> multiprocessing.connection.Connection:
        if self._conn is not None and self._proc.is_alive():
            return self._conn
        self.close()
        # spawn, not fork: the daemon has zenoh's threads, which a fork would not carry over
        ctx = multiprocessing.get_context("spawn")
        mine, theirs = ctx.Pipe()
        proc = ctx.Process(target=_serve, args=(theirs,), name="loopwatch-assess", daemon=True)
        proc.start()
        theirs.close()
        self._proc, self._conn = proc, mine
        return mine

    def close(self) -> None:
        """End the process (bounded); a later :meth:`compute` starts another."""
        conn, proc, self._conn, self._proc = self._conn, self._proc, None, None
        if conn is not None:
            conn.close()  # the worker's recv ends: it returns
        if proc is not None:
            proc.join(timeout=1.0)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=1.0)


def _serve(conn: multiprocessing.connection.Connection) -> None:
    """The worker process: a snapshot in, ``(True, result)`` or ``(False, reason)`` out, until
    the daemon closes its end."""
    # a Ctrl-C in the terminal reaches the whole group: the daemon stops, and closes the pipe
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    while True:
        try:
            snap = conn.recv()
        except (EOFError, OSError):  # the daemon closed its end
            return
        try:
            reply: tuple[bool, Any] = (True, compute(snap))
        except Exception as exc:
            reply = (False, f"{type(exc).__name__}: {exc}")
        conn.send(reply)


class Assessing(Collaborator):
    """The thread that refreshes the loops' assessments. Its lock is each runner's own."""

    def __init__(
        self, ctx: Context, *, placement: Placement, publishing: Publishing, interval: float = 1.0
    ):
        self.ctx = ctx
        self.placement = placement
        self.publishing = publishing
        self.interval = interval
        self.worker = Worker(ctx.stopping)

    def start(self) -> None:
        self.ctx.thread(self._run, "loopwatch-assess")

    def _run(self) -> None:
        try:
            while not self.ctx.stopping.wait(self.interval):
                for h in self.placement.handles():
                    if self.ctx.stopping.is_set():
                        return
                    try:
                        snap = h.runner.assessment_due()
                        if snap is None:
                            continue
                        out = h.runner.assessed(self.worker.compute(snap))
                        with h.runner.lock:
                            self.publishing.publish(h, out, stats=False)
                    except Exception as exc:
                        if not self.ctx.stopping.is_set():
                            self.ctx.failed("assess_failed", exc, loop=h.loop)
        finally:
            self.worker.close()
