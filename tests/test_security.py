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
import contextlib
import json
import os
import re
import secrets
import shutil
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest
import zenoh
from conftest import Collector, free_port, wait_for

from loopwatch import wire
from loopwatch.commands.serve import add_arguments, daemon_config
from loopwatch.daemon import Daemon
from loopwatch.sim import plants

DEPLOY = Path(__file__).resolve().parent.parent / "deploy" / "security"
ROLES = ("daemon", "plant-publisher", "engineering", "hmi")
PLACEHOLDER = "/etc/loopwatch/"

LOOP = "area1/fic101"
SAMPLES = f"plant/{LOOP}/samples"
TOKEN = f"plant/{LOOP}/alive"   # the publisher's liveliness token (quality.liveliness)
TRAIN, WINDOW = 1000, 100
REGISTRY = f"""loops:
  - id: {LOOP}
    samples: {SAMPLES}
    model: {{a: [-0.8930], b: [0.1067], nk: 1}}
    undermodelling: {{lags: 20}}
    training: {{samples: {TRAIN}}}
    test: {{window: {WINDOW}, level: 0.001}}
    quality: {{liveliness: {TOKEN}}}
"""
NEVER = 0.5  # seconds a negative check waits, after its positive control


def entry_json(loop: str) -> str:
    return json.dumps({"samples": f"plant/{loop}/samples", "model": {"a": [-0.8930], "b": [0.1067], "nk": 1},
                       "undermodelling": {"lags": 20}, "training": {"samples": TRAIN},
                       "test": {"window": WINDOW, "level": 0.001}})


class Results(Collector):
    """A collector for wide subscriptions, which also see registry entries (JSON text, not msgpack)."""

    def _on(self, sample: zenoh.Sample) -> None:
        if not str(sample.key_expr).startswith(wire.PREFIX + "/registry/"):
            super()._on(sample)


def stays_false(condition, what: str, seconds: float = NEVER) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        assert not condition(), what
        time.sleep(0.02)
    assert not condition(), what


# -- certificates -------------------------------------------------------------------------------

def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


def _make_ca(d: Path, name: str) -> None:
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-days", "2", "-subj", f"/CN={name}", "-keyout", "ca-key.pem", "-out", "ca.pem",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign",
             cwd=d)


def _make_leaf(d: Path, file: str, cn: str, extensions: str) -> None:
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-subj", f"/CN={cn}",
             "-keyout", f"{file}-key.pem", "-out", f"{file}.csr", cwd=d)
    (d / f"{file}.ext").write_text(extensions)
    _openssl("x509", "-req", "-in", f"{file}.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem", "-CAcreateserial",
             "-days", "2", "-out", f"{file}.pem", "-extfile", f"{file}.ext", cwd=d)


SERVER_EXT = ("basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth\n"
              "subjectAltName=DNS:localhost,IP:127.0.0.1\n")
CLIENT_EXT = "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=clientAuth\n"


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """``etc``: what /etc/loopwatch holds on a real host; ``rogue``: a CA the router does not trust."""
    if shutil.which("openssl") is None:
        pytest.fail("the security tests need the openssl command (apt-get install -y openssl)")
    root = tmp_path_factory.mktemp("pki")
    etc, rogue = root / "etc", root / "rogue"
    (etc / "tls").mkdir(parents=True)
    rogue.mkdir()
    tls = etc / "tls"
    _make_ca(tls, "loopwatch test CA")
    _make_leaf(tls, "router", "localhost", SERVER_EXT)
    for role in ROLES:
        _make_leaf(tls, role, role, CLIENT_EXT)
    _make_ca(rogue, "someone else's CA")
    _make_leaf(rogue, "engineering", "engineering", CLIENT_EXT)   # the right name, the wrong issuer
    passwords = {role: secrets.token_urlsafe(16) for role in ROLES}
    (etc / "usrpwd.txt").write_text("".join(f"{role}:{pw}\n" for role, pw in passwords.items()))
    return {"etc": etc, "rogue": rogue, "passwords": passwords}


# -- the site: a router, clients of it --------------------------------------------------------------

class Site:
    def __init__(self, pki: dict, workdir: Path):
        self.etc: Path = pki["etc"]
        self.rogue: Path = pki["rogue"]
        self.passwords: dict[str, str] = pki["passwords"]
        self.workdir = workdir
        self.port = free_port()
        self.sessions: list[zenoh.Session] = []

    def config(self, name: str, *, password: str | None = None, user: str | None = None,
               tls: dict | None = None, timeout_ms: int | None = None) -> zenoh.Config:
        """A committed file with its placeholder paths pointed at ``etc``, loaded by zenoh."""
        text = (DEPLOY / f"{name}.json5").read_text()
        assert PLACEHOLDER in text
        path = self.workdir / f"{name}.json5"
        path.write_text(text.replace(PLACEHOLDER, f"{self.etc}/"))
        conf = zenoh.Config.from_file(str(path))
        endpoint = json.dumps([f"tls/localhost:{self.port}"])
        if name == "router":
            conf.insert_json5("listen/endpoints", endpoint)   # loopback only, not [::]
            return conf
        conf.insert_json5("connect/endpoints", endpoint)
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password or self.passwords[name]))
        if user is not None:
            conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        for key, value in (tls or {}).items():
            conf.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
        if timeout_ms is not None:
            conf.insert_json5("connect/timeout_ms", json.dumps(timeout_ms))
        return conf

    def file(self, role: str) -> Path:
        """The committed file as it would be installed: real paths, port and password."""
        text = (DEPLOY / f"{role}.json5").read_text().replace(PLACEHOLDER, f"{self.etc}/")
        text = text.replace(":7447\"", f":{self.port}\"")
        placeholder = f'"CHANGE-ME-{role}-password"'
        assert placeholder in text
        path = self.workdir / f"installed-{role}.json5"
        path.write_text(text.replace(placeholder, json.dumps(self.passwords[role])))
        return path

    def open(self, role: str, **kw) -> zenoh.Session:
        s = zenoh.open(self.config(role, **kw))
        self.sessions.append(s)
        return s

    def refused(self, role: str, **kw) -> str:
        """Opening must fail; returns zenoh's reason."""
        with pytest.raises(zenoh.ZError) as exc:
            self.open(role, timeout_ms=300, **kw)
        return str(exc.value)

    def close(self) -> None:
        for s in reversed(self.sessions):
            with contextlib.suppress(Exception):
                s.close()
        self.sessions.clear()


@pytest.fixture
def site(pki, tmp_path):
    s = Site(pki, tmp_path)
    router = zenoh.open(s.config("router"))
    try:
        yield s
    finally:
        s.close()
        router.close()


@pytest.fixture
def daemon(site, tmp_path):
    registry = tmp_path / "registry.yaml"
    registry.write_text(REGISTRY)
    d = Daemon(site.config("daemon"), registry=registry, state_dir=tmp_path / "state", daemon_id="sec1",
               watch_interval=0.1)
    d.start()
    try:
        yield d
    finally:
        d.stop()


# -- helpers over zenoh -------------------------------------------------------------------------------

def ok_replies(session, selector: str, timeout: float = 2.0) -> list[tuple[str, bytes]]:
    return [(str(r.ok.key_expr), r.ok.payload.to_bytes()) for r in session.get(selector, timeout=timeout)
            if r.ok is not None]


def loop_status(session, loop: str = LOOP) -> dict | None:
    found = ok_replies(session, wire.status_key(loop))
    return msgpack.unpackb(found[0][1]) if found else None


def samples_counted(session, loop: str = LOOP) -> int | None:
    st = loop_status(session, loop)
    return None if st is None else st["counters"]["samples"]


def batch(trace, start: int, stop: int) -> bytes:
    return wire.encode({"t": trace.t[start:stop].tolist(), "u": trace.u[start:stop].tolist(),
                        "y": trace.y[start:stop].tolist()})


def fault_trace(n: int = 2000, at: int = 1300):
    loop = plants.dc_motor(seed=2)
    loop.schedule(plants.Fault("poles", at=at))
    return loop.run(n)


# -- the files ------------------------------------------------------------------------------------------

def _get(conf: zenoh.Config, key: str):
    return json.loads(conf.get_json(key))


def test_every_config_file_parses_with_zenohs_own_parser_and_holds_no_secret():
    files = sorted(DEPLOY.glob("*.json5"))
    assert {f.stem for f in files} == {"router", *ROLES}
    confs = {f.stem: zenoh.Config.from_file(str(f)) for f in files}   # raises on any unknown key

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
    assert {s["id"]: (s["cert_common_names"], s["usernames"]) for s in acl["subjects"]} == \
        {role: ([role], [role]) for role in ROLES}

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
        assert not re.search(r"-----BEGIN [A-Z ]*(PRIVATE KEY|CERTIFICATE)", text), f"{f.name} holds key material"


# -- authentication ---------------------------------------------------------------------------------------

def test_a_wrong_or_missing_password_cannot_connect(site):
    site.open("engineering")                                  # the control: the right password connects
    site.refused("engineering", password="not-the-password")
    site.refused("engineering", password=site.passwords["hmi"])   # another role's password
    site.refused("engineering", user="intruder", password="whatever")


def test_a_client_without_the_plants_certificate_cannot_connect(site):
    site.open("hmi")                                          # the control
    site.refused("hmi", tls={"enable_mtls": False, "connect_certificate": None, "connect_private_key": None})
    site.refused("hmi", tls={"connect_certificate": None, "connect_private_key": None})
    # a certificate with the right common name from a CA the router does not trust
    site.refused("engineering", tls={"connect_certificate": str(site.rogue / "engineering.pem"),
                                     "connect_private_key": str(site.rogue / "engineering-key.pem")})


# -- what each role may do ------------------------------------------------------------------------------------

def test_the_allowed_roles_do_their_jobs(site, daemon):
    eng = site.open("engineering")
    hmi = site.open("hmi")
    plant = site.open("plant-publisher")
    events = Collector(eng, wire.ALL_EVENTS)
    tokens = []
    live = eng.liveliness().declare_subscriber(wire.ALL_DAEMONS, lambda s: tokens.append(str(s.key_expr)),
                                               history=True)
    hmi_alarms = Collector(hmi, "loopwatch/loops/**/alarms")
    hmi_stats = Collector(hmi, "loopwatch/loops/**/stats")
    hmi_events = Collector(hmi, wire.ALL_EVENTS)
    hmi_health = Collector(hmi, "loopwatch/loops/**/health")
    everything = Results(eng, "loopwatch/**")   # engineering's widest subscription
    try:
        # engineering: sees the daemon's liveliness token and status, registers a loop over Zenoh
        wait_for(lambda: wire.daemon_key("sec1") in tokens, timeout=5, what="the daemon's token at engineering")
        wait_for(lambda: [str(r.ok.key_expr) for r in eng.liveliness().get(wire.ALL_DAEMONS, timeout=1.0) if r.ok],
                 timeout=5, what="the daemon's token, by a liveliness query")
        wait_for(lambda: ok_replies(eng, wire.daemon_key("sec1") + "/status"), timeout=5, what="daemon status")
        wait_for(lambda: loop_status(eng) is not None, timeout=5, what="the status queryable")
        eng.put(wire.registry_key("area2/zreg"), entry_json("area2/zreg"))
        wait_for(lambda: events.messages(loop="area2/zreg", event="registered"), timeout=5,
                 what="the registered event")
        assert "area2/zreg" in daemon.loops
        registry = {k for k, _ in ok_replies(eng, wire.ALL_REGISTRY)}
        assert registry == {wire.registry_key(LOOP), wire.registry_key("area2/zreg")}
        wait_for(lambda: hmi_events.messages(loop="area2/zreg", event="registered"), timeout=5,
                 what="the registered event at the HMI")

        # the plant publisher, with a declared BLOCK publisher as clients/plant.py has
        pub = plant.declare_publisher(SAMPLES, congestion_control=zenoh.CongestionControl.BLOCK)
        wait_for(lambda: pub.matching_status.matching, timeout=5, what="the daemon's subscriber, seen by the plant")
        trace = fault_trace()
        for k in range(0, len(trace), 100):
            pub.put(batch(trace, k, k + 100))
        wait_for(lambda: samples_counted(eng) == len(trace), timeout=10, what="every sample counted")
        wait_for(lambda: sum(len(m["t"]) for m in everything.messages(loop=LOOP) if "residual" in m) == len(trace),
                 timeout=10, what="every stats at engineering's loopwatch/** subscriber")

        # the HMI: stats and the alarm of the fault, and the status ("bad actors") query
        wait_for(lambda: hmi_alarms.messages(loop=LOOP, kind="raised"), timeout=10, what="the alarm at the HMI")
        wait_for(lambda: sum(len(m["t"]) for m in hmi_stats.messages(loop=LOOP)) == len(trace), timeout=10,
                 what="every stats at the HMI")
        statuses = {msgpack.unpackb(p)["loop"]: msgpack.unpackb(p) for _, p in ok_replies(hmi, wire.ALL_STATUS)}
        assert set(statuses) == {LOOP, "area2/zreg"}
        assert statuses[LOOP]["counters"]["samples"] == len(trace) and statuses[LOOP]["alarms"]["variance"]

        # engineering commands: acknowledge, then retrain
        for command in ("ack", "retrain"):
            replies = ok_replies(eng, wire.command_key(LOOP, command))
            assert [msgpack.unpackb(p)["result"] for _, p in replies] == ["ok"], command
        wait_for(lambda: events.messages(loop=LOOP, event="retraining"), timeout=5, what="the retraining event")
        pub.undeclare()

        # the plant publisher's liveliness token: when it goes, the daemon reports the loop stale
        # (the router handles the token's declaration and undeclaration in order, so the daemon
        # hears both; the pause only makes it a token that lived)
        token = plant.liveliness().declare_token(TOKEN)
        time.sleep(0.2)
        token.undeclare()
        wait_for(lambda: hmi_health.messages(loop=LOOP, event="stale"), timeout=5, what="stale at the HMI")
        assert "liveliness" in hmi_health.messages(loop=LOOP, event="stale")[0]["detail"]
    finally:
        for c in (events, hmi_alarms, hmi_stats, hmi_events, hmi_health, everything):
            c.close()
        live.undeclare()


def test_an_hmi_cannot_inject_samples_register_publish_or_command(site, daemon):
    eng = site.open("engineering")
    hmi = site.open("hmi")
    plant = site.open("plant-publisher")
    probe = site.open("daemon")   # a second session with the daemon's identity, for the controls
    events = Collector(eng, wire.ALL_EVENTS)
    alarms = Collector(eng, wire.ALL_ALARMS)
    trace = fault_trace(n=400)
    try:
        wait_for(lambda: samples_counted(eng) == 0, timeout=5, what="the daemon's status")
        pub = plant.declare_publisher(SAMPLES, congestion_control=zenoh.CongestionControl.BLOCK)
        wait_for(lambda: pub.matching_status.matching, timeout=5, what="the daemon's subscriber, seen by the plant")

        # samples: the plant's arrive; the HMI's, sent between two of the plant's, do not
        pub.put(batch(trace, 0, 100))
        wait_for(lambda: samples_counted(eng) == 100, timeout=5, what="the plant's first batch")
        hmi.put(SAMPLES, batch(trace, 100, 200))
        pub.put(batch(trace, 200, 300))
        wait_for(lambda: samples_counted(eng) >= 200, timeout=5, what="the plant's second batch")
        stays_false(lambda: samples_counted(eng) != 200, "the HMI's samples reached the daemon")
        assert not loop_status(eng)["counters"]["rejected"]
        pub.undeclare()

        # registry: engineering's registration takes effect, the HMI's does not, nor its delete
        hmi.put(wire.registry_key("area9/hmi"), entry_json("area9/hmi"))
        eng.put(wire.registry_key("area9/eng"), entry_json("area9/eng"))
        wait_for(lambda: events.messages(loop="area9/eng", event="registered"), timeout=5, what="engineering's")
        hmi.delete(wire.registry_key("area9/eng"))
        eng.put(wire.registry_key("area9/eng2"), entry_json("area9/eng2"))
        wait_for(lambda: events.messages(loop="area9/eng2", event="registered"), timeout=5, what="the second")
        stays_false(lambda: events.messages(loop="area9/hmi") or events.messages(event="unregistered"),
                    "the HMI's registry put or delete had an effect")
        assert "area9/hmi" not in daemon.loops and "area9/eng" in daemon.loops
        assert wire.registry_key("area9/hmi") not in [k for k, _ in ok_replies(eng, wire.ALL_REGISTRY)]

        # results: nobody but the daemon publishes on loopwatch/loops/**
        forged = {"loop": LOOP, "event_id": f"{LOOP}#999", "kind": "raised", "test": "variance", "t": 1.0,
                  "statistic": 1e9, "lower": 0.0, "upper": 1.0, "daemon": "forged"}
        hmi.put(wire.alarms_key(LOOP), wire.encode(forged))
        hmi.put(wire.events_key(LOOP), wire.encode({"loop": LOOP, "daemon": "forged", "event": "trained"}))
        probe.put(wire.alarms_key(LOOP), wire.encode({**forged, "daemon": "probe"}))
        wait_for(lambda: alarms.messages(daemon="probe"), timeout=5, what="the daemon identity's alarm")
        stays_false(lambda: alarms.messages(daemon="forged") or events.messages(daemon="forged"),
                    "the HMI's forged alarm or event arrived")

        # queries: the HMI may query status only; not the commands, the registry, the daemons
        assert [msgpack.unpackb(p)["result"] for _, p in ok_replies(eng, wire.command_key(LOOP, "shelve"))] == ["ok"]
        wait_for(lambda: events.messages(loop=LOOP, event="shelved"), timeout=5, what="engineering's shelve")
        assert ok_replies(eng, wire.ALL_REGISTRY) and ok_replies(eng, wire.daemon_key("sec1") + "/status")
        assert loop_status(hmi) is not None
        for selector in (wire.command_key(LOOP, "retrain"), wire.command_key(LOOP, "unshelve"), wire.ALL_COMMANDS,
                         wire.ALL_REGISTRY, wire.daemon_key("sec1") + "/status", "loopwatch/**"):
            assert not list(hmi.get(selector, timeout=NEVER)), f"the HMI got a reply (or an error) on {selector}"
        stays_false(lambda: events.messages(loop=LOOP, event="retraining") or events.messages(event="unshelved"),
                    "the HMI's command reached the daemon")
        assert loop_status(eng)["counters"]["training_collected"] == 200, "the loop was not retrained"
    finally:
        events.close()
        alarms.close()


def test_a_plant_publisher_cannot_register_or_publish_results(site, daemon):
    eng = site.open("engineering")
    plant = site.open("plant-publisher")
    probe = site.open("daemon")
    events = Collector(eng, wire.ALL_EVENTS)
    results = Results(eng, "loopwatch/**")   # alone, and as wide as engineering may
    try:
        wait_for(lambda: loop_status(eng) is not None, timeout=5, what="the daemon's status")
        # the control for results: the daemon's own stats of the plant's samples arrive
        pub = plant.declare_publisher(SAMPLES, congestion_control=zenoh.CongestionControl.BLOCK)
        wait_for(lambda: pub.matching_status.matching, timeout=5, what="the daemon's subscriber, seen by the plant")
        pub.put(batch(fault_trace(n=100), 0, 100))
        wait_for(lambda: results.messages(loop=LOOP, daemon="sec1", state="training"), timeout=5,
                 what="the daemon's stats at engineering")
        pub.undeclare()

        plant.put(wire.registry_key("area9/plant"), entry_json("area9/plant"))
        plant.put(wire.alarms_key(LOOP), wire.encode({"loop": LOOP, "kind": "raised", "daemon": "forged"}))
        plant.put(wire.stats_key(LOOP), wire.encode({"loop": LOOP, "state": "monitoring", "daemon": "forged"}))
        eng.put(wire.registry_key("area9/eng"), entry_json("area9/eng"))
        probe.put(wire.alarms_key(LOOP), wire.encode({"loop": LOOP, "kind": "raised", "daemon": "probe"}))
        wait_for(lambda: events.messages(loop="area9/eng", event="registered"), timeout=5, what="engineering's")
        wait_for(lambda: results.messages(daemon="probe"), timeout=5, what="the daemon identity's alarm")
        stays_false(lambda: events.messages(loop="area9/plant") or results.messages(daemon="forged"),
                    "the plant publisher's registration or forged results arrived")
        assert "area9/plant" not in daemon.loops
        # and it reads nothing of loopwatch's
        for selector in (wire.ALL_STATUS, wire.ALL_REGISTRY, wire.command_key(LOOP, "retrain")):
            assert not list(plant.get(selector, timeout=NEVER)), selector
    finally:
        events.close()
        results.close()


def test_a_role_needs_its_own_certificate_and_its_own_password(site, daemon):
    """The HMI's certificate with engineering's user and password connects (both are valid) but
    matches no subject, so it may do nothing."""
    eng = site.open("engineering")
    mixed = site.open("engineering", tls={"connect_certificate": str(site.etc / "tls" / "hmi.pem"),
                                          "connect_private_key": str(site.etc / "tls" / "hmi-key.pem")})
    events = Collector(eng, wire.ALL_EVENTS)
    mixed_events = Collector(mixed, wire.ALL_EVENTS)
    try:
        wait_for(lambda: loop_status(eng) is not None, timeout=5, what="the daemon's status")
        mixed.put(wire.registry_key("area9/mixed"), entry_json("area9/mixed"))
        eng.put(wire.registry_key("area9/eng"), entry_json("area9/eng"))
        wait_for(lambda: events.messages(loop="area9/eng", event="registered"), timeout=5, what="engineering's")
        stays_false(lambda: events.messages(loop="area9/mixed") or mixed_events.messages(),
                    "the mixed identity registered or received events")
        assert "area9/mixed" not in daemon.loops
        assert not list(mixed.get(wire.ALL_STATUS, timeout=NEVER))
    finally:
        events.close()
        mixed_events.close()



def test_the_daemon_may_embed_the_router_itself(pki, tmp_path):
    """``loopwatch serve --zenoh-config router.json5``: one process fewer; the daemon's own
    entities are local to the router and the access control applies to every client."""
    site = Site(pki, tmp_path)
    (tmp_path / "registry.yaml").write_text(REGISTRY)
    d = Daemon(site.config("router"), registry=tmp_path / "registry.yaml", state_dir=tmp_path / "state",
               daemon_id="embedded")
    d.start()
    try:
        hmi = site.open("hmi")
        plant = site.open("plant-publisher")
        stats = Collector(hmi, "loopwatch/loops/**/stats")
        try:
            pub = plant.declare_publisher(SAMPLES, congestion_control=zenoh.CongestionControl.BLOCK)
            wait_for(lambda: pub.matching_status.matching, timeout=5, what="the daemon's subscriber")
            trace = fault_trace(n=300)
            pub.put(batch(trace, 0, 100))
            wait_for(lambda: stats.messages(loop=LOOP, daemon="embedded"), timeout=5, what="stats at the HMI")
            hmi.put(SAMPLES, batch(trace, 100, 200))
            pub.put(batch(trace, 200, 300))
            wait_for(lambda: samples_counted(hmi) >= 200, timeout=5, what="the plant's second batch")
            stays_false(lambda: samples_counted(hmi) != 200, "the HMI's samples reached the embedded daemon")
            pub.undeclare()
        finally:
            stats.close()
    finally:
        site.close()
        d.stop()

# -- the command line ---------------------------------------------------------------------------------

def test_loopwatch_serve_runs_from_the_daemon_file(site, tmp_path):
    """The documented command, as a process of its own (with ``--mode client``: see below)."""
    (tmp_path / "registry.yaml").write_text(REGISTRY)
    env = {k: v for k, v in os.environ.items() if not k.startswith("LOOPWATCH_")}
    proc = subprocess.Popen([sys.executable, "-m", "loopwatch.commands.cli", "serve", "--zenoh-config", str(site.file("daemon")),
                             "--mode", "client", "--registry", str(tmp_path / "registry.yaml"),
                             "--state-dir", str(tmp_path / "state"), "--daemon-id", "cli1"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        eng = site.open("engineering")
        wait_for(lambda: proc.poll() is not None or ok_replies(eng, wire.daemon_key("cli1") + "/status", timeout=1.0),
                 timeout=30, interval=0.2, what="loopwatch serve's daemon status")
        assert proc.poll() is None, proc.stderr.read()
        # the daemon answers its own status before it has settled and taken its loops
        assert wait_for(lambda: loop_status(eng), timeout=10, what="the loop's status")["daemon"] == "cli1"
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
