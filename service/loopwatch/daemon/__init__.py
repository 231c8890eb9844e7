"""``loopwatch serve``'s daemon: the Zenoh shell around one loop runner per loop, as a
composition of collaborators, each with its own start, stop and lock."""

from loopwatch.daemon.daemon import Daemon

__all__ = ["Daemon"]
