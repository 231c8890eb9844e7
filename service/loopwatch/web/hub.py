"""The server-sent event fan-out: one bounded asyncio queue per connected page.

Messages come from Zenoh callback threads (:meth:`Hub.publish_threadsafe`) or from the event
loop itself (:meth:`Hub.publish`); each is encoded once, as the bytes of one SSE message, for
every client. A client whose queue is full (a page that stopped reading) is dropped rather than
holding memory or slowing the others.
"""

from __future__ import annotations

import asyncio
import json
import threading

#: the end of a client's stream
CLOSE = b""


def sse_message(kind: str, data: dict) -> bytes:
    """One server-sent event.

    >>> sse_message("tick", {"loops": 2})
    b'event: tick\\ndata: {"loops": 2}\\n\\n'
    """
    return f"event: {kind}\ndata: {json.dumps(data, separators=(', ', ': '))}\n\n".encode()


class Hub:
    """The connected event-stream clients of one server."""

    def __init__(self, max_queue: int = 1000):
        self.max_queue = max_queue
        self._clients: set[asyncio.Queue] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._lock = threading.Lock()
        self.dropped = 0
        self.sent = 0

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        """The event loop that serves the clients (set at the app's start)."""
        self._loop = loop

    @property
    def clients(self) -> int:
        return len(self._clients)

    def attach(self) -> asyncio.Queue:
        q: asyncio.Queue = asyncio.Queue()
        with self._lock:
            self._clients.add(q)
        return q

    def detach(self, q: asyncio.Queue) -> None:
        with self._lock:
            self._clients.discard(q)

    def publish(self, kind: str, data: dict) -> None:
        """From the event loop's thread."""
        self._deliver(sse_message(kind, data))

    def publish_threadsafe(self, kind: str, data: dict) -> None:
        """From any other thread (Zenoh callbacks): encoded here, queued on the event loop."""
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        message = sse_message(kind, data)
        try:
            loop.call_soon_threadsafe(self._deliver, message)
        except RuntimeError:  # the loop closed meanwhile: the server is stopping
            pass

    def close(self) -> None:
        """End every client's stream (at shutdown), from the event loop's thread."""
        with self._lock:
            clients = list(self._clients)
        for q in clients:
            q.put_nowait(CLOSE)

    def _deliver(self, message: bytes) -> None:
        with self._lock:
            clients = list(self._clients)
        for q in clients:
            if q.qsize() >= self.max_queue:
                self.detach(q)
                self.dropped += 1
                q.put_nowait(CLOSE)
            else:
                q.put_nowait(message)
                self.sent += 1
