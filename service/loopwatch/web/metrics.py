"""``/metrics``: the plant in Prometheus' exposition format, from the web server's view.

Per loop (labels ``loop`` and ``daemon``): gauges of the statistic, the severity, the state
(one series per state, 1 for the loop's current one) and the active alarms; counters of the
samples received, tested, rejected (label ``reason``), lost (missing by ``seq``) and
recovered (from the publishers' caches), and the alarms raised, as the daemon's status counts
them. Per daemon: gauges of its loops, loops per state and active alarms. And
the web server's own: event-stream clients, messages received, age of the last status poll,
and its process (CPU, memory).
"""

from __future__ import annotations

import math
import time

from prometheus_client import CollectorRegistry, ProcessCollector, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector

from loopwatch.web.hub import Hub
from loopwatch.web.plant_view import PlantView

STATES = ("training", "fitting", "monitoring", "alarm", "failed")
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


def _finite(v) -> float:
    return (
        float(v)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        else math.nan
    )


class PlantCollector(Collector):
    def __init__(self, view: PlantView, hub: Hub | None = None):
        self.view, self.hub = view, hub

    def collect(self):
        ll = ["loop", "daemon"]
        statistic = GaugeMetricFamily(
            "loopwatch_loop_statistic",
            "the window statistic S of the last tested sample (eq. 8)",
            labels=ll,
        )
        severity = GaugeMetricFamily(
            "loopwatch_loop_severity",
            "how far the statistic is outside its band, in band widths (negative inside)",
            labels=ll,
        )
        state = GaugeMetricFamily(
            "loopwatch_loop_state", "1 for the loop's current state", labels=[*ll, "state"]
        )
        active = GaugeMetricFamily(
            "loopwatch_loop_active_alarms", "active alarms (variance and mean tests)", labels=ll
        )
        samples = CounterMetricFamily("loopwatch_loop_samples", "samples received", labels=ll)
        tested = CounterMetricFamily("loopwatch_loop_tested", "samples tested", labels=ll)
        rejected = CounterMetricFamily(
            "loopwatch_loop_rejected",
            "messages or samples rejected, by reason",
            labels=[*ll, "reason"],
        )
        raised = CounterMetricFamily("loopwatch_loop_alarms_raised", "alarms raised", labels=ll)
        lost = CounterMetricFamily(
            "loopwatch_loop_lost", "samples missing by seq that no cache gave back", labels=ll
        )
        recovered = CounterMetricFamily(
            "loopwatch_loop_recovered", "samples of holes the publishers' caches gave", labels=ll
        )
        per_daemon: dict[str, dict] = {}
        for v in self.view.views():
            labels = [v["loop"], v.get("daemon") or ""]
            statistic.add_metric(labels, _finite(v.get("statistic")))
            severity.add_metric(labels, _finite(v.get("severity")))
            for s in STATES:
                state.add_metric([*labels, s], 1.0 if v.get("state") == s else 0.0)
            n_active = sum(bool(a) for a in (v.get("alarms") or {}).values())
            active.add_metric(labels, n_active)
            counters = v.get("counters") or {}
            if "samples" in counters:  # no status answered yet: the counts are not known
                samples.add_metric(labels, counters["samples"])
                tested.add_metric(labels, counters.get("tested", 0))
                raised.add_metric(labels, counters.get("alarms_raised", 0))
                lost.add_metric(labels, counters.get("lost", 0))
                recovered.add_metric(labels, counters.get("recovered", 0))
                for reason, n in sorted((counters.get("rejected") or {}).items()):
                    rejected.add_metric([*labels, reason], n)
            d = per_daemon.setdefault(
                labels[1], {"loops": 0, "alarms": 0, "states": dict.fromkeys(STATES, 0)}
            )
            d["loops"] += 1
            d["alarms"] += n_active
            if v.get("state") in d["states"]:
                d["states"][v["state"]] += 1
        yield from (
            statistic,
            severity,
            state,
            active,
            samples,
            tested,
            rejected,
            raised,
            lost,
            recovered,
        )
        loops = GaugeMetricFamily(
            "loopwatch_daemon_loops", "loops the daemon runs", labels=["daemon"]
        )
        in_state = GaugeMetricFamily(
            "loopwatch_daemon_loops_in_state",
            "the daemon's loops per state",
            labels=["daemon", "state"],
        )
        alarms = GaugeMetricFamily(
            "loopwatch_daemon_active_alarms",
            "active alarms of the daemon's loops",
            labels=["daemon"],
        )
        for daemon, d in sorted(per_daemon.items()):
            loops.add_metric([daemon], d["loops"])
            alarms.add_metric([daemon], d["alarms"])
            for s, n in d["states"].items():
                in_state.add_metric([daemon, s], n)
        yield from (loops, in_state, alarms)
        received = CounterMetricFamily(
            "loopwatch_web_messages", "Zenoh messages the web server received", labels=["kind"]
        )
        for kind, n in sorted(self.view.counters.items()):
            received.add_metric([kind], n)
        yield received
        age = GaugeMetricFamily(
            "loopwatch_web_status_age_seconds", "seconds since the last full status poll"
        )
        polled = self.view.polled_at
        age.add_metric([], time.time() - polled if polled is not None else math.nan)
        yield age
        if self.hub is not None:
            clients = GaugeMetricFamily(
                "loopwatch_web_event_clients", "pages connected to the event stream"
            )
            clients.add_metric([], self.hub.clients)
            yield clients


def make_registry(view: PlantView, hub: Hub | None = None) -> CollectorRegistry:
    registry = CollectorRegistry(auto_describe=False)
    registry.register(PlantCollector(view, hub))
    ProcessCollector(registry=registry)
    return registry


def exposition(registry: CollectorRegistry) -> bytes:
    return generate_latest(registry)
