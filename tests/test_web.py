"""The web server's API, event stream, commands and metrics against a real daemon over Zenoh.

The daemon runs in-process on an embedded router at a free port (as in test_daemon); the web
server's :class:`PlantView` is a Zenoh client of it and its app is served by uvicorn on a free
port; the tests talk HTTP to it. The browser tests are in test_web_browser.py.
"""

from __future__ import annotations

import contextlib
import json
import re
import time
from pathlib import Path

import pytest

pytest.importorskip("starlette", reason="the web extra is not installed: pip install -e '.[web]'")

from prometheus_client.parser import text_string_to_metric_families  # noqa: E402

from loopwatch import wire  # noqa: E402
from loopwatch.commands import cli  # noqa: E402
from loopwatch.testing import Collector, client_config, fault_trace, publish, query, wait_for  # noqa: E402
from loopwatch.testing.waits import WAIT
from loopwatch.testing.web import EventStream, get, get_json, post_json, serving  # noqa: E402
from loopwatch.web.app import create_app, zenoh_identity  # noqa: E402
from loopwatch.web.plant_view import PlantView  # noqa: E402

pytestmark = pytest.mark.zenoh
TRAIN, WINDOW = 3000, 500
N = TRAIN + 4000  # the samples of a trace
LOOPS = ("area1/good", "area1/bad", "area2/other")
ENTRY = """
  - id: {id}
    samples: plant/{id}/samples
    model: {{a: [-0.8930], b: [0.1067], nk: 1}}
    undermodelling: {{lags: 20}}
    training: {{samples: {train}}}
    test: {{window: {window}, level: 0.001}}
"""
DASHBOARD = (
    Path(__file__).resolve().parent.parent / "deploy" / "grafana" / "loopwatch-dashboard.json"
)
FAULT_AT = TRAIN + 1500


def registry_text(*ids: str) -> str:
    return "loops:\n" + "".join(ENTRY.format(id=i, train=TRAIN, window=WINDOW) for i in ids)


def status(session) -> list[dict]:
    return query(session, wire.ALL_STATUS)


def trace(seed: int, at: int | None = None):
    return fault_trace(seed, N, at=at)


@contextlib.contextmanager
def plant_and_web(make_daemon, port, client_session, *, role=None, read_only=None, fault=True):
    """A daemon with LOOPS, trained; the web server; the faulty loop's alarm raised."""
    make_daemon(registry_text(*LOOPS), watch_interval=0.1)
    c = client_session(port)
    alarms = Collector(c, wire.ALL_ALARMS)
    events = Collector(c, wire.ALL_EVENTS)
    view = PlantView(client_config(port), refresh=0.5)
    try:
        with serving(create_app(view, role=role, read_only=read_only)) as base:
            time.sleep(0.3)  # the subscriptions reach the router
            publish(c, "area1/good", trace(1))
            publish(c, "area2/other", trace(3))
            publish(c, "area1/bad", trace(2, at=FAULT_AT if fault else None))
            if fault:
                wait_for(
                    lambda: alarms.messages(loop="area1/bad", kind="raised"),
                    what="the raised alarm",
                )
            wait_for(
                lambda: (
                    all(s["counters"]["samples"] == N for s in status(c)) and len(status(c)) == 3
                ),
                what="every sample counted",
            )
            last_t = float(trace(1).t[-1])
            wait_for(
                lambda: len(view.views()) == 3 and all(v.get("t") == last_t for v in view.views()),
                what="the web server's view has every loop's last stats",
            )
            yield base, c, alarms, events, view
    finally:
        alarms.close()
        events.close()


def test_the_api_lists_the_loops_in_rank_order_paged_and_by_area(make_daemon, port, client_session):
    with plant_and_web(make_daemon, port, client_session) as (base, c, alarms, events, view):
        wait_for(lambda: get_json(f"{base}/api/loops")[1]["total"] == 3, what="three loops listed")
        code, body = get_json(f"{base}/api/loops?sort=severity")
        assert code == 200
        loops = body["loops"]
        assert loops[0]["loop"] == "area1/bad", "the faulty loop is the worst actor"
        severities = [s["severity"] for s in loops]
        assert severities == sorted(severities, reverse=True)
        assert loops[0]["alarms"]["variance"] is True and loops[0]["state"] == "alarm"
        # the status maps themselves: baseline and counters as the daemon reports them
        daemon_status = {s["loop"]: s for s in status(c)}
        for s in loops:
            assert s["params"]["sigma_w2"] == daemon_status[s["loop"]]["params"]["sigma_w2"]
            assert s["counters"]["samples"] == daemon_status[s["loop"]]["counters"]["samples"]
        code, body = get_json(f"{base}/api/loops?area=area2")
        assert (code, body["total"], [s["loop"] for s in body["loops"]]) == (
            200,
            1,
            ["area2/other"],
        )
        code, body = get_json(f"{base}/api/loops?area=*/bad")
        assert [s["loop"] for s in body["loops"]] == ["area1/bad"]
        code, body = get_json(f"{base}/api/loops?sort=severity&offset=1&limit=1")
        assert body["total"] == 3 and [s["loop"] for s in body["loops"]] == [loops[1]["loop"]]
        code, body = get_json(f"{base}/api/loops?sort=state")
        assert body["loops"][0]["loop"] == "area1/bad", "a loop in alarm comes first by state"
        code, body = get_json(f"{base}/api/areas")
        assert {a["area"]: (a["loops"], a["alarms"]) for a in body["areas"]} == {
            "area1": (2, 1),
            "area2": (1, 0),
        }
        # bad input is named
        for params, word in (("sort=worst", "sort"), ("limit=x", "limit"), ("offset=-1", "offset")):
            code, body = get_json(f"{base}/api/loops?{params}")
            assert code == 400 and word in body["error"], (params, body)
        code, body = get_json(f"{base}/api/loop/area9/none")
        assert code == 404 and "area9/none" in body["error"]


def test_the_loop_view_has_history_band_baseline_and_the_alarm(make_daemon, port, client_session):
    with plant_and_web(make_daemon, port, client_session) as (base, c, alarms, events, view):
        code, v = get_json(f"{base}/api/loop/area1/bad")
        assert code == 200
        h = v["history"]
        assert len(h["t"]) >= 2 and len(h["t"]) == len(h["statistic"]) == len(h["upper"])
        assert h["t"] == sorted(h["t"])
        upper = v["params"]["thresholds"]["upper"]
        assert max(h["statistic"]) > upper, "the fault took the statistic above its band"
        assert all(u == upper for u in h["upper"])
        raised = alarms.messages(loop="area1/bad", kind="raised")[0]
        assert v["alarm_detail"]["variance"]["event_id"] == raised["event_id"]
        assert [(a["test"], a["state"]) for a in v["alarm_list"]] == [
            ("variance", "unacknowledged")
        ]
        for page in ("/", "/alarms", "/loop/area1/bad", "/static/chart.js"):
            code, body, kind = get(base + page)
            assert code == 200 and body, page


def test_an_alarm_reaches_an_event_stream_client(make_daemon, port, client_session):
    make_daemon(registry_text("area1/bad"), watch_interval=0.1)
    c = client_session(port)
    alarms = Collector(c, wire.ALL_ALARMS)
    view = PlantView(client_config(port), refresh=0.5)
    try:
        with serving(create_app(view, tick=0.2)) as base:
            streams = [EventStream(base) for _ in range(20)]  # 20 pages at once
            try:
                wait_for(lambda: app_clients(base) == 20, what="20 event-stream clients connected")
                time.sleep(0.3)
                publish(c, "area1/bad", trace(2, at=FAULT_AT))
                wait_for(lambda: alarms.messages(kind="raised"), what="the daemon's alarm")
                for stream in streams:
                    got = wait_for(
                        lambda: stream.of("alarm", loop="area1/bad", kind="raised"),
                        what="the alarm on every event stream",
                        timeout=WAIT,
                    )
                    data = got[0][1]
                    assert data["event_id"] == alarms.messages(kind="raised")[0]["event_id"]
                    assert data["state"] == "unacknowledged"
                ticks = wait_for(lambda: streams[0].of("tick"), what="a tick")
                assert ticks[-1][1]["loops"] == 1
            finally:
                for stream in streams:
                    stream.close()
            wait_for(lambda: app_clients(base) == 0, what="the closed streams detached")
    finally:
        alarms.close()


def app_clients(base: str) -> int:
    """The event-stream clients the server counts, from its own /metrics."""
    text = get(f"{base}/metrics")[1].decode()
    return int(
        next(
            float(x.split()[1])
            for x in text.splitlines()
            if x.startswith("loopwatch_web_event_clients ")
        )
    )


def test_acknowledge_and_shelve_go_through_the_command_keys(make_daemon, port, client_session):
    with plant_and_web(make_daemon, port, client_session) as (base, c, alarms, events, view):
        # without the pages' header (another site's form or fetch) a command is refused
        code, reply = post_json(f"{base}/api/command/ack/area1/bad?test=variance", headers={})
        assert code == 403 and "X-Loopwatch-Command" in reply["error"]
        time.sleep(0.3)
        assert not events.messages(event="acknowledged")
        code, reply = post_json(f"{base}/api/command/ack/area1/bad?test=variance")
        assert code == 200, reply
        assert reply["acknowledged"] == ["variance"] and reply["daemon"] == "t1"
        wait_for(
            lambda: events.messages(loop="area1/bad", event="acknowledged"),
            what="the acknowledged event",
        )
        wait_for(
            lambda: (
                [a["state"] for a in get_json(f"{base}/api/alarms")[1]["alarms"]]
                == ["acknowledged"]
            ),
            what="the alarm listed as acknowledged",
        )
        code, reply = post_json(f"{base}/api/command/shelve/area1/bad?test=variance&minutes=30")
        assert code == 200 and reply["shelved"] == ["variance"]
        assert abs(reply["until"] - (time.time() + 1800)) < 60
        wait_for(
            lambda: events.messages(loop="area1/bad", event="shelved"), what="the shelved event"
        )
        body = wait_for(
            lambda: (b := get_json(f"{base}/api/alarms")[1])["counts"]["shelved"] == 1 and b,
            what="the alarm listed as shelved",
        )
        assert body["counts"] == {"unacknowledged": 0, "acknowledged": 0, "shelved": 1}
        assert body["rate"][-1] == 1, "one alarm raised in the last 10 minutes"
        code, reply = post_json(f"{base}/api/command/unshelve/area1/bad")
        assert code == 200 and set(reply["unshelved"]) == {"variance", "mean"}
        # errors are the daemon's, named
        code, reply = post_json(f"{base}/api/command/shelve/area1/bad?minutes=99999")
        assert code == 502 and "minutes" in reply["error"]
        code, reply = post_json(f"{base}/api/command/ack/area1/bad?test=nope")
        assert code == 502 and "nope" in reply["error"]
        code, reply = post_json(f"{base}/api/command/reboot/area1/bad")
        assert code == 404 and "reboot" in reply["error"]


def test_a_read_only_server_refuses_commands_and_sends_none(make_daemon, port, client_session):
    with plant_and_web(make_daemon, port, client_session, role="hmi") as (
        base,
        c,
        alarms,
        events,
        view,
    ):
        assert get_json(f"{base}/api/info")[1]["read_only"] is True
        code, reply = post_json(f"{base}/api/command/ack/area1/bad")
        assert code == 403 and "hmi" in reply["error"]
        # the positive control: the same command sent by an engineering client is acknowledged
        # (so the one refused above would have been heard had it been sent)
        time.sleep(0.3)
        assert not events.messages(event="acknowledged")
        reply = list(c.get(wire.command_key("area1/bad", "ack"), timeout=5.0))
        assert reply and reply[0].ok is not None
        wait_for(
            lambda: events.messages(event="acknowledged"), what="the control's acknowledgement"
        )
        assert len(events.messages(event="acknowledged")) == 1


def test_metrics_parse_and_agree_with_the_status(make_daemon, port, client_session):
    with plant_and_web(make_daemon, port, client_session) as (base, c, alarms, events, view):
        daemon_status = {s["loop"]: s for s in status(c)}
        view.poll_now()
        wait_for(
            lambda: (
                view.polled_at
                and all(
                    v["counters"].get("samples") == daemon_status[v["loop"]]["counters"]["samples"]
                    for v in view.views()
                )
            ),
            what="the view's counters caught up",
        )
        code, body, kind = get(f"{base}/metrics")
        assert code == 200 and kind.startswith("text/plain")
        families = {f.name: f for f in text_string_to_metric_families(body.decode())}

        def value(name, loop, **labels):
            found = [
                s.value
                for s in families[name].samples
                if s.labels.get("loop") == loop
                and all(s.labels.get(k) == v for k, v in labels.items())
                and s.name == (name + "_total" if families[name].type == "counter" else name)
            ]
            assert len(found) == 1, (name, loop, labels, found)
            return found[0]

        for loop, s in daemon_status.items():
            assert value("loopwatch_loop_samples", loop, daemon="t1") == s["counters"]["samples"]
            assert value("loopwatch_loop_tested", loop) == s["counters"]["tested"]
            assert value("loopwatch_loop_alarms_raised", loop) == s["counters"]["alarms_raised"]
            assert value("loopwatch_loop_lost", loop) == s["counters"]["lost"]
            assert value("loopwatch_loop_recovered", loop) == s["counters"]["recovered"]
            assert value("loopwatch_loop_active_alarms", loop) == sum(s["alarms"].values())
            assert value("loopwatch_loop_state", loop, state=s["state"]) == 1.0
            assert value("loopwatch_loop_statistic", loop) == pytest.approx(s["statistic"])
            assert value("loopwatch_loop_severity", loop) == pytest.approx(s["severity"])
        assert daemon_status["area1/bad"]["counters"]["alarms_raised"] >= 1
        loops = [
            x for x in families["loopwatch_daemon_loops"].samples if x.labels == {"daemon": "t1"}
        ]
        assert [x.value for x in loops] == [3.0]
        assert families["loopwatch_loop_samples"].type == "counter"
        assert families["loopwatch_loop_statistic"].type == "gauge"
        # every loopwatch series the Grafana dashboard asks for is exposed
        exposed = {x.name for f in families.values() for x in f.samples}
        exposed |= {
            f.name + "_total" for f in families.values() if f.type == "counter"
        }  # none counted yet
        dashboard = json.loads(DASHBOARD.read_text())
        exprs = [t["expr"] for panel in dashboard["panels"] for t in panel["targets"]]
        exprs += [v["definition"] for v in dashboard["templating"]["list"] if "definition" in v]
        asked = {m for e in exprs for m in re.findall(r"\b(loopwatch_[a-z_]+|process_[a-z_]+)", e)}
        assert asked and asked <= exposed, asked - exposed


def test_the_command_line_names_bad_input(capsys):
    assert cli.main(["web", "--listen", "localhost"]) == 2
    assert "--listen 'localhost' is not HOST:PORT" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["web", "--refresh", "0"])
    assert "--refresh: must be > 0" in capsys.readouterr().err


def test_bad_input_and_the_identity(tmp_path):
    conf = client_config(1)
    assert zenoh_identity(conf) is None
    conf.insert_json5("transport/auth/usrpwd/user", '"hmi"')
    assert zenoh_identity(conf) == "hmi"
    with pytest.raises(ValueError, match="refresh"):
        PlantView(conf, refresh=0)
