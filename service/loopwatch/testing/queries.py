"""The daemon's queryables from a test's side: replies decoded, errors made loud."""

from __future__ import annotations

from typing import TYPE_CHECKING

import msgpack

from loopwatch import wire

if TYPE_CHECKING:
    import zenoh


def query(session: zenoh.Session, selector: str, timeout: float = 5.0) -> list[dict]:
    """Every reply to ``selector``, msgpack-decoded; an error reply fails with its text."""
    out = []
    for reply in session.get(selector, timeout=timeout):
        assert reply.ok is not None, reply.err.payload.to_string()
        out.append(msgpack.unpackb(reply.ok.payload.to_bytes()))
    return out


def ok_replies(
    session: zenoh.Session, selector: str, timeout: float = 2.0
) -> list[tuple[str, bytes]]:
    """(key, payload) of the good replies, the errors left out: for checks of who may ask what."""
    return [
        (str(r.ok.key_expr), r.ok.payload.to_bytes())
        for r in session.get(selector, timeout=timeout)
        if r.ok is not None
    ]


def loop_status(session: zenoh.Session, loop: str, timeout: float = 5.0) -> dict | None:
    """The status of one loop, or None while no daemon runs it."""
    found = query(session, wire.status_key(loop), timeout)
    return found[0] if found else None
