"""What the tests, the benchmarks and the demo share: real Zenoh on loopback, made easy to wait on.

- :mod:`~loopwatch.testing.net`: free ports, loopback configs for a router and its clients, and
  :func:`wait_routed` (a subscription has reached the router).
- :mod:`~loopwatch.testing.waits`: :func:`wait_for` a condition, or check that one :func:`holds`
  for a while; every wait is bounded.
- :mod:`~loopwatch.testing.collect`: subscribers that keep the decoded messages.
- :mod:`~loopwatch.testing.queries`: the status and other queries, decoded.
- :mod:`~loopwatch.testing.loops`: registry entries, seeded DC motor traces and their publishing.
- :mod:`~loopwatch.testing.processes`: ``loopwatch serve`` and a router as processes, their logs,
  and ending them.
- :mod:`~loopwatch.testing.secure`: the secured site of ``deploy/security`` with a throw-away PKI.
- :mod:`~loopwatch.testing.opcua`: a real OPC UA server (asyncua, the ``opcua`` extra) whose nodes
  follow simulated loops; imported only by its tests.
- :mod:`~loopwatch.testing.web`: a web app served on a free port, a small HTTP client and a
  server-sent-event reader (the ``web`` extra).

zenoh is imported where a session is made, not by importing this package.
"""

from loopwatch.testing.collect import Collector, StatsLog
from loopwatch.testing.loops import batch, entry, fault_trace, publish, put_batches, write_registry
from loopwatch.testing.net import (
    HOST,
    client_config,
    endpoint,
    free_port,
    router_config,
    wait_routed,
    zenoh_config,
)
from loopwatch.testing.queries import loop_status, ok_replies, query
from loopwatch.testing.waits import WAIT, holds, wait_for

__all__ = [
    "HOST",
    "WAIT",
    "Collector",
    "StatsLog",
    "batch",
    "client_config",
    "endpoint",
    "entry",
    "fault_trace",
    "free_port",
    "holds",
    "loop_status",
    "ok_replies",
    "publish",
    "put_batches",
    "query",
    "router_config",
    "wait_for",
    "wait_routed",
    "write_registry",
    "zenoh_config",
]
