"""Key expressions: where each message of the protocol goes (``docs/protocol.md``)."""

from __future__ import annotations

PREFIX = "loopwatch"


# -- key expressions ---------------------------------------------------------------------------


def stats_key(loop: str) -> str:
    return f"{PREFIX}/loops/{loop}/stats"


def alarms_key(loop: str) -> str:
    return f"{PREFIX}/loops/{loop}/alarms"


def events_key(loop: str) -> str:
    """Registry outcomes (accepted, rejected, removed) and state changes of one loop."""
    return f"{PREFIX}/loops/{loop}/events"


def health_key(loop: str) -> str:
    """Rejected input and data-quality reports of one loop (rate-limited)."""
    return f"{PREFIX}/loops/{loop}/health"


def registry_key(loop: str) -> str:
    return f"{PREFIX}/registry/{loop}"


def status_key(loop: str) -> str:
    return f"{PREFIX}/status/{loop}"


def command_key(loop: str, command: str) -> str:
    return f"{PREFIX}/command/{loop}/{command}"


def daemon_key(daemon: str) -> str:
    """The liveliness token of a daemon."""
    return f"{PREFIX}/daemons/{daemon}"


def state_key(loop: str) -> str:
    """The replicated state of a loop (its owner publishes; every daemon keeps the latest)."""
    return f"{PREFIX}/state/{loop}"


def cache_key(samples: str) -> str:
    """The queryable of the caches of zenoh's advanced publishers on a samples key (zenoh-ext's
    ``<key>/@adv/pub/<zid>/<eid>/<meta>``): a get on it with ``_max=N`` gives the newest N
    messages cached, oldest first, with the publisher's key (accept replies of any key)."""
    return f"{samples}/@adv/**"


def bridge_status_key(bridge: str) -> str:
    """Where a bridge (``loopwatch-opcua``) reports its own health: put and queryable."""
    return f"{PREFIX}/bridges/{bridge}/status"


ALL_ALARMS = f"{PREFIX}/loops/**/alarms"
ALL_EVENTS = f"{PREFIX}/loops/**/events"
ALL_HEALTH = f"{PREFIX}/loops/**/health"
ALL_REGISTRY = f"{PREFIX}/registry/**"
ALL_STATUS = f"{PREFIX}/status/**"
ALL_COMMANDS = f"{PREFIX}/command/**"
ALL_DAEMONS = f"{PREFIX}/daemons/*"
ALL_STATE = f"{PREFIX}/state/**"


def loop_of(key: str, prefix: str, suffix: str = "") -> str:
    """The loop id inside ``prefix/<loop id>/suffix``."""
    head = f"{PREFIX}/{prefix}/"
    tail = f"/{suffix}" if suffix else ""
    if not key.startswith(head) or not key.endswith(tail) or len(key) <= len(head) + len(tail):
        raise ValueError(f"key {key!r} is not of the form {head}<loop id>{tail}")
    return key[len(head) : len(key) - len(tail)]
