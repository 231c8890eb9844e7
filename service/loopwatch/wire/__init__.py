"""The wire: key expressions, message schemas and the msgpack codec that the daemon and the
clients share (``docs/protocol.md``).

>>> payload = encode({"t": 1.0, "u": 0.5, "y": 0.49})
>>> decode_samples(payload)
SampleBlock(t=[1.0], u=[0.5], y=[0.49], seq=None, mode=None, batch=False, quality=None, r=None)
>>> decode_samples(encode({"t": [1.0, 2.0], "u": [0.5], "y": [0.4, 0.5]}))
Traceback (most recent call last):
...
loopwatch.wire.codec.WireError: unequal_length: batch arrays differ in length (t 2, u 1, y 2)
"""

from loopwatch.wire.codec import (
    SINGLE,
    SINGLE_HEADS,
    SampleBlock,
    StatsEncoder,
    WireError,
    decode,
    decode_samples,
    encode,
    finite_or_none,
    read_single,
    read_singles,
)
from loopwatch.wire.keys import (
    ALL_ALARMS,
    ALL_COMMANDS,
    ALL_DAEMONS,
    ALL_EVENTS,
    ALL_HEALTH,
    ALL_REGISTRY,
    ALL_STATE,
    ALL_STATUS,
    PREFIX,
    alarms_key,
    bridge_status_key,
    cache_key,
    command_key,
    daemon_key,
    events_key,
    health_key,
    loop_of,
    registry_key,
    state_key,
    stats_key,
    status_key,
)
from loopwatch.wire.messages import (
    Alarm,
    BridgeStatus,
    Health,
    LoopEvent,
    LoopStatus,
    Sample,
    SampleBatch,
    StateMeta,
    Stats,
)

__all__ = [
    "ALL_ALARMS",
    "ALL_COMMANDS",
    "ALL_DAEMONS",
    "ALL_EVENTS",
    "ALL_HEALTH",
    "ALL_REGISTRY",
    "ALL_STATE",
    "ALL_STATUS",
    "PREFIX",
    "SINGLE",
    "SINGLE_HEADS",
    "Alarm",
    "BridgeStatus",
    "Health",
    "LoopEvent",
    "LoopStatus",
    "Sample",
    "SampleBatch",
    "SampleBlock",
    "StateMeta",
    "Stats",
    "StatsEncoder",
    "WireError",
    "alarms_key",
    "bridge_status_key",
    "cache_key",
    "command_key",
    "daemon_key",
    "decode",
    "decode_samples",
    "encode",
    "events_key",
    "finite_or_none",
    "health_key",
    "loop_of",
    "read_single",
    "read_singles",
    "registry_key",
    "state_key",
    "stats_key",
    "status_key",
]
