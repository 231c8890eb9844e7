"""What the web tests and the web benchmark share: a server on a free port in a thread, an
HTTP client of the standard library and a server-sent-event reader."""

from __future__ import annotations

import contextlib
import http.client
import json
import threading
import time
import urllib.error
import urllib.request


@contextlib.contextmanager
def serving(app, *, timeout: float = 20.0):
    """Serve ``app`` with uvicorn on 127.0.0.1 at a free port; yields its base URL."""
    import uvicorn

    server = uvicorn.Server(
        uvicorn.Config(
            app, host="127.0.0.1", port=0, log_level="warning", timeout_graceful_shutdown=2
        )
    )
    thread = threading.Thread(target=server.run, name="uvicorn", daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout
    while not server.started and thread.is_alive() and time.monotonic() < deadline:
        time.sleep(0.02)
    try:
        if not server.started:
            raise AssertionError(f"the web server did not start within {timeout} s")
        port = server.servers[0].sockets[0].getsockname()[1]
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout)
        assert not thread.is_alive(), "the web server did not stop"


def get(url: str, timeout: float = 10.0) -> tuple[int, bytes, str]:
    """(status, body, content type), error statuses included."""
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return r.status, r.read(), r.headers.get("content-type", "")
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read(), exc.headers.get("content-type", "")


def get_json(url: str, timeout: float = 10.0) -> tuple[int, dict]:
    status, body, _ = get(url, timeout)
    return status, json.loads(body)


def post_json(url: str, timeout: float = 10.0, *, headers: dict | None = None) -> tuple[int, dict]:
    """POST as the pages do (with the command header) unless ``headers`` says otherwise."""
    req = urllib.request.Request(
        url,
        method="POST",
        data=b"",
        headers={"X-Loopwatch-Command": "loopwatch"} if headers is None else headers,
    )
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


class EventStream:
    """A client of ``/api/events`` on its own thread: keeps (arrival time, event, data)."""

    def __init__(self, base: str, timeout: float = 30.0):
        host, _, port = base.removeprefix("http://").partition(":")
        self.conn = http.client.HTTPConnection(host, int(port), timeout=timeout)
        self.conn.request("GET", "/api/events", headers={"Accept": "text/event-stream"})
        self.response = self.conn.getresponse()
        assert self.response.status == 200, self.response.status
        self.items: list[tuple[float, str, dict]] = []
        self.lock = threading.Lock()
        self.closed = threading.Event()
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        event, data = None, []
        try:
            for raw in self.response:
                line = raw.decode().rstrip("\r\n")
                if line.startswith("event: "):
                    event = line[7:]
                elif line.startswith("data: "):
                    data.append(line[6:])
                elif not line and event is not None:
                    with self.lock:
                        self.items.append((time.monotonic(), event, json.loads("\n".join(data))))
                    event, data = None, []
        except (OSError, ValueError, AttributeError, http.client.HTTPException):  # closed under it
            pass
        finally:
            self.closed.set()

    def of(self, event: str, **match) -> list[tuple[float, dict]]:
        with self.lock:
            return [
                (t, d)
                for t, e, d in self.items
                if e == event and all(d.get(k) == v for k, v in match.items())
            ]

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.response.close()
            self.conn.sock and self.conn.sock.shutdown(2)
        self.conn.close()
        self.thread.join(5)
