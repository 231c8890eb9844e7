"""The secured deployment of deploy/security, end to end over TLS on loopback.

A throw-away CA, the router's certificate (CN and subjectAltName ``localhost``) and one client
certificate per role (CN = the role's name) are made with ``openssl`` in a temporary directory;
the passwords are random and written to a dictionary file there. Each committed JSON5 file is
loaded with zenoh's own parser after its ``/etc/loopwatch/`` placeholder paths are pointed at
that directory, and only the endpoints (a free port per test) and the password are overridden.

The router is an in-process zenoh session in mode ``router`` opened from ``router.json5``; the
daemon runs in-process from ``daemon.json5``. Every "this never arrives" check comes after a
positive control showing that the same path works for a role that is allowed, so that it
cannot pass because nothing works at all.

Denied puts are sent with ``session.put``, which a client sends to its router whatever it knows
of subscribers, so it is the router's access control that drops them. (A *declared* publisher
sends only while it knows of a matching subscriber: that is why roles that publish are also
allowed to receive subscriber declarations.)
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest
import zenoh

from loopwatch import wire
from loopwatch.commands.serve import add_arguments, daemon_config
from loopwatch.daemon import Daemon
from loopwatch.testing import Collector, batch, fault_trace, holds, ok_replies, wait_for
from loopwatch.testing import loop_status as status_of
from loopwatch.testing.secure import (
    PLACEHOLDER,
    ROLES,
    SECURE_LOOP,
    SECURE_REGISTRY,
    SECURE_SAMPLES,
    SECURE_TOKEN,
    Site,
)
from loopwatch.testing.secure import SECURE_TRAIN as TRAIN
from loopwatch.testing.secure import SECURE_WINDOW as WINDOW
from loopwatch.testing.waits import WAIT

DEPLOY = Path(__file__).resolve().parent.parent / "deploy" / "security"
LOOP, SAMPLES, TOKEN, REGISTRY = SECURE_LOOP, SECURE_SAMPLES, SECURE_TOKEN, SECURE_REGISTRY
SEED, FAULT_AT = 2, 1300  # the plant's trace: the DC motor, a poles fault at sample 1300
NEVER = 0.5  # seconds a negative check waits, after its positive control


def entry_json(loop: str) -> str:
    return json.dumps(
        {
            "samples": f"plant/{loop}/samples",
            "model": {"a": [-0.8930], "b": [0.1067], "nk": 1},
            "undermodelling": {"lags": 20},
            "training": {"samples": TRAIN},
            "test": {"window": WINDOW, "level": 0.001},
        }
    )


class Results(Collector):
    """A collector for wide subscriptions, which also see registry entries (JSON text, not msgpack)."""

    def _on(self, sample: zenoh.Sample) -> None:
        if not str(sample.key_expr).startswith(wire.PREFIX + "/registry/"):
            super()._on(sample)


@pytest.fixture
def daemon(site, make_daemon):
    """The site's daemon, a client of its router with the daemon's identity, running the loop."""
    return make_daemon(REGISTRY, conf=site.config("daemon"), daemon_id="sec1", watch_interval=0.1)


# -- helpers over zenoh -------------------------------------------------------------------------------


def loop_status(session, loop: str = LOOP) -> dict | None:
    return status_of(session, loop)


def samples_counted(session, loop: str = LOOP) -> int | None:
    st = loop_status(session, loop)
    return None if st is None else st["counters"]["samples"]


def plant_trace(n: int = 2000):
    return fault_trace(SEED, n, at=FAULT_AT)


# -- the files ------------------------------------------------------------------------------------------


def _get(conf: zenoh.Config, key: str):
    return json.loads(conf.get_json(key))


def test_every_config_file_parses_with_zenohs_own_parser_and_holds_no_secret():
    files = sorted(DEPLOY.glob("*.json5"))
    assert {f.stem for f in files} == {"router", *ROLES}
    confs = {f.stem: zenoh.Config.from_file(str(f)) for f in files}  # raises on any unknown key

    router = confs.pop("router")
    assert _get(router, "mode") == "router"
    assert all(e.startswith("tls/") for e in _get(router, "listen/endpoints"))
    assert _get(router, "transport/link/protocols") == ["tls"]
    rtls = _get(router, "transport/link/tls")
    assert rtls["enable_mtls"] is True and rtls["root_ca_certificate"].startswith(PLACEHOLDER)
    assert _get(router, "transport/auth/usrpwd/dictionary_file").startswith(PLACEHOLDER)
    acl = _get(router, "access_control")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert all(r["permission"] == "allow" for r in acl["rules"])
    # each role is bound to both its certificate's common name and its user name
    assert {s["id"]: (s["cert_common_names"], s["usernames"]) for s in acl["subjects"]} == {
        role: ([role], [role]) for role in ROLES
    }

    for role, conf in confs.items():
        assert _get(conf, "mode") == "client"
        assert all(e.startswith("tls/") for e in _get(conf, "connect/endpoints"))
        tls = _get(conf, "transport/link/tls")
        assert tls["enable_mtls"] is True
        assert tls["root_ca_certificate"] == f"{PLACEHOLDER}tls/ca.pem"
        assert tls["connect_certificate"] == f"{PLACEHOLDER}tls/{role}.pem"
        assert tls["connect_private_key"] == f"{PLACEHOLDER}tls/{role}-key.pem"
        usrpwd = _get(conf, "transport/auth/usrpwd")
        assert usrpwd["user"] == role and usrpwd["password"].startswith("CHANGE-ME")

    example = (DEPLOY / "usrpwd.example.txt").read_text().split()
    assert [line.split(":", 1)[0] for line in example] == list(ROLES)
    assert all(line.split(":", 1)[1].startswith("CHANGE-ME") for line in example)
    for f in DEPLOY.iterdir():
        text = f.read_text()
        assert not re.search(r"-----BEGIN [A-Z ]*(PRIVATE KEY|CERTIFICATE)", text), (
            f"{f.name} holds key material"
        )


# -- authentication ---------------------------------------------------------------------------------------


@pytest.mark.zenoh
def test_a_wrong_or_missing_password_cannot_connect(site):
    site.open("engineering")  # the control: the right password connects
    site.refused("engineering", password="not-the-password")
    site.refused("engineering", password=site.passwords["hmi"])  # another role's password
    site.refused("engineering", user="intruder", password="whatever")


@pytest.mark.zenoh
def test_a_client_without_the_plants_certificate_cannot_connect(site):
    site.open("hmi")  # the control
    site.refused(
        "hmi", tls={"enable_mtls": False, "connect_certificate": None, "connect_private_key": None}
    )
    site.refused("hmi", tls={"connect_certificate": None, "connect_private_key": None})
    # a certificate with the right common name from a CA the router does not trust
    site.refused(
        "engineering",
        tls={
            "connect_certificate": str(site.rogue / "engineering.pem"),
            "connect_private_key": str(site.rogue / "engineering-key.pem"),
        },
    )


# -- what each role may do ------------------------------------------------------------------------------------


@pytest.mark.zenoh
def test_the_allowed_roles_do_their_jobs(site, daemon):
    eng = site.open("engineering")
    hmi = site.open("hmi")
    plant = site.open("plant-publisher")
    events = Collector(eng, wire.ALL_EVENTS)
    tokens = []
    live = eng.liveliness().declare_subscriber(
        wire.ALL_DAEMONS, lambda s: tokens.append(str(s.key_expr)), history=True
    )
    hmi_alarms = Collector(hmi, "loopwatch/loops/**/alarms")
    hmi_stats = Collector(hmi, "loopwatch/loops/**/stats")
    hmi_events = Collector(hmi, wire.ALL_EVENTS)
    hmi_health = Collector(hmi, "loopwatch/loops/**/health")
    everything = Results(eng, "loopwatch/**")  # engineering's widest subscription
    try:
        # engineering: sees the daemon's liveliness token and status, registers a loop over Zenoh
        wait_for(
            lambda: wire.daemon_key("sec1") in tokens,
            timeout=WAIT,
            what="the daemon's token at engineering",
        )
        wait_for(
            lambda: [
                str(r.ok.key_expr)
                for r in eng.liveliness().get(wire.ALL_DAEMONS, timeout=1.0)
                if r.ok
            ],
            timeout=WAIT,
            what="the daemon's token, by a liveliness query",
        )
        wait_for(
            lambda: ok_replies(eng, wire.daemon_key("sec1") + "/status"),
            timeout=WAIT,
            what="daemon status",
        )
        wait_for(lambda: loop_status(eng) is not None, timeout=WAIT, what="the status queryable")
        eng.put(wire.registry_key("area2/zreg"), entry_json("area2/zreg"))
        wait_for(
            lambda: events.messages(loop="area2/zreg", event="registered"),
            timeout=WAIT,
            what="the registered event",
        )
        assert "area2/zreg" in daemon.loops
        registry = {k for k, _ in ok_replies(eng, wire.ALL_REGISTRY)}
        assert registry == {wire.registry_key(LOOP), wire.registry_key("area2/zreg")}
        wait_for(
            lambda: hmi_events.messages(loop="area2/zreg", event="registered"),
            timeout=WAIT,
            what="the registered event at the HMI",
        )

        # the plant publisher, with a declared BLOCK publisher as clients/plant.py has
        pub = plant.declare_publisher(SAMPLES, congestion_control=zenoh.CongestionControl.BLOCK)
        wait_for(
            lambda: pub.matching_status.matching,
            timeout=WAIT,
            what="the daemon's subscriber, seen by the plant",
        )
        trace = plant_trace()
        for k in range(0, len(trace), 100):
            pub.put(batch(trace, k, k + 100))
        wait_for(
            lambda: samples_counted(eng) == len(trace), timeout=WAIT, what="every sample counted"
        )
        wait_for(
            lambda: (
                sum(len(m["t"]) for m in everything.messages(loop=LOOP) if "residual" in m)
                == len(trace)
            ),
            timeout=WAIT,
            what="every stats at engineering's loopwatch/** subscriber",
        )

        # the HMI: stats and the alarm of the fault, and the status ("bad actors") query
        wait_for(
            lambda: hmi_alarms.messages(loop=LOOP, kind="raised"),
            timeout=WAIT,
            what="the alarm at the HMI",
        )
        wait_for(
            lambda: sum(len(m["t"]) for m in hmi_stats.messages(loop=LOOP)) == len(trace),
            timeout=WAIT,
            what="every stats at the HMI",
        )
        statuses = {
            msgpack.unpackb(p)["loop"]: msgpack.unpackb(p)
            for _, p in ok_replies(hmi, wire.ALL_STATUS)
        }
        assert set(statuses) == {LOOP, "area2/zreg"}
        assert (
            statuses[LOOP]["counters"]["samples"] == len(trace)
            and statuses[LOOP]["alarms"]["variance"]
        )

        # engineering commands: acknowledge, then retrain
        for command in ("ack", "retrain"):
            replies = ok_replies(eng, wire.command_key(LOOP, command))
            assert [msgpack.unpackb(p)["result"] for _, p in replies] == ["ok"], command
        wait_for(
            lambda: events.messages(loop=LOOP, event="retraining"),
            timeout=WAIT,
            what="the retraining event",
        )
        pub.undeclare()

        # the plant publisher's liveliness token: when it goes, the daemon reports the loop stale
        # (the router handles the token's declaration and undeclaration in order, so the daemon
        # hears both; it is undeclared once a second daemon-identity session has seen it)
        seen: list[str] = []
        probe = site.open("daemon")
        watching = probe.liveliness().declare_subscriber(
            TOKEN, lambda s: seen.append(str(s.kind)), history=True
        )
        token = plant.liveliness().declare_token(TOKEN)
        wait_for(
            lambda: any(k.endswith("PUT") for k in seen),
            timeout=WAIT,
            what="the plant's token at the router",
        )
        token.undeclare()
        watching.undeclare()
        wait_for(
            lambda: hmi_health.messages(loop=LOOP, event="stale"),
            timeout=WAIT,
            what="stale at the HMI",
        )
        assert "liveliness" in hmi_health.messages(loop=LOOP, event="stale")[0]["detail"]
    finally:
        for c in (events, hmi_alarms, hmi_stats, hmi_events, hmi_health, everything):
            c.close()
        live.undeclare()


@pytest.mark.zenoh
def test_an_hmi_cannot_inject_samples_register_publish_or_command(site, daemon):
    eng = site.open("engineering")
    hmi = site.open("hmi")
    plant = site.open("plant-publisher")
    probe = site.open("daemon")  # a second session with the daemon's identity, for the controls
    events = Collector(eng, wire.ALL_EVENTS)
    alarms = Collector(eng, wire.ALL_ALARMS)
    trace = plant_trace(n=400)
    try:
        wait_for(lambda: samples_counted(eng) == 0, timeout=WAIT, what="the daemon's status")
        pub = plant.declare_publisher(SAMPLES, congestion_control=zenoh.CongestionControl.BLOCK)
        wait_for(
            lambda: pub.matching_status.matching,
            timeout=WAIT,
            what="the daemon's subscriber, seen by the plant",
        )

        # samples: the plant's arrive; the HMI's, sent between two of the plant's, do not
        pub.put(batch(trace, 0, 100))
        wait_for(lambda: samples_counted(eng) == 100, timeout=WAIT, what="the plant's first batch")
        hmi.put(SAMPLES, batch(trace, 100, 200))
        pub.put(batch(trace, 200, 300))
        wait_for(lambda: samples_counted(eng) >= 200, timeout=WAIT, what="the plant's second batch")
        holds(
            lambda: samples_counted(eng) == 200,
            NEVER,
            "200 samples (the HMI's never reach the daemon)",
        )
        assert not loop_status(eng)["counters"]["rejected"]
        pub.undeclare()

        # registry: engineering's registration takes effect, the HMI's does not, nor its delete
        hmi.put(wire.registry_key("area9/hmi"), entry_json("area9/hmi"))
        eng.put(wire.registry_key("area9/eng"), entry_json("area9/eng"))
        wait_for(
            lambda: events.messages(loop="area9/eng", event="registered"),
            timeout=WAIT,
            what="engineering's",
        )
        hmi.delete(wire.registry_key("area9/eng"))
        eng.put(wire.registry_key("area9/eng2"), entry_json("area9/eng2"))
        wait_for(
            lambda: events.messages(loop="area9/eng2", event="registered"),
            timeout=WAIT,
            what="the second",
        )
        holds(
            lambda: (
                not (events.messages(loop="area9/hmi") or events.messages(event="unregistered"))
            ),
            NEVER,
            "no effect of the HMI's registry put or delete",
        )
        assert "area9/hmi" not in daemon.loops and "area9/eng" in daemon.loops
        assert wire.registry_key("area9/hmi") not in [
            k for k, _ in ok_replies(eng, wire.ALL_REGISTRY)
        ]

        # results: nobody but the daemon publishes on loopwatch/loops/**
        forged = {
            "loop": LOOP,
            "event_id": f"{LOOP}#999",
            "kind": "raised",
            "test": "variance",
            "t": 1.0,
            "statistic": 1e9,
            "lower": 0.0,
            "upper": 1.0,
            "daemon": "forged",
        }
        hmi.put(wire.alarms_key(LOOP), wire.encode(forged))
        hmi.put(
            wire.events_key(LOOP),
            wire.encode({"loop": LOOP, "daemon": "forged", "event": "trained"}),
        )
        probe.put(wire.alarms_key(LOOP), wire.encode({**forged, "daemon": "probe"}))
        wait_for(
            lambda: alarms.messages(daemon="probe"),
            timeout=WAIT,
            what="the daemon identity's alarm",
        )
        holds(
            lambda: not (alarms.messages(daemon="forged") or events.messages(daemon="forged")),
            NEVER,
            "no forged alarm or event of the HMI's",
        )

        # queries: the HMI may query status only; not the commands, the registry, the daemons
        assert [
            msgpack.unpackb(p)["result"]
            for _, p in ok_replies(eng, wire.command_key(LOOP, "shelve"))
        ] == ["ok"]
        wait_for(
            lambda: events.messages(loop=LOOP, event="shelved"),
            timeout=WAIT,
            what="engineering's shelve",
        )
        assert ok_replies(eng, wire.ALL_REGISTRY) and ok_replies(
            eng, wire.daemon_key("sec1") + "/status"
        )
        assert loop_status(hmi) is not None
        for selector in (
            wire.command_key(LOOP, "retrain"),
            wire.command_key(LOOP, "unshelve"),
            wire.ALL_COMMANDS,
            wire.ALL_REGISTRY,
            wire.daemon_key("sec1") + "/status",
            "loopwatch/**",
        ):
            assert not list(hmi.get(selector, timeout=NEVER)), (
                f"the HMI got a reply (or an error) on {selector}"
            )
        holds(
            lambda: (
                not (
                    events.messages(loop=LOOP, event="retraining")
                    or events.messages(event="unshelved")
                )
            ),
            NEVER,
            "no effect of the HMI's commands",
        )
        assert loop_status(eng)["counters"]["training_collected"] == 200, (
            "the loop was not retrained"
        )
    finally:
        events.close()
        alarms.close()


@pytest.mark.zenoh
def test_a_plant_publisher_cannot_register_or_publish_results(site, daemon):
    eng = site.open("engineering")
    plant = site.open("plant-publisher")
    probe = site.open("daemon")
    events = Collector(eng, wire.ALL_EVENTS)
    results = Results(eng, "loopwatch/**")  # alone, and as wide as engineering may
    try:
        wait_for(lambda: loop_status(eng) is not None, timeout=WAIT, what="the daemon's status")
        # the control for results: the daemon's own stats of the plant's samples arrive
        pub = plant.declare_publisher(SAMPLES, congestion_control=zenoh.CongestionControl.BLOCK)
        wait_for(
            lambda: pub.matching_status.matching,
            timeout=WAIT,
            what="the daemon's subscriber, seen by the plant",
        )
        pub.put(batch(plant_trace(n=100), 0, 100))
        wait_for(
            lambda: results.messages(loop=LOOP, daemon="sec1", state="training"),
            timeout=WAIT,
            what="the daemon's stats at engineering",
        )
        pub.undeclare()

        plant.put(wire.registry_key("area9/plant"), entry_json("area9/plant"))
        plant.put(
            wire.alarms_key(LOOP), wire.encode({"loop": LOOP, "kind": "raised", "daemon": "forged"})
        )
        plant.put(
            wire.stats_key(LOOP),
            wire.encode({"loop": LOOP, "state": "monitoring", "daemon": "forged"}),
        )
        eng.put(wire.registry_key("area9/eng"), entry_json("area9/eng"))
        probe.put(
            wire.alarms_key(LOOP), wire.encode({"loop": LOOP, "kind": "raised", "daemon": "probe"})
        )
        wait_for(
            lambda: events.messages(loop="area9/eng", event="registered"),
            timeout=WAIT,
            what="engineering's",
        )
        wait_for(
            lambda: results.messages(daemon="probe"),
            timeout=WAIT,
            what="the daemon identity's alarm",
        )
        holds(
            lambda: not (events.messages(loop="area9/plant") or results.messages(daemon="forged")),
            NEVER,
            "no registration nor forged result of the plant publisher's",
        )
        assert "area9/plant" not in daemon.loops
        # and it reads nothing of loopwatch's
        for selector in (wire.ALL_STATUS, wire.ALL_REGISTRY, wire.command_key(LOOP, "retrain")):
            assert not list(plant.get(selector, timeout=NEVER)), selector
    finally:
        events.close()
        results.close()


@pytest.mark.zenoh
def test_a_role_needs_its_own_certificate_and_its_own_password(site, daemon):
    """The HMI's certificate with engineering's user and password connects (both are valid) but
    matches no subject, so it may do nothing."""
    eng = site.open("engineering")
    mixed = site.open(
        "engineering",
        tls={
            "connect_certificate": str(site.etc / "tls" / "hmi.pem"),
            "connect_private_key": str(site.etc / "tls" / "hmi-key.pem"),
        },
    )
    events = Collector(eng, wire.ALL_EVENTS)
    mixed_events = Collector(mixed, wire.ALL_EVENTS)
    try:
        wait_for(lambda: loop_status(eng) is not None, timeout=WAIT, what="the daemon's status")
        mixed.put(wire.registry_key("area9/mixed"), entry_json("area9/mixed"))
        eng.put(wire.registry_key("area9/eng"), entry_json("area9/eng"))
        wait_for(
            lambda: events.messages(loop="area9/eng", event="registered"),
            timeout=WAIT,
            what="engineering's",
        )
        holds(
            lambda: not (events.messages(loop="area9/mixed") or mixed_events.messages()),
            NEVER,
            "no registration nor event for the mixed identity",
        )
        assert "area9/mixed" not in daemon.loops
        assert not list(mixed.get(wire.ALL_STATUS, timeout=NEVER))
    finally:
        events.close()
        mixed_events.close()


@pytest.mark.zenoh
def test_the_daemon_may_embed_the_router_itself(pki, tmp_path):
    """``loopwatch serve --zenoh-config router.json5``: one process fewer; the daemon's own
    entities are local to the router and the access control applies to every client."""
    site = Site(pki, tmp_path, DEPLOY)
    (tmp_path / "registry.yaml").write_text(REGISTRY)
    d = Daemon(
        site.config("router"),
        registry=tmp_path / "registry.yaml",
        state_dir=tmp_path / "state",
        daemon_id="embedded",
    )
    d.start()
    try:
        hmi = site.open("hmi")
        plant = site.open("plant-publisher")
        stats = Collector(hmi, "loopwatch/loops/**/stats")
        try:
            pub = plant.declare_publisher(SAMPLES, congestion_control=zenoh.CongestionControl.BLOCK)
            wait_for(
                lambda: pub.matching_status.matching, timeout=WAIT, what="the daemon's subscriber"
            )
            trace = plant_trace(n=300)
            pub.put(batch(trace, 0, 100))
            wait_for(
                lambda: stats.messages(loop=LOOP, daemon="embedded"),
                timeout=WAIT,
                what="stats at the HMI",
            )
            hmi.put(SAMPLES, batch(trace, 100, 200))
            pub.put(batch(trace, 200, 300))
            wait_for(
                lambda: samples_counted(hmi) >= 200, timeout=WAIT, what="the plant's second batch"
            )
            holds(
                lambda: samples_counted(hmi) == 200,
                NEVER,
                "200 samples (the HMI's never reach the embedded daemon)",
            )
            pub.undeclare()
        finally:
            stats.close()
    finally:
        site.close()
        d.stop()


# -- the command line ---------------------------------------------------------------------------------


@pytest.mark.zenoh
@pytest.mark.slow
def test_loopwatch_serve_runs_from_the_daemon_file(site, tmp_path):
    """The documented command, as a process of its own (with ``--mode client``: see below)."""
    (tmp_path / "registry.yaml").write_text(REGISTRY)
    env = {k: v for k, v in os.environ.items() if not k.startswith("LOOPWATCH_")}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "loopwatch.commands.cli",
            "serve",
            "--zenoh-config",
            str(site.file("daemon")),
            "--mode",
            "client",
            "--registry",
            str(tmp_path / "registry.yaml"),
            "--state-dir",
            str(tmp_path / "state"),
            "--daemon-id",
            "cli1",
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        eng = site.open("engineering")
        wait_for(
            lambda: (
                proc.poll() is not None
                or ok_replies(eng, wire.daemon_key("cli1") + "/status", timeout=1.0)
            ),
            timeout=30,
            interval=0.2,
            what="loopwatch serve's daemon status",
        )
        assert proc.poll() is None, proc.stderr.read()
        # the daemon answers its own status before it has settled and taken its loops
        assert (
            wait_for(lambda: loop_status(eng), timeout=WAIT, what="the loop's status")["daemon"]
            == "cli1"
        )
    finally:
        if proc.poll() is None:
            proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
        proc.stderr.close()
    assert proc.returncode == 0


def test_loopwatch_serve_takes_the_mode_of_the_daemon_file(monkeypatch):
    for name in [k for k in os.environ if k.startswith("LOOPWATCH_")]:
        monkeypatch.delenv(name)
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--zenoh-config", str(DEPLOY / "daemon.json5")])
    assert json.loads(daemon_config(args).get_json("mode")) == "client"
