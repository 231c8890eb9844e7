"""Structured logs: one JSON object per line on stderr, one line per event.

>>> import io
>>> log = EventLog("demo", stream=io.StringIO(), clock=lambda: 0.0)
>>> log.info("loop_registered", loop="area1/fic101")
>>> log.stream.getvalue()
'{"ts": 0.0, "level": "info", "daemon": "demo", "event": "loop_registered", "loop": "area1/fic101"}\\n'
"""

from __future__ import annotations

import json
import sys
import threading
import time


class EventLog:
    def __init__(self, daemon: str, *, stream=None, clock=time.time, level: str = "info"):
        self.daemon = daemon
        self.stream = stream if stream is not None else sys.stderr
        self.clock = clock
        self._lock = threading.Lock()
        self._min = self.LEVELS.index(level)

    LEVELS = ("debug", "info", "warning", "error")

    def _write(self, level: str, event: str, fields: dict) -> None:
        if self.LEVELS.index(level) < self._min:
            return
        line = json.dumps(
            {
                "ts": round(self.clock(), 6),
                "level": level,
                "daemon": self.daemon,
                "event": event,
                **fields,
            },
            default=str,
        )
        with self._lock:
            self.stream.write(line + "\n")
            self.stream.flush()

    def debug(self, event: str, **fields) -> None:
        self._write("debug", event, fields)

    def info(self, event: str, **fields) -> None:
        self._write("info", event, fields)

    def warning(self, event: str, **fields) -> None:
        self._write("warning", event, fields)

    def error(self, event: str, **fields) -> None:
        self._write("error", event, fields)
