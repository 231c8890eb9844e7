"""The deployment files of deploy/ (outside deploy/security's own tests) and ``loopwatch router``.

* Every JSON5 file of deploy/zenoh and deploy/security is loaded with zenoh's own parser, and the
  topology files are checked to agree with each other (the ports clients connect to are the ones
  routers listen on).
* The systemd units are parsed with configparser, the compose file with ``yaml.safe_load`` and the
  Containerfile line by line; every command they run is parsed by the real argument parser of the
  console script it names (``loopwatch`` through ``loopwatch.commands.cli.main`` itself, with the chosen
  sub-command's ``run`` replaced), so that a renamed or removed option fails here.
* ``loopwatch router`` runs for real as a subprocess on free loopback ports: alone, with clients
  made from the committed client files, and as the site/area topology of deploy/README.md.
"""

from __future__ import annotations

import argparse
import configparser
import importlib
import importlib.metadata
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml
import zenoh

from loopwatch.commands import cli
from loopwatch.commands.router import router_config
from loopwatch.sim import catalog
from loopwatch.spec.registry import load_file
from loopwatch.testing import Collector, free_port, wait_for
from loopwatch.testing.waits import WAIT

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
ZENOH_DIR = DEPLOY / "zenoh"
SECURITY_DIR = DEPLOY / "security"
SYSTEMD_DIR = DEPLOY / "systemd"
CONTAINER_DIR = DEPLOY / "container"
ETC = "/etc/loopwatch/"  # where deploy/ files are installed on a host and in the image

TOPOLOGY = {  # file -> mode
    "site-router.json5": "router",
    "area-router.json5": "router",
    "daemon-client.json5": "client",
    "publisher-client.json5": "client",
    "hmi-client.json5": "client",
}
UNITS = ("loopwatch-router.service", "loopwatch-daemon.service", "loopwatch-opcua.service")


def conf_get(conf: zenoh.Config, key: str):
    return json.loads(conf.get_json(key))


def port_of(endpoint: str) -> int:
    return int(endpoint.rsplit(":", 1)[1])


def host_of(endpoint: str) -> str:
    return endpoint.split("/", 1)[1].rsplit(":", 1)[0]


def clean_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if not k.startswith("LOOPWATCH_")}


@pytest.fixture
def no_loopwatch_env(monkeypatch):
    for name in [k for k in os.environ if k.startswith("LOOPWATCH_")]:
        monkeypatch.delenv(name)


# -- zenoh configuration files ------------------------------------------------------------------


def test_the_topology_files_are_all_there():
    assert sorted(p.name for p in ZENOH_DIR.glob("*.json5")) == sorted(TOPOLOGY)


@pytest.mark.parametrize(
    "path",
    sorted(ZENOH_DIR.glob("*.json5")) + sorted(SECURITY_DIR.glob("*.json5")),
    ids=lambda p: f"{p.parent.name}/{p.name}",
)
def test_every_json5_file_loads_with_zenohs_parser(path):
    conf = zenoh.Config.from_file(str(path))
    mode = conf_get(conf, "mode")
    assert mode in ("router", "client"), mode
    if path.parent == ZENOH_DIR:
        assert mode == TOPOLOGY[path.name]
    assert conf_get(conf, "scouting/multicast/enabled") is False
    assert conf_get(conf, "scouting/gossip/enabled") is False
    if mode == "client":
        endpoints = conf_get(conf, "connect/endpoints")
        assert endpoints and all(e.count("/") == 1 and port_of(e) > 0 for e in endpoints), endpoints
        assert not conf_get(conf, "listen/endpoints") or conf_get(
            conf, "listen/endpoints"
        ) == conf_get(zenoh.Config(), "listen/endpoints")  # clients listen on nothing of their own
    else:
        assert isinstance(conf_get(conf, "listen/endpoints"), list)


def test_the_topology_files_agree_with_each_other():
    site, area = (
        zenoh.Config.from_file(str(ZENOH_DIR / f))
        for f in ("site-router.json5", "area-router.json5")
    )
    # the site router connects to nobody; the area router to the site router, at the port it listens on
    assert conf_get(site, "connect/endpoints") == []
    [site_listen] = conf_get(site, "listen/endpoints")
    [area_up] = conf_get(area, "connect/endpoints")
    assert host_of(area_up) == "site-router.plant.example"
    assert port_of(area_up) == port_of(site_listen)
    # and keeps trying: an area works while the site router is down, and rejoins it
    assert conf_get(area, "connect/exit_on_failure") is False
    assert conf_get(area, "connect/timeout_ms") == -1
    assert conf_get(area, "connect/retry")["period_max_ms"] > 0
    [area_listen] = conf_get(area, "listen/endpoints")
    for name in ("daemon-client.json5", "publisher-client.json5", "hmi-client.json5"):
        client = zenoh.Config.from_file(str(ZENOH_DIR / name))
        [endpoint] = conf_get(client, "connect/endpoints")
        assert host_of(endpoint) == "area1-router.plant.example", name
        assert port_of(endpoint) == port_of(area_listen), name
        assert conf_get(client, "connect/timeout_ms") > 0, name  # waits for its router at start
    for name in ("daemon-client.json5", "publisher-client.json5"):
        client = zenoh.Config.from_file(str(ZENOH_DIR / name))
        assert conf_get(client, "connect/exit_on_failure") is False, name


def test_the_registry_example_is_a_valid_registry():
    entries = load_file(DEPLOY / "registry.example.yaml")
    assert entries and all(loop.startswith("area1/") for loop in entries)


# -- command lines, parsed by the real parsers ----------------------------------------------------


def console_scripts() -> dict[str, str]:
    return {
        ep.name: ep.value
        for ep in importlib.metadata.entry_points(group="console_scripts")
        if ep.value.startswith(("loopwatch.", "clients."))
    }


def parse_invocation(argv: list[str], monkeypatch) -> tuple[str, object]:
    """Parse ``argv`` (``[script, args...]``) as the installed console script would, without
    running it; returns (the loopwatch sub-command or the script, the parsed arguments)."""
    script = Path(argv[0]).name
    scripts = console_scripts()
    if script not in scripts:
        pytest.fail(f"{script} is not a console script of the project ({sorted(scripts)})")
    module_name, _, func = scripts[script].partition(":")
    if (module_name, func) == ("loopwatch.commands.cli", "main"):
        command = argv[1]
        if command not in cli.COMMANDS:
            pytest.fail(f"loopwatch {command}: no such sub-command")
        module = importlib.import_module(cli.COMMANDS[command][0])
        seen = []
        monkeypatch.setattr(module, "run", lambda args: seen.append(args) or 0)
        try:
            assert cli.main(argv[1:]) == 0
        except SystemExit as exc:
            pytest.fail(f"loopwatch.commands.cli rejects {shlex.join(argv)} (exit {exc.code})")
        [args] = seen
        # argparse takes unambiguous prefixes: with them refused, an option renamed to a longer
        # name (--state-dir to --state-directory) fails here too
        strict = argparse.ArgumentParser(prog=f"loopwatch {command}", allow_abbrev=False)
        module.add_arguments(strict)
        try:
            strict.parse_args(argv[2:])
        except SystemExit as exc:
            pytest.fail(
                f"loopwatch {command} takes {shlex.join(argv)} only as an abbreviation (exit {exc.code})"
            )
        return command, args
    module = importlib.import_module(module_name)
    parser = module.make_parser()
    parser.allow_abbrev = False
    try:
        return script, parser.parse_args(argv[1:])
    except SystemExit as exc:
        pytest.fail(f"{script} rejects {shlex.join(argv)} (exit {exc.code})")


def installed_file(path: str) -> Path:
    """The deploy/ file installed as ``path`` (/etc/loopwatch/...)."""
    assert path.startswith(ETC), path
    rel = path[len(ETC) :]
    candidate = DEPLOY / rel
    if rel in ("registry.yaml", "bridge.yaml"):
        candidate = DEPLOY / rel.replace(".yaml", ".example.yaml")
    assert candidate.is_file(), f"{path}: nothing in deploy/ is installed there"
    return candidate


def test_the_invocation_checker_catches_a_renamed_option(monkeypatch, no_loopwatch_env, capsys):
    with pytest.raises(pytest.fail.Exception):
        parse_invocation(["loopwatch", "serve", "--registry-file", "x.yaml"], monkeypatch)
    with pytest.raises(pytest.fail.Exception):
        parse_invocation(
            ["loopwatch", "serve", "--state", "/var/lib/loopwatch"], monkeypatch
        )  # a prefix
    with pytest.raises(pytest.fail.Exception):
        parse_invocation(["loopwatch-plant", "--fau", "area1/x@1s:poles"], monkeypatch)
    with pytest.raises(pytest.fail.Exception):
        parse_invocation(["loopwatch", "route"], monkeypatch)
    with pytest.raises(pytest.fail.Exception):
        parse_invocation(["loopwatch-plantsim", "--samples", "10"], monkeypatch)
    with pytest.raises(pytest.fail.Exception):
        parse_invocation(["loopwatch", "router", "--mode", "client"], monkeypatch)
    with pytest.raises(pytest.fail.Exception):
        parse_invocation(["loopwatch-watch", "--keys", "x/**"], monkeypatch)
    capsys.readouterr()


# -- systemd units --------------------------------------------------------------------------------


def read_unit(name: str) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # systemd keys are case-sensitive
    parser.read_string((SYSTEMD_DIR / name).read_text(), source=name)
    return parser


def test_the_units_are_all_there():
    assert sorted(p.name for p in SYSTEMD_DIR.glob("*.service")) == sorted(UNITS)


@pytest.mark.parametrize("name", UNITS)
def test_each_unit_has_what_a_service_needs(name):
    unit = read_unit(name)
    assert {"Unit", "Service", "Install"} <= set(unit.sections())
    u, s = unit["Unit"], unit["Service"]
    assert u.get("Description")
    assert "network-online.target" in u["After"].split()
    assert "network-online.target" in u["Wants"].split()
    assert s["Restart"] == "on-failure"
    assert s["User"] and s["User"] != "root"
    assert s["KillSignal"] == "SIGTERM"
    assert s["TimeoutStopSec"] == "10"
    assert s["EnvironmentFile"] == "-/etc/loopwatch/loopwatch.env"
    assert s["NoNewPrivileges"] == "yes"
    assert s["ProtectSystem"] == "strict"
    assert s["RestartPreventExitStatus"] == "2"  # a bad configuration is not retried
    assert u["StartLimitIntervalSec"] == "0"  # anything else is, for as long as it takes
    assert "AF_NETLINK" in s["RestrictAddressFamilies"].split()  # zenoh enumerates interfaces
    assert unit["Install"]["WantedBy"] == "multi-user.target"


def test_the_daemon_unit_owns_its_state_directory():
    s = read_unit("loopwatch-daemon.service")["Service"]
    assert s["StateDirectory"] == "loopwatch"
    assert "/var/lib/loopwatch" in s["ReadWritePaths"].split()
    assert (
        "loopwatch-router.service" in read_unit("loopwatch-daemon.service")["Unit"]["After"].split()
    )


def test_the_unit_commands_are_real_loopwatch_invocations(monkeypatch, no_loopwatch_env):
    expected = {
        "loopwatch-router.service": "router",
        "loopwatch-daemon.service": "serve",
        "loopwatch-opcua.service": "loopwatch-opcua",
    }
    for name, command in expected.items():
        argv = shlex.split(read_unit(name)["Service"]["ExecStart"])
        assert argv[0].startswith("/"), "systemd wants an absolute path"
        got, args = parse_invocation(argv, monkeypatch)
        assert got == command, name
        installed_file(args.zenoh_config)
        if command == "router":
            assert args.zenoh_config == ETC + "zenoh/area-router.json5"
        elif command == "loopwatch-opcua":
            assert args.zenoh_config == ETC + "zenoh/publisher-client.json5"
            assert installed_file(args.config) == DEPLOY / "bridge.example.yaml"
        else:
            assert args.zenoh_config == ETC + "zenoh/daemon-client.json5"
            assert args.registry == ETC + "registry.yaml"
            assert args.state_dir == "/var/lib/loopwatch"


@pytest.mark.skipif(
    shutil.which("systemd-analyze") is None, reason="no systemd-analyze on this machine"
)
@pytest.mark.slow
def test_systemd_analyze_verify_accepts_the_units(tmp_path):
    """With ExecStart pointed at this venv's loopwatch (the units name /opt/loopwatch/venv), it
    must pass without a single warning: an unknown or misspelt key is only a warning."""
    exe = shutil.which("loopwatch", path=str(Path(sys.executable).parent)) or shutil.which(
        "loopwatch"
    )
    assert exe, "the loopwatch console script is not installed"
    for name in UNITS:
        text = (SYSTEMD_DIR / name).read_text()
        assert "/opt/loopwatch/venv/bin/loopwatch" in text
        (tmp_path / name).write_text(text.replace("/opt/loopwatch/venv/bin/loopwatch", exe))
    out = subprocess.run(
        ["systemd-analyze", "verify", *(str(tmp_path / n) for n in UNITS)],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert out.returncode == 0 and not out.stderr.strip(), out.stderr


# -- container ------------------------------------------------------------------------------------


def containerfile_instructions() -> list[tuple[str, str]]:
    lines, current = [], ""
    for raw in (CONTAINER_DIR / "Containerfile").read_text().splitlines():
        if raw.lstrip().startswith("#") or not raw.strip():
            continue
        current += raw.rstrip()
        if current.endswith("\\"):
            current = current[:-1] + " "
            continue
        word, _, rest = current.strip().partition(" ")
        lines.append((word.upper(), rest.strip()))
        current = ""
    return lines


def test_the_containerfile_builds_a_non_root_loopwatch_image():
    ins = containerfile_instructions()
    assert ins[0] == ("FROM", "python:3.11-slim")
    entry = [json.loads(rest) for word, rest in ins if word == "ENTRYPOINT"]
    assert entry == [["loopwatch"]]
    users = [rest for word, rest in ins if word == "USER"]
    assert users and users[-1].split(":")[0] not in ("root", "0")
    assert [i for i, (w, _) in enumerate(ins) if w == "USER"][-1] > max(
        i for i, (w, _) in enumerate(ins) if w == "RUN"
    ), "a RUN after USER would run as the user"
    volumes = [json.loads(rest) for word, rest in ins if word == "VOLUME"]
    assert ["/var/lib/loopwatch"] in volumes
    installs = [
        rest
        for word, rest in ins
        if word == "RUN" and ("pip install ." in rest or "pip install '.[" in rest)
    ]
    assert installs
    # the package builds a C extension: a compiler is installed before, and removed after
    steps = installs[0].split("&&")
    at = next(i for i, s in enumerate(steps) if "pip install" in s)
    assert any("apt-get install" in s and "gcc" in s for s in steps[:at])
    assert any("apt-get purge" in s and "gcc" in s for s in steps[at:])
    # every COPY source exists in the build context, the repository root
    for word, rest in ins:
        if word == "COPY":
            *sources, _ = rest.split()
            for src in sources:
                assert (ROOT / src).exists(), src


def compose() -> dict:
    return yaml.safe_load((CONTAINER_DIR / "compose.yaml").read_text())


def test_the_compose_file_runs_router_daemon_plant_and_watcher_on_a_private_network():
    doc = compose()
    services = doc["services"]
    assert set(services) == {"router", "daemon", "plant", "watch", "opcua"}
    assert doc["networks"]["plant"]["internal"] is True
    for name, svc in services.items():
        # the bridge alone also reaches the DCS's network, and only with its profile
        assert svc["networks"] == (["plant", "dcs"] if name == "opcua" else ["plant"]), name
        assert "ports" not in svc, name
        build = svc["build"]
        assert (CONTAINER_DIR / build["context"] / build["dockerfile"]).resolve() == (
            CONTAINER_DIR / "Containerfile"
        ).resolve(), name
        if name != "router":
            assert svc["depends_on"]["router"]["condition"] == "service_healthy", name
    assert services["daemon"]["volumes"][0].split(":")[1] == "/var/lib/loopwatch"
    for mount in services["daemon"]["volumes"][1:]:
        src, dst, *_ = mount.split(":")
        assert (CONTAINER_DIR / src).resolve() == installed_file(dst).resolve()


def compose_argv(svc: dict) -> list[str]:
    entry = svc.get("entrypoint") or ["loopwatch"]  # the image's ENTRYPOINT
    return [*entry, *svc["command"]]


def test_the_compose_commands_are_valid_invocations(monkeypatch, no_loopwatch_env):
    services = compose()["services"]
    expected = {
        "router": "router",
        "daemon": "serve",
        "plant": "loopwatch-plant",
        "watch": "loopwatch-watch",
        "opcua": "loopwatch-opcua",
    }
    for name, what in expected.items():
        got, args = parse_invocation(compose_argv(services[name]), monkeypatch)
        assert got == what, name
        if name != "router":
            assert args.connect == ["tcp/router:7447"], name
            installed_file(args.zenoh_config)
    _, router = parse_invocation(compose_argv(services["router"]), monkeypatch)
    assert router.listen == ["tcp/0.0.0.0:7447"]
    _, daemon = parse_invocation(compose_argv(services["daemon"]), monkeypatch)
    assert daemon.state_dir == "/var/lib/loopwatch"
    assert installed_file(daemon.registry) == DEPLOY / "registry.example.yaml"


def test_the_compose_plant_publishes_the_loops_of_the_registry_example(
    monkeypatch, no_loopwatch_env
):

    _, args = parse_invocation(compose_argv(compose()["services"]["plant"]), monkeypatch)
    simulated = {
        e["id"]: e for e in catalog.registry_entries(args.loops, key_pattern=args.key_pattern)
    }
    registered = {
        e["id"]: e for e in yaml.safe_load((DEPLOY / "registry.example.yaml").read_text())["loops"]
    }
    assert set(simulated) == set(registered)
    for loop, entry in registered.items():
        assert entry["samples"] == simulated[loop]["samples"], loop
        assert entry["model"] == simulated[loop]["model"], loop
        assert entry["quality"]["liveliness"] == simulated[loop]["quality"]["liveliness"], loop
    for fault in args.fault:
        assert fault.split("@")[0] in registered


def test_the_bridge_example_is_a_valid_bridge_configuration_for_a_loop_of_the_registry_example():
    from clients.opcua_config import parse_config

    bridge = parse_config(
        yaml.safe_load((DEPLOY / "bridge.example.yaml").read_text()), "bridge.example.yaml"
    )
    assert compose()["services"]["opcua"]["profiles"] == ["opcua"]
    registered = load_file(DEPLOY / "registry.example.yaml")
    for loop in bridge.loops:
        entry = registered[loop.id]
        assert entry.samples == loop.samples
        assert entry.quality.liveliness == f"{loop.samples}/alive"  # the bridge's token


def test_the_readme_describes_every_file():
    readme = (DEPLOY / "README.md").read_text()
    for path in DEPLOY.rglob("*"):
        if path.is_file() and SECURITY_DIR not in path.parents and path.name != "README.md":
            assert str(path.relative_to(DEPLOY)) in readme, path
    assert "zenohd" in readme


# -- loopwatch router -----------------------------------------------------------------------------


def test_router_help_names_zenohd_and_the_loopback_default(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["router", "--help"])
    assert exc.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "zenohd" in out and "production" in out
    assert "tcp/127.0.0.1:7447" in out


def _router_args(monkeypatch, *argv):
    module = importlib.import_module("loopwatch.commands.router")
    seen = []
    monkeypatch.setattr(module, "run", lambda args: seen.append(args) or 0)
    assert cli.main(["router", *argv]) == 0
    return seen[0]


def test_router_listens_on_loopback_unless_told_otherwise(monkeypatch, no_loopwatch_env, tmp_path):
    conf = router_config(_router_args(monkeypatch))
    assert conf_get(conf, "mode") == "router"
    assert conf_get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert conf_get(conf, "scouting/multicast/enabled") is False
    conf = router_config(_router_args(monkeypatch, "--listen", "tcp/0.0.0.0:7450"))
    assert conf_get(conf, "listen/endpoints") == ["tcp/0.0.0.0:7450"]
    # a file's listen endpoints stand, and its mode does not
    (tmp_path / "peer.json5").write_text(
        '{ mode: "peer", listen: { endpoints: ["tcp/[::]:7447"] } }'
    )
    conf = router_config(_router_args(monkeypatch, "--zenoh-config", str(tmp_path / "peer.json5")))
    assert conf_get(conf, "mode") == "router"
    assert conf_get(conf, "listen/endpoints") == ["tcp/[::]:7447"]
    # a file without listen endpoints gets the loopback default, not zenoh's tcp/[::]:7447
    (tmp_path / "bare.json5").write_text("{ }")
    conf = router_config(_router_args(monkeypatch, "--zenoh-config", str(tmp_path / "bare.json5")))
    assert conf_get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    # the environment, as zconfig reads it
    monkeypatch.setenv("LOOPWATCH_ZENOH_LISTEN", "tcp/0.0.0.0:7451")
    assert conf_get(router_config(_router_args(monkeypatch)), "listen/endpoints") == [
        "tcp/0.0.0.0:7451"
    ]
    # the area router file with a local site router, as the topology test below runs it
    conf = router_config(
        _router_args(
            monkeypatch,
            "--zenoh-config",
            str(ZENOH_DIR / "area-router.json5"),
            "--connect",
            "tcp/127.0.0.1:7448",
        )
    )
    assert conf_get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7448"]
    assert conf_get(conf, "connect/exit_on_failure") is False
    assert conf_get(conf, "listen/endpoints") == ["tcp/0.0.0.0:7451"]


class Router:
    """``loopwatch router ARGS`` as a process of its own; its JSON log lines are collected."""

    def __init__(self, *args: str):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "loopwatch.commands.cli", "router", *args],
            env=clean_env(),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def events(self, name: str) -> list[dict]:
        out = []
        for line in list(self.lines):
            try:
                item = json.loads(line)
            except ValueError:
                continue
            if isinstance(item, dict) and item.get("event") == name:
                out.append(item)
        return out

    def started(self, timeout: float = 20.0) -> dict:
        wait_for(
            lambda: self.events("router_started") or self.proc.poll() is not None,
            timeout=timeout,
            interval=0.05,
            what="router_started",
        )
        assert self.proc.poll() is None, (
            f"loopwatch router exited {self.proc.returncode}: {self.lines}"
        )
        return self.events("router_started")[0]

    def terminate(self, timeout: float = 5.0) -> tuple[int, float]:
        """SIGTERM; returns the exit code and the seconds it took."""
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(timeout=timeout)
        self._reader.join(timeout=2.0)
        return rc, time.monotonic() - t0

    def cleanup(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=5)
        self._reader.join(timeout=2.0)
        self.proc.stderr.close()


def client_conf(name: str, port: int) -> zenoh.Config:
    """A committed client file with only its endpoint pointed at a loopback port."""
    conf = zenoh.Config.from_file(str(ZENOH_DIR / name))
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    return conf


def _close(*sessions) -> None:
    for s in sessions:
        if s is not None:
            s.close()


@pytest.mark.zenoh
@pytest.mark.slow
def test_loopwatch_router_routes_between_clients_and_stops_on_sigterm(tmp_path):
    """A daemon-client.json5 client opened *before* the router waits for it; a publisher client
    then reaches the subscriber through the router; SIGTERM ends it with 0 within 5 s."""
    port = free_port()
    conf_file = tmp_path / "router.json5"
    # no mode: zenoh's default is peer, so this also shows that the mode is forced to router
    conf_file.write_text(
        json.dumps(
            {
                "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                "scouting": {"multicast": {"enabled": False}},
            }
        )
    )
    opened: list = []
    early = threading.Thread(
        target=lambda: opened.append(zenoh.open(client_conf("daemon-client.json5", port))),
        daemon=True,
    )
    early.start()
    router = pub = None
    try:
        # the client is trying before the router exists (inside zenoh.open: nothing to wait on)
        time.sleep(0.3)
        router = Router("--zenoh-config", str(conf_file))
        started = router.started()
        assert started["listen"] == [f"tcp/127.0.0.1:{port}"] and started["config"] == str(
            conf_file
        )
        early.join(timeout=20)
        assert opened, "the daemon client did not wait for its router"
        sub = opened[0]
        assert started["zid"] in {str(z) for z in sub.info.routers_zid()}, (
            "the process is not a router"
        )
        received = Collector(sub, "plant/area1/fic101/samples", decode=bytes)
        pub = zenoh.open(client_conf("publisher-client.json5", port))
        publisher = pub.declare_publisher(
            "plant/area1/fic101/samples", congestion_control=zenoh.CongestionControl.BLOCK
        )
        wait_for(
            lambda: publisher.matching_status.matching,
            timeout=WAIT,
            what="the subscriber, seen by the publisher",
        )
        publisher.put(b"sample-1")
        wait_for(received.payloads, timeout=WAIT, what="the sample through the router")
        assert received.payloads() == [b"sample-1"]
        publisher.undeclare()
        received.close()
        rc, took = router.terminate(timeout=5)  # clients still connected
        assert rc == 0 and took < 5, (rc, took, router.lines)
        [stopped] = router.events("router_stopped")
        assert stopped["zid"] == started["zid"]
    finally:
        _close(pub)
        if router is not None:
            router.cleanup()
        early.join(timeout=35)  # bounded by the client file's connect/timeout_ms (30 s)
        _close(*opened)


@pytest.mark.slow
def test_loopwatch_router_rejects_a_bad_config_file_with_exit_2(tmp_path, no_loopwatch_env, capsys):
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "router", listen: { endpoint: ["tcp/127.0.0.1:7447"] } }')  # endpoints
    out = subprocess.run(
        [sys.executable, "-m", "loopwatch.commands.cli", "router", "--zenoh-config", str(bad)],
        env=clean_env(),
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert out.returncode == 2, out.stderr
    assert str(bad) in out.stderr and "endpoint" in out.stderr  # the file and zenoh's complaint
    # the same in-process, for a file that is not JSON5, a missing file and a bad endpoint
    (tmp_path / "broken.json5").write_text("{ mode: ")
    for argv, needle in (
        (["--zenoh-config", str(tmp_path / "broken.json5")], str(tmp_path / "broken.json5")),
        (["--zenoh-config", str(tmp_path / "missing.json5")], str(tmp_path / "missing.json5")),
        (["--listen", "localhost-7447"], "Endpoints must be of the form"),
    ):
        assert cli.main(["router", *argv]) == 2, argv
        assert needle in capsys.readouterr().err, argv


@pytest.mark.zenoh
@pytest.mark.slow
def test_the_site_and_area_topology_on_loopback():
    """deploy/zenoh's site and area router files, only their endpoints moved to loopback: a
    publisher on the area router reaches a subscriber on the site router, and a query from the
    site router reaches a queryable on the area router."""
    site_port, area_port = free_port(), free_port()
    site = area = None
    hmi = plant = None
    try:
        # the area router first: it must start without its site router and join it later
        area = Router(
            "--zenoh-config",
            str(ZENOH_DIR / "area-router.json5"),
            "--connect",
            f"tcp/127.0.0.1:{site_port}",
            "--listen",
            f"tcp/127.0.0.1:{area_port}",
        )
        site = Router(
            "--zenoh-config",
            str(ZENOH_DIR / "site-router.json5"),
            "--listen",
            f"tcp/127.0.0.1:{site_port}",
        )
        area_started, site_started = area.started(), site.started()
        assert area_started["connect"] == [f"tcp/127.0.0.1:{site_port}"]
        hmi = zenoh.open(client_conf("hmi-client.json5", site_port))  # a plant-wide HMI
        plant = zenoh.open(client_conf("publisher-client.json5", area_port))  # an area-1 publisher
        assert {str(z) for z in hmi.info.routers_zid()} == {site_started["zid"]}
        assert {str(z) for z in plant.info.routers_zid()} == {area_started["zid"]}

        received = Collector(hmi, "plant/area1/**", decode=bytes)
        publisher = plant.declare_publisher(
            "plant/area1/fic101/samples", congestion_control=zenoh.CongestionControl.BLOCK
        )
        # matching means the HMI's subscription crossed site router -> area router
        wait_for(
            lambda: publisher.matching_status.matching,
            timeout=15,
            interval=0.05,
            what="the site HMI's subscriber, seen on the area router",
        )
        # matching is the area router's view: the route on through the site router may still be
        # settling (seen once in CI: three samples put at once never arrived), so samples are put
        # until three have come; those that come must be in order, without a gap or a repeat
        sent = [0]

        def three_arrived():
            publisher.put(f"sample-{sent[0]}".encode())
            sent[0] += 1
            return len(received.payloads()) >= 3

        wait_for(three_arrived, timeout=15, interval=0.1, what="the samples across both routers")
        got = received.payloads()
        first = int(got[0].split(b"-")[1])
        assert got == [f"sample-{first + k}".encode() for k in range(len(got))]

        queryable = plant.declare_queryable(
            "loopwatch/status/area1/fic101",
            lambda q: q.reply("loopwatch/status/area1/fic101", b"ok"),
        )

        def ask():
            return [
                r.ok.payload.to_bytes() for r in hmi.get("loopwatch/status/**", timeout=2.0) if r.ok
            ]

        assert wait_for(ask, timeout=WAIT, interval=0.1, what="a reply across both routers") == [
            b"ok"
        ]
        queryable.undeclare()
        publisher.undeclare()
        received.close()
        for router in (area, site):
            rc, took = router.terminate(timeout=5)
            assert rc == 0 and took < 5, (rc, took, router.lines)
            assert router.events("router_stopped")
    finally:
        _close(hmi, plant)
        for router in (area, site):
            if router is not None:
                router.cleanup()
