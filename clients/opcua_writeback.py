"""The bridge's way back to the DCS: each loop's state, severity and active alarms, written to
nodes of the OPC UA server (``writeback:`` in ``bridge.yaml``), so that an HMI shows them.

Alarm transitions are subscribed (``loopwatch/loops/<loop>/alarms``) and written at once; the
state, the severity and the alarms as a whole come from a status query
(``loopwatch/status/<loop>``) every ``writeback.period`` seconds. A value is written only when
it changed. A node is written in its own data type: a string node gets the state's name or the
active tests joined with commas (``"variance,mean"``, ``""`` for none), a boolean node whether
any alarm is active, an integer node how many are, a floating-point node the severity.

>>> encode_for("alarms", ["variance"], "String"), encode_for("alarms", [], "Boolean")
('variance', False)
>>> encode_for("severity", 1.5, "Float"), encode_for("alarms", ["variance", "mean"], "Int32")
(1.5, 2)
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading

import msgpack
import zenoh

from clients.opcua_config import Writeback as WritebackConfig
from loopwatch import wire

try:
    from asyncua import ua
except ImportError:  # pragma: no cover
    ua = None

log = logging.getLogger("loopwatch-opcua")


class WritebackError(RuntimeError):
    """A write-back node that the server does not have: the configuration is wrong."""


_INTEGERS = {"SByte", "Byte", "Int16", "UInt16", "Int32", "UInt32", "Int64", "UInt64"}
_FLOATS = {"Float", "Double"}


def encode_for(what: str, value, type_name: str):
    """The value of ``what`` (state, severity, alarms) as a node of ``type_name`` holds it."""
    if what == "alarms":
        if type_name == "Boolean":
            return bool(value)
        if type_name in _INTEGERS:
            return len(value)
        return ",".join(value)
    if what == "severity":
        if type_name in _FLOATS:
            return float(value)
        if type_name in _INTEGERS:
            return int(round(value))
        return format(value, ".3g")
    return str(value)


class Writeback:
    """Keeps the verdicts of the configured loops and writes the changes to their nodes."""

    def __init__(self, config: WritebackConfig, session: zenoh.Session, bridge):
        self.config = config
        self.session = session
        self.bridge = bridge
        self.active: dict[str, dict[str, bool]] = {loop: {} for loop in config.loops}
        self.known: dict[str, dict] = {loop: {} for loop in config.loops}  # what was last read
        self.written: dict[tuple[str, str], object] = {}
        self._lock = threading.Lock()
        self._wake: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._subs = [
            session.declare_subscriber(wire.alarms_key(loop), self._on_alarm)
            for loop in config.loops
        ]

    def _on_alarm(self, sample: zenoh.Sample) -> None:
        """zenoh's thread: note the transition, wake the writer."""
        try:
            msg = msgpack.unpackb(sample.payload.to_bytes())
            loop, test, on = msg["loop"], msg["test"], msg["kind"] == "raised"
        except Exception:  # not ours to judge: the daemon's alarms are schema-checked there
            return
        with self._lock:
            if loop in self.active:
                self.active[loop][test] = on
        if self._loop is not None and self._wake is not None:
            self._loop.call_soon_threadsafe(self._wake.set)

    def _query_status(self) -> None:
        """The daemons' status of the configured loops (runs in a worker thread)."""
        for loop in self.config.loops:
            replies = self.session.get(wire.status_key(loop), timeout=2.0)
            for reply in replies:
                if reply.ok is None:
                    continue
                status = msgpack.unpackb(reply.ok.payload.to_bytes())
                with self._lock:
                    self.known[loop] = {
                        "state": status.get("state"),
                        "severity": status.get("severity"),
                    }
                    self.active[loop] = {
                        k: bool(v) for k, v in (status.get("alarms") or {}).items()
                    }

    def _values(self, loop: str) -> dict:
        with self._lock:
            known = dict(self.known[loop])
            known["alarms"] = sorted(t for t, on in self.active[loop].items() if on)
        return known

    async def run(self, client, stop: asyncio.Event) -> None:
        """Write changes until ``stop``; the nodes' data types are read first."""
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self.written.clear()  # a restarted server has lost what we wrote
        nodes: dict[tuple[str, str], tuple] = {}
        for loop, targets in self.config.loops.items():
            for what in ("state", "severity", "alarms"):
                text = getattr(targets, what)
                if text is not None:
                    node = client.get_node(ua.NodeId.from_string(text))
                    try:
                        vtype = await node.read_data_type_as_variant_type()
                    except ua.UaStatusCodeError as exc:  # not the server's: fix the file
                        raise WritebackError(
                            f"writeback.loops.{loop}.{what}: node {text}: {type(exc).__name__}"
                        ) from None
                    nodes[(loop, what)] = (node, vtype)
        next_query = 0.0
        while not stop.is_set():
            now = self._loop.time()
            if now >= next_query:
                with contextlib.suppress(Exception):  # no daemon yet: try again next period
                    await asyncio.to_thread(self._query_status)
                next_query = now + self.config.period
            await self._write_changes(nodes)
            self._wake.clear()
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._wake.wait(), max(0.0, next_query - self._loop.time()))

    async def _write_changes(self, nodes: dict) -> None:
        for (loop, what), (node, vtype) in nodes.items():
            value = self._values(loop).get(what)
            if value is None:  # no state or severity yet
                continue
            encoded = encode_for(what, value, vtype.name)
            if self.written.get((loop, what)) == encoded:
                continue
            # noted as written even when refused: tried again when the value changes, not at every wake
            self.written[(loop, what)] = encoded
            try:
                await node.write_value(ua.DataValue(ua.Variant(encoded, vtype)))
            except ua.UaError as exc:
                self.bridge.count("write_errors", f"writeback {loop} {what}: {exc}")
                log.warning("writeback %s %s to %s: %s", loop, what, node.nodeid.to_string(), exc)
                continue
            self.bridge.count("writes")

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
