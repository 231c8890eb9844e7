"""Membership: the live daemons (their liveliness tokens) and their shards, and the thread that
re-places the loops when either changes or another daemon's copy of a loop arrives."""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING, Any

import zenoh

from loopwatch import wire
from loopwatch.daemon.ownership import Membership
from loopwatch.daemon.shell import Collaborator, Context

if TYPE_CHECKING:
    from loopwatch.daemon.placement import Placement
    from loopwatch.daemon.replication import Replication

#: seconds a daemon whose token went still counts, for the final states it published before
FINAL_STATES_GRACE = 0.1
#: seconds at most that a client daemon's router must stay listed after a token went before the
#: loops are re-placed: half the take-over target of 1 s (the keep-alive interval, if shorter)
CONFIRM_MAX = 0.5


class Members(Collaborator):
    """:class:`~loopwatch.daemon.ownership.Membership` behind a lock, fed by the daemons' tokens.

    Its lock is the innermost of the daemon's: nothing is called while it is held.
    """

    def __init__(
        self,
        ctx: Context,
        shard: str | None,
        *,
        client: bool = False,
        lease: float = 10.0,
        keep_alive: float = 2.5,
    ):
        self.ctx = ctx
        self.shard = shard
        self.client = client  # a client daemon's whole network is its router
        # the link lease, in seconds. For that long after the router came back no loop is taken
        # from a holder not seen again yet: a live one reconnects within its lease (its own
        # retries are shorter)
        self.lease = lease
        # a lost link deletes the other daemons' tokens a moment before the session stops listing
        # the router (milliseconds, more when loaded): for this long after a token went, a client
        # daemon waits to see whether its router goes too
        self.confirm = min(keep_alive, CONFIRM_MAX)
        self.placement: Placement | None = None  # set by the daemon: what is re-placed
        self.replication: Replication | None = None  # set by the daemon: copies to apply
        self._view = Membership(ctx.daemon_id, shard)
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._due: float | None = None  # when every loop's ownership is to be looked at again
        self._token: Any = None
        self._subscriber: Any = None
        self._twin = False  # a token with this daemon's id, seen before it declared its own
        self._cut = False  # a client that lost its router: the others' leaving is its own
        self._back_until = 0.0  # until when, after the router came back, copies say who is alive
        self._leaving: dict[str, float] = {}  # daemons whose token went: until when they count
        self._unconfirmed_until = 0.0  # a client's re-placement waits till then (confirm)

    # -- the view ------------------------------------------------------------------------------

    def mine(self, loop: str) -> bool:
        with self._lock:
            return self._view.mine(loop)

    def owner(self, loop: str) -> str | None:
        with self._lock:
            return self._view.owner(loop)

    def standby(self, loop: str) -> bool:
        """This daemon would take the loop over if its owner went."""
        with self._lock:
            return self._view.successor(loop) == self._view.me

    def present(self, daemon: str | None) -> bool:
        with self._lock:
            return daemon in self._view.present

    @property
    def shards(self) -> dict[str, str | None]:
        """The known daemons and their shards (a copy)."""
        with self._lock:
            return dict(self._view.shards)

    @property
    def pending(self) -> set[str]:
        """Daemons present whose shard is still to be learned (not those leaving)."""
        with self._lock:
            return self._view.pending - self._leaving.keys()

    # -- lifecycle -----------------------------------------------------------------------------

    def start(self) -> None:
        s = self.ctx.session
        assert s is not None
        self._subscriber = s.liveliness().declare_subscriber(
            wire.ALL_DAEMONS, self.ctx.guard(self._on_token), history=True
        )
        self.ctx.thread(self._run, "loopwatch-members")

    def twin_alive(self, timeout: float = 0.5) -> bool:
        """Whether another live daemon has this daemon's id (asked before declaring the token):
        the history subscriber's view, and a liveliness query to be sure."""
        if self._twin:
            return True
        assert self.ctx.session is not None
        key = wire.daemon_key(self.ctx.daemon_id)
        try:
            replies = list(self.ctx.session.liveliness().get(key, timeout=timeout))
        except Exception as exc:  # the session is closing: no twin can be told apart then
            self.ctx.log.warning("daemon_query_failed", selector=key, reason=str(exc))
            return self._twin
        return self._twin or any(r.ok is not None for r in replies)

    def declare(self) -> None:
        """Declare this daemon's own token: from now on the others count it in."""
        assert self.ctx.session is not None
        self._token = self.ctx.session.liveliness().declare_token(
            wire.daemon_key(self.ctx.daemon_id)
        )

    def withdraw(self) -> None:
        """Undeclare this daemon's token (after its final states, which the next owners start from)."""
        self.ctx.undeclare(self._token)
        self._token = None

    def stop(self) -> None:
        self.withdraw()
        self.ctx.undeclare(self._subscriber)
        self._wake.set()

    def wake(self) -> None:
        self._wake.set()

    def schedule(self, delay: float) -> None:
        """Look at every loop's ownership again in ``delay`` seconds (or sooner, if asked)."""
        due = time.monotonic() + delay
        with self._lock:
            self._due = due if self._due is None else min(self._due, due)

    # -- the thread ----------------------------------------------------------------------------

    def _on_token(self, sample: zenoh.Sample) -> None:
        daemon = str(sample.key_expr).rpartition("/")[2]
        if daemon == self.ctx.daemon_id:
            if self._token is None and sample.kind == zenoh.SampleKind.PUT:
                self._twin = True  # not ours: we have not declared ours yet
            return
        if sample.kind == zenoh.SampleKind.DELETE:
            # a moment's grace for the final states it published just before it left: until
            # then it still counts, so that no path takes its loops from older copies
            now = time.monotonic()
            with self._lock:
                self._leaving[daemon] = now + FINAL_STATES_GRACE
                if self.client:
                    self._unconfirmed_until = now + self.confirm
            self.ctx.log.info("daemon_left", peer=daemon)
            self.schedule(FINAL_STATES_GRACE)
        else:
            with self._lock:
                self._leaving.pop(daemon, None)
                new = self._view.seen(daemon)
            if new:
                self.ctx.log.info("daemon_seen", peer=daemon)  # the thread asks its shard
                self._wake.set()

    def _run(self) -> None:
        """Applies the others' copies, learns the shards of daemons newly seen (asking them), and
        re-places the loops when the membership changed."""
        while not self.ctx.stopping.is_set():
            self._wake.wait(0.02)
            self._wake.clear()
            try:
                self._apply_copies()
            except Exception as exc:
                self.ctx.failed("state_apply_failed", exc)
            for daemon in sorted(self.pending):
                info = self.ctx.ask(f"{wire.daemon_key(daemon)}/status")
                if info is None:
                    continue
                with self._lock:
                    if daemon not in self._view.pending:
                        continue
                    self._view.joined(daemon, info.get("shard"))
                self.ctx.log.info("daemon_joined", peer=daemon, shard=info.get("shard"))
                self.schedule(0.0)  # its token means it is ready for the loops it owns
            with self._lock:
                now = time.monotonic()
                for daemon in [d for d, until in self._leaving.items() if now >= until]:
                    del self._leaving[daemon]
                    self._view.left(daemon)
                due = self._due is not None and now >= self._due
                unconfirmed = now < self._unconfirmed_until
            # every pass, so that a lost router is seen (and its return starts the grace) when it
            # happens, not only when a re-placement is due
            if self.cut_off() and due:
                continue  # kept due: re-placed once the router is back and the tokens are seen
            if due and unconfirmed:
                continue  # kept due: the tokens may have gone with this daemon's own link
            if due and self.placement is not None and self.placement.claims_open:
                with self._lock:
                    self._due = None
                self.placement.reconcile_all()
                if self.returning():  # then the loops of holders still away are taken
                    self.schedule(self._back_until - time.monotonic())

    def cut_off(self) -> bool:
        """A client daemon without its router sees every other daemon leave at once, and no
        sample comes: taking their loops would only run them twice after the reconnection."""
        if not self.client or self.ctx.session is None:
            return False
        cut = not self.ctx.session.info.routers_zid()
        if cut != self._cut:
            self._cut = cut
            if cut:
                self.ctx.log.warning(
                    "router_lost", detail="loops stay as they are until it is back"
                )
            else:
                self._back_until = time.monotonic() + self.lease
                self.ctx.log.info("router_back", grace=self.lease)
        return cut

    def returning(self) -> bool:
        """Just back from a lost router: a holder not seen again may still be reconnecting."""
        return time.monotonic() < self._back_until

    def _apply_copies(self) -> None:
        if self.replication is None or self.placement is None:
            return
        for meta in self.replication.incoming():
            loop = meta["loop"]
            if meta["held"] and time.monotonic() < self._back_until:
                # just back from a lost router, a copy can come before its holder's token: a sign
                # of life (no copy of a daemon that died is on its way: the router lost those),
                # so that nobody takes the loop from it meanwhile
                with self._lock:
                    self._leaving.pop(meta["daemon"], None)
                    new = meta["daemon"] not in self._view.present and self._view.seen(
                        meta["daemon"]
                    )
                if new:
                    self.ctx.log.info("daemon_seen", peer=meta["daemon"], by="state")
            if self.placement.runs(loop):
                if not meta["held"] and not self.present(meta["daemon"]):
                    # the final state of a daemon that has left, come after the grace (a loaded
                    # machine): the loop was taken over from its copy before, and nobody else
                    # holds it; going on from the better of the two is all there is to do
                    self.ctx.log.info("loop_final_state_late", loop=loop, other=meta["daemon"])
                else:
                    # two holders: views of the membership differed (a partition healing, say).
                    # The one that is not the owner by its own view lets go; the owner then goes
                    # on from whichever of the two states saw more of the input (placement.rejoin).
                    self.ctx.counters["conflicts"] += 1
                    self.ctx.log.warning(
                        "loop_held_twice",
                        loop=loop,
                        other=meta["daemon"],
                        owner=self.owner(loop),
                        released=not meta["held"],
                    )
                if not meta["held"]:
                    self.placement.rejoin(loop)
            self.placement.trim(loop, meta.get("done_until"))
            self.placement.reconcile(loop)
