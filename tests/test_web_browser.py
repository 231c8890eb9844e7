"""The pages in a real browser: Playwright for Python driving Debian's Chromium.

Real processes on loopback: ``loopwatch serve`` on an embedded router at a free port, the
simulated plant publisher (``clients/plant.py``) with a pole change injected into one loop, and
``loopwatch web`` as a client of the router. A Zenoh client of the test watches the daemon's
alarms and events, so that what the page shows is timed against what the daemon sent.

The role test runs the secured site of deploy/security (as test_security does: a throw-away CA,
the committed files) with ``loopwatch web --zenoh-config hmi.json5`` and the router's real
access control.
"""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import yaml

pytest.importorskip("playwright", reason="the browser-test extra is not installed")
pytest.importorskip("starlette", reason="the web extra is not installed")

from playwright.sync_api import sync_playwright  # noqa: E402
from prometheus_client.parser import text_string_to_metric_families  # noqa: E402

from loopwatch import wire  # noqa: E402
from loopwatch.daemon import Daemon  # noqa: E402
from loopwatch.sim import plants  # noqa: E402
from loopwatch.testing import (  # noqa: E402
    Collector,
    batch,
    client_config,
    free_port,
    publish,
    query,
    wait_for,
)
from loopwatch.testing.processes import stop_process as stop  # noqa: E402
from loopwatch.testing.secure import SECURE_LOOP, SECURE_REGISTRY, SECURE_SAMPLES, SECURE_TOKEN  # noqa: E402
from loopwatch.testing.waits import WAIT
from loopwatch.testing.web import get, post_json, serving  # noqa: E402
from loopwatch.web.app import create_app  # noqa: E402
from loopwatch.web.plant_view import PlantView  # noqa: E402

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]
CHROMIUM = "/usr/bin/chromium"
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
]
LOOPS = [
    "area1/dcmotor1=dc_motor",
    "area1/dcmotor2=dc_motor:gain=1.2,noise_std=0.015",
    "area2/fic101=fopdt",
    "area2/tic201=sopdt",
]
FAULTY = "area1/dcmotor1"
ASSESSED = "area1/dcmotor2"
RATE, SPEED = 10, 25  # 10 samples per plant second, 25x real time: 250 samples/s per loop
TRAIN, WINDOW = 1000, 100  # trained 4 s after the start
FAULT_AT, DURATION = 300, 900  # plant seconds: the fault 12 s after the start, the end at 36 s
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def _plant_args(*extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "clients.plant",
        *[a for s in LOOPS for a in ("--loops", s)],
        "--rate",
        str(RATE),
        *extra,
    ]


@contextlib.contextmanager
def browser(tmp_path: Path):
    if not Path(CHROMIUM).exists():
        pytest.fail(
            f"{CHROMIUM} is missing: apt-get install -y chromium (the Makefile's install step does)"
        )
    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(tmp_path / "chromium-profile"),
            executable_path=CHROMIUM,
            headless=True,
            args=FLAGS,
            viewport={"width": 1280, "height": 900},
        )
        try:
            yield context
        finally:
            context.close()


def web_process(*args: str) -> tuple[subprocess.Popen, str]:
    """``loopwatch web`` as a process; returns it and the address it printed."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "loopwatch.commands.cli", "web", "--listen", "127.0.0.1:0", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=ENV,
    )
    lines: list[str] = []

    def read() -> None:
        for line in proc.stdout:
            lines.append(line)

    threading.Thread(target=read, daemon=True).start()
    try:
        found = wait_for(
            lambda: (
                next(
                    (m for line in lines if (m := re.search(r"serving (http://\S+)/", line))), None
                )
                or proc.poll() is not None
            ),
            timeout=30,
            what="loopwatch web's address",
        )
    except AssertionError:
        stop(proc)
        raise
    if proc.poll() is not None:
        raise AssertionError(f"loopwatch web exited {proc.returncode}: {''.join(lines)}")
    return proc, found.group(1)


@pytest.fixture(scope="module")
def plant(tmp_path_factory):
    """Daemon, web server and Zenoh watcher up; the plant publisher not yet started."""
    tmp = tmp_path_factory.mktemp("web-plant")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    registry = tmp / "registry.yaml"
    entries = yaml.safe_load(
        subprocess.run(
            _plant_args(
                "--print-registry", "--training-samples", str(TRAIN), "--window", str(WINDOW)
            ),
            check=True,
            capture_output=True,
            text=True,
            env=ENV,
        ).stdout
    )
    for e in entries["loops"]:
        if e["id"] == ASSESSED:  # the loop page shows assessments where the status has them
            e["assess"] = {"enabled": True, "horizon": 1000, "every": 200}
    registry.write_text(yaml.safe_dump(entries, sort_keys=False))
    procs: list[subprocess.Popen] = []
    daemon = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "loopwatch.commands.cli",
            "serve",
            "--registry",
            str(registry),
            "--state-dir",
            str(tmp / "state"),
            "--listen",
            endpoint,
            "--daemon-id",
            "web1",
        ],
        stdout=subprocess.DEVNULL,
        stderr=open(tmp / "daemon.log", "w"),
        env=ENV,
    )
    procs.append(daemon)
    session = None
    alarms = events = None
    try:
        session = wait_for(
            lambda: daemon.poll() is not None or _try_open(client_config(port)),
            timeout=30,
            what="the daemon's router",
        )
        if daemon.poll() is not None:  # say why, rather than time out on a daemon that is gone
            raise AssertionError(
                f"loopwatch serve exited {daemon.returncode}: "
                + (tmp / "daemon.log").read_text()[-2000:]
            )
        alarms = Collector(session, wire.ALL_ALARMS)
        events = Collector(session, wire.ALL_EVENTS)
        wait_for(
            lambda: len(list(session.get(wire.ALL_STATUS, timeout=1.0))) == len(LOOPS),
            timeout=30,
            what="the daemon's loops",
        )
        web, base = web_process("--connect", endpoint, "--refresh", "1")
        procs.append(web)
        yield {
            "endpoint": endpoint,
            "session": session,
            "alarms": alarms,
            "events": events,
            "base": base,
            "procs": procs,
        }
    finally:
        for c in (alarms, events):
            if c is not None:
                c.close()
        if session is not None:
            session.close()
        for p in reversed(procs):
            stop(p)


def _try_open(conf):
    import zenoh

    try:
        return zenoh.open(conf)
    except zenoh.ZError:
        return None


def _start_plant(plant: dict) -> subprocess.Popen:
    proc = subprocess.Popen(
        _plant_args(
            "--connect",
            plant["endpoint"],
            "--mode",
            "client",
            "--speed",
            str(SPEED),
            "--batch",
            "10",
            "--duration",
            str(DURATION),
            "--fault",
            f"{FAULTY}@{FAULT_AT}s:poles",
        ),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=ENV,
    )
    plant["procs"].append(proc)
    plant["publisher"] = proc
    return proc


def test_the_pages_list_the_loops_show_the_alarm_in_time_and_acknowledge_it(plant, tmp_path):
    base, alarms, events = plant["base"], plant["alarms"], plant["events"]
    with browser(tmp_path) as context:
        page = context.new_page()
        page.goto(base + "/")
        # the page lists the running loops (the daemon knows them before any sample)
        for spec in LOOPS:
            page.wait_for_selector(f'#loops tr[data-loop="{spec.split("=")[0]}"]', timeout=10_000)
        assert page.locator("#loops tbody tr").count() == len(LOOPS)
        page.wait_for_selector("#conn:text('live')", timeout=10_000)
        _start_plant(plant)
        # trained: the rows say monitoring
        page.wait_for_function(
            "document.querySelectorAll('#loops tbody .badge.monitoring').length >= 3",
            timeout=30_000,
        )
        page.screenshot(path=str(tmp_path / "bad-actors-before.png"))
        # the injected fault: the alarm is in the page within 2 s of the daemon's event
        wait_for(
            lambda: alarms.messages(loop=FAULTY, kind="raised"),
            timeout=60,
            what="the daemon's alarm",
        )
        seen = time.monotonic()
        raised = alarms.messages(loop=FAULTY, kind="raised")[0]
        page.wait_for_selector(
            f'#alarm-panel tr[data-alarm="{FAULTY}|variance"][data-state="unacknowledged"]',
            timeout=max(1.0, 2.0 - (time.monotonic() - seen)) * 1000,
        )
        page.wait_for_selector(f'#loops tr.alarm[data-loop="{FAULTY}"]', timeout=5_000)
        assert raised["event_id"] == f"{FAULTY}#1"
        shots = os.environ.get(
            "LOOPWATCH_SCREENSHOTS"
        )  # the README's pictures: LOOPWATCH_SCREENSHOTS=docs
        if shots:
            time.sleep(3)
            page.screenshot(path=f"{shots}/web-bad-actors.png", full_page=True)
        # the loop's page: chart drawn, baseline shown, acknowledge from the page reaches the daemon
        page.click(f'#loops a[href="/loop/{FAULTY}"]')
        page.wait_for_selector(
            '#alarms tr[data-test="variance"][data-state="unacknowledged"]', timeout=10_000
        )
        page.wait_for_selector('#baseline dd[data-key="sigma_w2"]', timeout=10_000)
        assert page.locator('#baseline dd[data-key="thresholds.upper"]').inner_text() != "-"
        if shots:
            page.screenshot(path=f"{shots}/web-loop.png", full_page=True)
        button = page.locator('#alarms tr[data-test="variance"] button.ack')
        assert button.is_enabled()
        assert not events.messages(loop=FAULTY, event="acknowledged")
        button.click()
        wait_for(
            lambda: events.messages(loop=FAULTY, event="acknowledged"),
            timeout=WAIT,
            what="the acknowledged event from the daemon",
        )
        assert events.messages(loop=FAULTY, event="acknowledged")[0]["reason"] == "variance"
        page.wait_for_selector(
            '#alarms tr[data-test="variance"][data-state="acknowledged"]', timeout=10_000
        )
        # a loop with online assessments shows them
        page.goto(f"{base}/loop/{ASSESSED}")
        page.wait_for_selector('#assessments dd[data-key="service_factor"]', timeout=20_000)
        assert page.locator('#assessments dd[data-key="service_factor"]').inner_text() == "1"
        assert page.locator('#assessments dd[data-key="samples"]').inner_text() == "1000"
        # the alarm list says so too, in ISA-18.2 terms
        page.goto(base + "/alarms")
        page.wait_for_selector(
            f'#alarm-list tr[data-alarm="{FAULTY}|variance"][data-state="acknowledged"]',
            timeout=10_000,
        )
        assert page.locator("#n-acknowledged").inner_text() == "1"
        assert int(page.locator("#rate-now").inner_text()) >= 1


def test_metrics_parse_and_agree_with_the_status(plant):
    session, base = plant["session"], plant["base"]
    publisher = plant.get("publisher") or _start_plant(plant)
    publisher.wait(timeout=120)  # the counters stop moving once the publisher is done

    def statuses() -> dict:
        return {
            m["loop"]: m
            for m in (
                msgpack.unpackb(r.ok.payload.to_bytes())
                for r in session.get(wire.ALL_STATUS, timeout=5.0)
                if r.ok is not None
            )
        }

    def samples_in_metrics() -> dict:
        text = get(base + "/metrics")[1].decode()
        fams = {f.name: f for f in text_string_to_metric_families(text)}
        return fams, {
            s.labels["loop"]: s.value
            for s in fams["loopwatch_loop_samples"].samples
            if s.name == "loopwatch_loop_samples_total"
        }

    settled = wait_for(
        lambda: (
            (s := statuses())
            and all(v["counters"]["samples"] == DURATION * RATE for v in s.values())
            and s
        ),
        timeout=30,
        what="every sample counted",
    )
    fams, samples = wait_for(
        lambda: (
            (r := samples_in_metrics())[1]
            == {k: v["counters"]["samples"] for k, v in settled.items()}
            and r
        ),
        timeout=15,
        what="/metrics to catch up with the status",
    )
    assert set(samples) == {s.split("=")[0] for s in LOOPS}

    def one(name: str, loop: str, **labels) -> float:
        vals = [
            s.value
            for s in fams[name].samples
            if s.labels.get("loop") == loop
            and all(s.labels.get(k) == v for k, v in labels.items())
            and not s.name.endswith("_created")
        ]
        assert len(vals) == 1, (name, loop, vals)
        return vals[0]

    for loop, s in settled.items():
        assert one("loopwatch_loop_tested", loop, daemon="web1") == s["counters"]["tested"]
        assert one("loopwatch_loop_alarms_raised", loop) == s["counters"]["alarms_raised"]
        assert one("loopwatch_loop_state", loop, state=s["state"]) == 1.0
        assert one("loopwatch_loop_active_alarms", loop) == sum(s["alarms"].values())
        if s["statistic"] is not None:
            assert one("loopwatch_loop_statistic", loop) == pytest.approx(s["statistic"])
    assert settled[FAULTY]["counters"]["alarms_raised"] >= 1
    assert [
        x.value for x in fams["loopwatch_daemon_loops"].samples if x.labels == {"daemon": "web1"}
    ] == [len(LOOPS)]


# -- the role, with the real access control --------------------------------------------------------------


def test_the_hmi_server_cannot_acknowledge_and_the_engineering_one_can(site, tmp_path):
    """A secured site: the hmi web server shows the alarm with disabled buttons and refuses the
    command; the same command forced through its Zenoh session is dropped by the router; the
    engineering web server acknowledges (the positive control)."""
    registry = tmp_path / "registry.yaml"
    registry.write_text(SECURE_REGISTRY)
    d = Daemon(
        site.config("daemon"),
        registry=registry,
        state_dir=tmp_path / "state",
        daemon_id="sec1",
        watch_interval=0.1,
    )
    d.start()
    procs: list[subprocess.Popen] = []
    eng = site.open("engineering")
    events = Collector(eng, wire.ALL_EVENTS)
    alarms = Collector(eng, wire.ALL_ALARMS)
    forced = PlantView(site.config("hmi"), refresh=1.0)  # hmi's identity, its buttons not disabled
    try:
        hmi_proc, hmi = web_process("--zenoh-config", str(site.file("hmi")), "--refresh", "1")
        procs.append(hmi_proc)
        eng_proc, engineering = web_process(
            "--zenoh-config", str(site.file("engineering")), "--refresh", "1"
        )
        procs.append(eng_proc)
        publisher = site.open("plant-publisher")
        liveliness = publisher.liveliness().declare_token(SECURE_TOKEN)
        time.sleep(0.5)
        loop = plants.dc_motor(seed=2)
        loop.schedule(plants.Fault("poles", at=1300))
        trace = loop.run(2000)
        for k in range(0, 2000, 100):
            publisher.put(SECURE_SAMPLES, batch(trace, k, k + 100))
        wait_for(
            lambda: alarms.messages(loop=SECURE_LOOP, kind="raised"), timeout=30, what="the alarm"
        )
        with browser(tmp_path) as context:
            page = context.new_page()
            page.goto(f"{hmi}/loop/{SECURE_LOOP}")
            page.wait_for_selector(
                '#alarms tr[data-test="variance"][data-state="unacknowledged"]', timeout=15_000
            )
            assert page.locator("#role").inner_text().endswith("(read-only)")
            assert page.locator('#alarms tr[data-test="variance"] button.ack').is_disabled()
            assert page.locator('#alarms tr[data-test="variance"] button.shelve').is_disabled()
            assert page.locator("#readonly").is_visible()
            # the server refuses the command itself
            code, reply = post_json(f"{hmi}/api/command/ack/{SECURE_LOOP}")
            assert code == 403 and "hmi" in reply["error"]
            # and had it sent it, the router's access control drops it: no daemon answers
            with serving(create_app(forced, role="hmi", read_only=False)) as forced_base:
                code, reply = post_json(f"{forced_base}/api/command/ack/{SECURE_LOOP}", timeout=20)
            assert code == 504 and "no daemon answered" in reply["error"]
            assert not events.messages(event="acknowledged")
            # the positive control: the engineering server's page acknowledges
            page.goto(f"{engineering}/loop/{SECURE_LOOP}")
            button = page.locator('#alarms tr[data-test="variance"] button.ack')
            page.wait_for_selector(
                '#alarms tr[data-test="variance"][data-state="unacknowledged"]', timeout=15_000
            )
            assert button.is_enabled()
            button.click()
            wait_for(
                lambda: events.messages(loop=SECURE_LOOP, event="acknowledged"),
                timeout=WAIT,
                what="engineering's acknowledgement",
            )
            page.wait_for_selector(
                '#alarms tr[data-test="variance"][data-state="acknowledged"]', timeout=10_000
            )
        liveliness.undeclare()
    finally:
        events.close()
        alarms.close()
        for p in reversed(procs):
            stop(p)
        d.stop()


def test_the_loop_page_says_why_a_loop_cannot_alarm(make_daemon, port, client_session, tmp_path):
    """A loop whose training record cannot identify its model (a constant input): the status's
    reason is on its page; a loop that monitors shows none."""
    entry = (
        "  - id: {id}\n    samples: plant/{id}/samples\n    model: {{na: 1, nb: 1, nk: 1}}\n"
        "    training: {{samples: 1000}}\n    test: {test}\n"
    )
    make_daemon(
        "loops:\n"
        + entry.format(id="area9/flat", test="{method: cusum}")
        + entry.format(id="area9/moving", test="{method: window, window: 100}"),
        watch_interval=0.1,
    )
    c = client_session(port)
    view = PlantView(client_config(port), refresh=0.5)
    moving = plants.dc_motor(seed=5).run(1500)
    flat = plants.Trace(moving.t, np.full(len(moving.t), 0.3), moving.y, moving.r)
    with serving(create_app(view)) as base:
        publish(c, "area9/flat", flat)
        publish(c, "area9/moving", moving)

        def settled():
            got = {s["loop"]: s for s in query(c, wire.ALL_STATUS)}
            done = len(got) == 2 and got["area9/moving"]["state"] == "monitoring"
            return got if done and got["area9/flat"]["state"] == "failed" else None

        reason = wait_for(settled, timeout=WAIT, what="both trainings")["area9/flat"]["reason"]
        assert "constant" in reason
        with browser(tmp_path) as context:
            page = context.new_page()
            page.goto(f"{base}/loop/area9/flat")
            page.wait_for_selector("#reason:not([hidden])", timeout=15_000)
            assert page.locator("#reason").inner_text() == reason
            assert page.locator("#state .badge").inner_text() == "failed"
            page.goto(f"{base}/loop/area9/moving")
            page.wait_for_selector("#state .badge.monitoring", timeout=15_000)
            assert page.locator("#reason").is_hidden()
