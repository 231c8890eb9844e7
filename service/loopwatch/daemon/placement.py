"""Placement: which registered loops run here, and their start, hand-over and retirement.

Each loop runs on the live daemon that rendezvous hashing names
(:mod:`loopwatch.daemon.ownership`). A daemon takes a loop only when no live daemon holds it,
from the newest copy of its state, so that no loop runs on two daemons at once (see
``docs/guarantees.md`` for the bounds, and for the partition case where it can).
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Any

import zenoh

from loopwatch.daemon.handle import LoopHandle
from loopwatch.daemon.ingest import Inlet
from loopwatch.daemon.replication import version
from loopwatch.daemon.shell import Collaborator, Context
from loopwatch.daemon.store import StateStore
from loopwatch.monitor.runner import LoopRunner
from loopwatch.spec import LoopSpec

if TYPE_CHECKING:
    from loopwatch.daemon.fitter import Fitter
    from loopwatch.daemon.ingest import Ingest
    from loopwatch.daemon.membership import Members
    from loopwatch.daemon.publishing import Publishing
    from loopwatch.daemon.replication import Replication


def coverage(counters: dict, last_t: float | None) -> tuple[int, float, int]:
    """How much of a loop's input a state saw, to choose between two that forked (both sides of
    a partition): fewer samples lost (holes that the publisher's cache could not fill), then the
    later last sample, then more samples. Two sides that both recovered everything replay the
    same samples from the same copy and agree, so then either will do."""
    return (
        -int(counters.get("lost", 0)),
        float("-inf") if last_t is None else float(last_t),
        int(counters.get("samples", 0)),
    )


class Placement(Collaborator):
    """The registered loops, the loops run here, and the loops whose input it keeps: waiting to be
    handed over, or standing by to take them over.

    Its lock (re-entrant: applying a loop places it) is taken after the registry's and before
    the replication's and the membership's.
    """

    def __init__(
        self,
        ctx: Context,
        store: StateStore,
        *,
        ingest: Ingest,
        publishing: Publishing,
        replication: Replication,
        members: Members,
        fitter: Fitter,
    ):
        self.ctx = ctx
        self.store = store
        self.ingest = ingest
        self.publishing = publishing
        self.replication = replication
        self.members = members
        self.fitter = fitter
        self.claims_open = False  # loops are taken only once the daemon has settled
        self._stopped = False  # the final states are being made: nothing moves any more
        self._lock = threading.RLock()
        self._loops: dict[str, LoopHandle] = {}  # the loops this daemon runs
        self._released: list[tuple[str, bytes]] | None = None  # during reconcile_all
        self._applied: dict[str, tuple[LoopSpec, str]] = {}  # every registered loop: spec, source
        # the input kept of loops not run here: ours but still held by another daemon, or
        # another's that this daemon would take over if it went (its standby)
        self._kept: dict[str, Inlet] = {}
        replication.running = self.handles

    # -- views ---------------------------------------------------------------------------------

    def handles(self) -> list[LoopHandle]:
        with self._lock:
            return list(self._loops.values())

    def handle(self, loop: str) -> LoopHandle | None:
        with self._lock:
            return self._loops.get(loop)

    def runs(self, loop: str) -> bool:
        with self._lock:
            return loop in self._loops

    def registered(self) -> dict[str, tuple[LoopSpec, str]]:
        """Every registered loop: its spec and its source (``file`` or ``zenoh``), a copy."""
        with self._lock:
            return dict(self._applied)

    def counts(self) -> dict[str, int]:
        with self._lock:
            return {
                "loops": len(self._loops),
                "registered": len(self._applied),
                "waiting": sum(self.members.mine(loop) for loop in self._kept),
                "standby": sum(not self.members.mine(loop) for loop in self._kept),
            }

    # -- lifecycle -----------------------------------------------------------------------------

    def open_claims(self) -> None:
        """The daemon has settled: take the loops that are ours and that nobody holds."""
        with self._lock:
            self.claims_open = True
            self.reconcile_all()

    def stop(self) -> list[LoopHandle]:
        """Stop placing loops; returns the loops that ran here, for their final states."""
        with self._lock:
            self._stopped = True
            for inlet in self._kept.values():
                self.ingest.release(inlet)
            self._kept.clear()
            return list(self._loops.values())

    def close(self, handles: list[LoopHandle]) -> None:
        """After the final states: the loops' subscribers and publishers go."""
        for h in handles:
            self.ingest.release(h.inlet)
            self.publishing.close(h)

    # -- placing -------------------------------------------------------------------------------

    def apply(self, loop: str, spec: LoopSpec | None, source: str, *, announce: bool = True) -> str:
        """Register, replace or (spec None) remove a loop; returns what happened, and publishes
        it on the loop's events unless ``announce`` is False (the caller announces it later).
        Only the loop's owner announces, so that n daemons do not say it n times."""
        with self._lock:
            old = self._applied.get(loop)
            h = self._loops.get(loop)
            if spec is None:
                if old is None:
                    return "absent"
                del self._applied[loop]
                if h is not None:
                    self._retire(h)
                    del self._loops[loop]
                inlet = self._kept.pop(loop, None)
                if inlet is not None:
                    self.ingest.release(inlet)
                self.replication.forget(loop)
                self.store.delete_loop(loop)
                if announce and self.members.mine(loop):
                    self.ctx.event(loop, "unregistered")
                return "unregistered"
            if old is not None and old[0] == spec:
                self._applied[loop] = (spec, source)
                if h is not None:
                    h.source = source
                return "unchanged"
            self._applied[loop] = (spec, source)
            what = "replaced" if old is not None else "registered"
            if h is not None:
                self._retire(h)
                del self._loops[loop]
                self.replication.announce_claim(
                    self._start(loop, h.runner.to_state(), h.generation, Inlet())
                )
            else:
                self.reconcile(loop)
            if announce and self.members.mine(loop):
                self.ctx.event(loop, what)
            self.ctx.log.info(f"loop_{what}", loop=loop, source=source, samples=spec.samples)
            return what

    def reconcile(self, loop: str) -> None:
        """Run, hand over, keep the input of, or take the loop, as ownership says now."""
        with self._lock:
            if self._stopped:
                return
            registered = loop in self._applied
            mine = registered and self.members.mine(loop)
            h = self._loops.get(loop)
            if h is not None:
                if mine:
                    return
                self._release(h)
            if not (mine or (registered and self.members.standby(loop))):
                inlet = self._kept.pop(loop, None)
                if inlet is not None:
                    self.ingest.release(inlet)
                return
            if (
                mine
                and self.claims_open
                and self.replication.holder(loop) is None
                # just back from a lost router, its holder may be reconnecting still
                and not (self.members.returning() and self.replication.holder(loop, live=False))
            ):
                self._claim(loop)
            elif loop not in self._kept:
                # subscribed before we need it: a holder that hands it over, or dies, leaves
                # nothing we did not get
                inlet = Inlet()
                self.ingest.subscribe(loop, self._applied[loop][0], inlet)
                self._kept[loop] = inlet

    def trim(self, loop: str, done_until: float | None) -> None:
        """A copy of the loop's state came: the input kept up to its time is no longer needed."""
        with self._lock:
            inlet = self._kept.get(loop)
        if inlet is not None:
            inlet.trim(done_until)

    def reconcile_all(self) -> None:
        with self._lock:
            # the final states of the loops handed over in this pass go to disk with one sync
            # at its end: an fsync each, under this lock, held every next hand-over back
            outer = self._released is None  # the lock is re-entrant: the outermost pass writes
            if outer:
                self._released = []
            try:
                for loop in list(self._applied):
                    try:
                        self.reconcile(loop)
                    except Exception as exc:  # one loop's trouble (a bad state file, say)
                        self.ctx.failed("reconcile_failed", exc, loop=loop)
            finally:
                if outer:
                    released, self._released = self._released, None
                    self.replication.write(released or [])

    def _claim(self, loop: str) -> None:
        """Take the loop, from the newest of the state on disk and the replicated copy."""
        try:
            disk = self.store.load_loop(loop)
        except ValueError as exc:
            self.ctx.log.error("state_unreadable", loop=loop, reason=str(exc))
            disk = None
        copy = self.replication.take(loop)
        replicated = copy is not None and copy[1] is not None and version(copy[1]) > version(disk)
        saved = copy[1] if copy is not None and replicated else disk
        inlet = self._kept.pop(loop, None) or Inlet()
        # its holder died: no final state, the time since its last copy is a gap
        resumed = replicated and copy is not None and bool(copy[0]["held"])
        h = self._start(loop, saved, version(saved)[0] + 1, inlet, resumed=resumed)
        if saved is not None and not replicated:
            h.flushed = h.runner.counters["samples"]  # the file says it already
        if replicated and copy is not None:
            self.ctx.counters["taken_over"] += 1
            self.ctx.log.info(
                "loop_taken_over",
                loop=loop,
                previous=copy[0].get("daemon"),
                released=not copy[0].get("held"),
                generation=h.generation,
            )
        self.replication.announce_claim(h)  # held by this daemon, from this generation on

    def rejoin(self, loop: str) -> None:
        """Another daemon let go of a loop that also ran here: both held it (their views of the
        membership differed, a partition healing). The state that saw more of the plant's data
        (:func:`coverage`) goes on here, in a generation above both, published at once: the
        other's final copy is newer than ours by ``(generation, seq)``, and every daemon would
        otherwise keep it and drop our copies."""
        with self._lock:
            h = self._loops.get(loop)
            if self._stopped or h is None:  # let go meanwhile: the copy is for the next claim
                return
            copy = self.replication.take(loop)
            if copy is None or copy[1] is None:
                return
            meta, theirs = copy
            generation = max(h.generation, int(meta["generation"])) + 1
            with h.runner.lock:
                ours = coverage(h.runner.counters, h.runner.last_t)
            taken = coverage(theirs.get("counters", {}), theirs.get("last", {}).get("t"))
            if taken > ours:
                # from their state, on the same subscription: what arrives meanwhile is kept
                # for it, as for a hand-over (their final state: no replay to count)
                inlet = h.inlet
                inlet.keep()
                h.runner.release()
                self.ctx.undeclare(h.liveliness)
                h.liveliness = None
                self.publishing.close(h)
                del self._loops[loop]
                h = self._start(loop, theirs, generation, inlet)
            else:
                h.generation, h.seq = generation, 0
            self.replication.save(h)
            self.ctx.log.info(
                "loop_rejoined",
                loop=loop,
                other=meta["daemon"],
                kept="theirs" if taken > ours else "ours",
                coverage={"ours": ours, "theirs": taken},
                generation=generation,
            )

    def _start(
        self, loop: str, saved: dict | None, generation: int, inlet: Inlet, *, resumed: bool = False
    ) -> LoopHandle:
        spec, source = self._applied[loop]
        runner = LoopRunner(spec, self.ctx.daemon_id, saved)
        if resumed:
            runner.resumed(inlet.first_after(runner.done_until()))
        h = LoopHandle(runner, source, inlet, generation)
        self.publishing.open(h)
        if inlet.subscriber is None:
            self.ingest.subscribe(loop, spec, inlet)
        if spec.quality.liveliness:
            assert self.ctx.session is not None
            h.liveliness = self.ctx.session.liveliness().declare_subscriber(
                spec.quality.liveliness, self.ctx.guard(self._on_publisher_token(h)), history=True
            )
        self._loops[loop] = h
        self.ctx.log.info("loop_started", loop=loop, state=runner.state, generation=generation)
        if runner.outbox:
            # alarm events persisted but perhaps not published before a crash: again, same ids
            self.publishing.alarms(h, list(runner.outbox))
        self.ingest.attach(h, replayed=resumed)
        if runner.state == "fitting":  # restored mid-commissioning with complete training data
            self.fitter.submit(h)
        return h

    def _on_publisher_token(self, h: LoopHandle) -> Any:
        def liveliness(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.publishing.publish(h, h.runner.publisher_gone())

        return liveliness

    def _stop_input(self, h: LoopHandle) -> None:
        self.ingest.unsubscribe(h.inlet)
        self.ctx.undeclare(h.liveliness)
        h.liveliness = None

    def _release(self, h: LoopHandle) -> None:
        """Hand the loop over: stop its input, publish its final state, and let it go."""
        loop = h.loop
        self._stop_input(h)
        del self._loops[loop]
        if self._released is None:
            self.replication.save(h, h.runner.release(), held=False)
        else:  # published now, written with the pass's others (reconcile_all)
            self._released.append(
                (loop, self.replication.replicate(h, h.runner.release(), held=False))
            )
        self.publishing.close(h)
        self.ctx.counters["handed_over"] += 1
        self.ctx.log.info(
            "loop_handed_over", loop=loop, to=self.members.owner(loop), generation=h.generation
        )

    def _retire(self, h: LoopHandle) -> None:
        """The loop is unregistered or replaced here: stop it and clear what is active."""
        self._stop_input(h)
        self.publishing.publish(h, h.runner.close())
        self.publishing.close(h)
