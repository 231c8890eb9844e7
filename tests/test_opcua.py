"""loopwatch-opcua end to end: a real OPC UA server (asyncua, in this process) whose nodes follow
simulated loops, the bridge as its own process, and the daemon, all on loopback."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest
import yaml

pytest.importorskip("asyncua")

from asyncua import ua  # noqa: E402

from loopwatch import wire  # noqa: E402
from loopwatch.daemon import Daemon  # noqa: E402
from loopwatch.sim import plants  # noqa: E402
from loopwatch.testing import Collector, free_port, router_config, wait_for  # noqa: E402
from loopwatch.testing.opcua import SimulatedDcs, make_certificate  # noqa: E402
from loopwatch.testing.processes import stop_process  # noqa: E402
from loopwatch.testing.waits import WAIT

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
DT = 0.02  # the simulated DCS steps and the bridge samples 50 times a second
TRAIN, WINDOW = 400, 100
LOOP, TAG = "area1/fic101", "FIC101"
SAMPLES = f"plant/{LOOP}/samples"


def registry(path: Path) -> Path:
    entry = {
        "id": LOOP,
        "samples": SAMPLES,
        "model": {"a": [-0.8930], "b": [0.1067], "nk": 1},
        "undermodelling": {"lags": 20},
        "training": {"samples": TRAIN},
        "test": {"window": WINDOW, "level": 0.001},
        "quality": {"liveliness": f"{SAMPLES}/alive", "stale": 30},
    }
    path.write_text(yaml.safe_dump({"loops": [entry]}))
    return path


def bridge_config(path: Path, dcs: SimulatedDcs, **extra) -> Path:
    config = {
        "name": "dcs1",
        "endpoint": dcs.endpoint,
        "status_period": 0.5,
        "reconnect": {"initial": 0.2, "max": 1.0},
        "loops": [
            {
                "id": LOOP,
                "samples": SAMPLES,
                "period": DT,
                "nodes": {
                    "y": dcs.node(TAG, "PV"),
                    "u": dcs.node(TAG, "OP"),
                    "r": dcs.node(TAG, "SP"),
                    "mode": dcs.node(TAG, "MODE"),
                },
                "auto": ["AUTO", "CAS"],
            }
        ],
        **extra,
    }
    path.write_text(yaml.safe_dump(config))
    return path


@contextlib.contextmanager
def bridge(config: Path, port: int, env: dict | None = None):
    proc = subprocess.Popen(
        [
            sys.executable,
            str(ROOT / "clients" / "opcua.py"),
            "--config",
            str(config),
            "--connect",
            f"tcp/127.0.0.1:{port}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **(env or {})},
    )
    try:
        yield proc
    finally:
        stop_process(proc)
        proc.stdout.close()
        proc.stderr.close()


@contextlib.contextmanager
def daemon(tmp_path: Path, port: int):
    d = Daemon(
        router_config(port),
        registry=registry(tmp_path / "plant.yaml"),
        state_dir=tmp_path / "state",
        daemon_id="t1",
        watch_interval=0.1,
    )
    d.start()
    try:
        yield d
    finally:
        d.stop()


@contextlib.contextmanager
def dcs_running(dcs: SimulatedDcs):
    dcs.start()
    try:
        yield dcs
    finally:
        dcs.stop()


def query(session, key: str) -> list[dict]:
    return [
        msgpack.unpackb(r.ok.payload.to_bytes())
        for r in session.get(key, timeout=5.0)
        if r.ok is not None
    ]


def loop_status(session) -> dict | None:
    found = query(session, wire.status_key(LOOP))
    return found[0] if found else None


def bridge_status(session) -> dict | None:
    found = query(session, wire.bridge_status_key("dcs1"))
    return found[0] if found else None


def alive(proc) -> None:
    assert proc.poll() is None, f"the bridge exited: {proc.communicate(timeout=5)[1]}"


def test_samples_arrive_a_fault_raises_the_alarm_and_the_verdict_is_written_back(
    tmp_path, port, client_session
):
    dcs = SimulatedDcs(free_port(), {TAG: plants.dc_motor(seed=11)}, dt=DT)
    writeback = {
        "period": 0.5,
        "loops": {
            LOOP: {
                "state": dcs.node(TAG, "LW_STATE"),
                "severity": dcs.node(TAG, "LW_SEVERITY"),
                "alarms": dcs.node(TAG, "LW_ALARMS"),
            }
        },
    }
    with (
        dcs_running(dcs),
        daemon(tmp_path, port),
        bridge(bridge_config(tmp_path / "bridge.yaml", dcs, writeback=writeback), port) as proc,
    ):
        c = client_session(port)
        samples, alarms = Collector(c, SAMPLES), Collector(c, wire.alarms_key(LOOP))
        try:
            first = wait_for(
                lambda: samples.messages(), timeout=30, what="samples from the bridge"
            )[0]
            assert set(first) >= {"t", "u", "y", "seq", "r"} and first["mode"] == "auto"
            assert "quality" not in first  # good: left out, as the protocol's default
            wait_for(
                lambda: (loop_status(c) or {}).get("state") == "monitoring",
                timeout=60,
                what="monitoring",
            )
            wait_for(
                lambda: dcs.written[TAG].get("LW_STATE") == "monitoring",
                timeout=WAIT,
                what="state written",
            )
            assert not alarms.messages(kind="raised"), "no alarm before the fault"
            dcs.inject(TAG, "poles")
            raised = wait_for(lambda: alarms.messages(kind="raised"), timeout=60, what="the alarm")
            assert raised[0]["test"] == "variance" and raised[0]["statistic"] > raised[0]["upper"]
            wait_for(
                lambda: dcs.written[TAG].get("LW_ALARMS") == "variance",
                timeout=WAIT,
                what="alarm written",
            )
            wait_for(
                lambda: dcs.written[TAG].get("LW_STATE") == "alarm",
                timeout=WAIT,
                what="alarm state written",
            )
            assert dcs.written[TAG]["LW_SEVERITY"] > 0  # outside the band
            ts = [m["t"] for m in samples.messages()]
            assert ts == sorted(ts) and len(set(ts)) == len(ts), "one sample per period, in order"
            status = bridge_status(c)
            assert (
                status["state"] == "connected"
                and status["writes"] >= 3
                and status["write_errors"] == 0
            )
            wire.BridgeStatus.model_validate(status)
            alive(proc)
        finally:
            samples.close()
            alarms.close()


def test_bad_status_leaves_samples_untested_and_uncertain_ones_are_flagged(
    tmp_path, port, client_session
):
    dcs = SimulatedDcs(free_port(), {TAG: plants.dc_motor(seed=12)}, dt=DT)
    with (
        dcs_running(dcs),
        daemon(tmp_path, port),
        bridge(bridge_config(tmp_path / "bridge.yaml", dcs), port),
    ):
        c = client_session(port)
        samples = Collector(c, SAMPLES)
        try:
            wait_for(lambda: samples.messages(), timeout=30, what="samples")
            dcs.set_status(TAG, ua.StatusCodes.BadSensorFailure)
            wait_for(
                lambda: len(samples.messages(quality="bad")) >= 20, timeout=20, what="bad samples"
            )
            dcs.set_status(TAG, ua.StatusCodes.UncertainLastUsableValue)
            wait_for(
                lambda: len(samples.messages(quality="uncertain")) >= 20,
                timeout=20,
                what="uncertain samples",
            )
            dcs.set_status(TAG, ua.StatusCodes.Good)
            # counted once a good sample follows: the ones before it have all arrived (one
            # publisher's samples come in order), as at the daemon
            wait_for(
                lambda: samples.payloads()[-1].get("quality", "good") == "good",
                timeout=20,
                what="a good sample after the uncertain ones",
            )
            bad, uncertain = (
                len(samples.messages(quality="bad")),
                len(samples.messages(quality="uncertain")),
            )
            counters = wait_for(
                lambda: (
                    (s := loop_status(c))
                    and s["counters"].get("untested", {}).get("bad_quality", 0) >= bad
                    and s["counters"].get("flagged", {}).get("uncertain", 0) >= uncertain
                    and s["counters"]
                ),
                timeout=WAIT,
                what="the daemon's counts",
            )
            assert counters["untested"]["bad_quality"] == bad
            assert counters["flagged"]["uncertain"] == uncertain
            # a bad stretch restarts training: training needs contiguous good data
            assert counters["training_restarts"] >= 1
            status = bridge_status(c)
            assert status["bad"] == bad and status["uncertain"] >= uncertain
        finally:
            samples.close()


def test_the_server_restarts_and_the_bridge_carries_on(tmp_path, port, client_session):
    dcs = SimulatedDcs(free_port(), {TAG: plants.dc_motor(seed=13)}, dt=DT)
    with (
        daemon(tmp_path, port),
        dcs_running(dcs),
        bridge(bridge_config(tmp_path / "bridge.yaml", dcs), port) as proc,
    ):
        c = client_session(port)
        samples = Collector(c, SAMPLES)
        health = Collector(c, wire.health_key(LOOP))
        try:
            wait_for(lambda: len(samples.messages()) > 50, timeout=30, what="samples")
            dcs.stop()
            # the bridge drops its liveliness token: the daemon marks the loop stale at once
            wait_for(lambda: health.messages(event="stale"), timeout=WAIT, what="stale")
            wait_for(
                lambda: (bridge_status(c) or {}).get("state") == "reconnecting",
                timeout=WAIT,
                what="the bridge reconnecting",
            )
            before = len(samples.messages())
            dcs.start()
            wait_for(
                lambda: len(samples.messages()) > before + 50,
                timeout=30,
                what="samples after the restart",
            )
            alive(proc)
            status = bridge_status(c)
            assert (
                status["state"] == "connected"
                and status["connects"] == 2
                and status["disconnects"] == 1
            )
            assert status["gaps"] == 1 and status["last_gap"]["seconds"] > 0
            wait_for(lambda: health.messages(event="stale_end"), timeout=WAIT, what="stale_end")
            ts = [m["t"] for m in samples.messages()]
            assert ts == sorted(ts)
        finally:
            samples.close()
            health.close()


def test_an_encrypted_endpoint_with_certificates_and_a_password(tmp_path, port, client_session):
    server_cert = make_certificate(tmp_path, "dcs", server=True)
    cert, key = make_certificate(tmp_path, "bridge", server=False)
    dcs = SimulatedDcs(
        free_port(),
        {TAG: plants.dc_motor(seed=14)},
        dt=DT,
        security=server_cert,
        user=("loopwatch", "s3cret"),
    )
    config = bridge_config(
        tmp_path / "bridge.yaml",
        dcs,
        security={
            "policy": "Basic256Sha256",
            "mode": "SignAndEncrypt",
            "certificate": cert.name,
            "private_key": key.name,
        },
        user={"name": "loopwatch", "password_env": "LOOPWATCH_OPCUA_PASSWORD"},
    )
    with dcs_running(dcs), daemon(tmp_path, port):
        c = client_session(port)
        samples = Collector(c, SAMPLES)
        try:
            with bridge(config, port, env={"LOOPWATCH_OPCUA_PASSWORD": "s3cret"}) as proc:
                wait_for(
                    lambda: len(samples.messages()) > 20,
                    timeout=30,
                    what="samples over SignAndEncrypt",
                )
                alive(proc)
            with bridge(config, port, env={"LOOPWATCH_OPCUA_PASSWORD": "wrong"}) as proc:
                assert proc.wait(timeout=30) == 2
                err = proc.stderr.read()
                assert (
                    "refused the user 'loopwatch'" in err and "LOOPWATCH_OPCUA_PASSWORD" in err
                ), err
        finally:
            samples.close()


def test_a_bad_configuration_is_refused_naming_the_field(tmp_path):
    path = tmp_path / "bridge.yaml"
    path.write_text(
        yaml.safe_dump(
            {
                "endpoint": "opc.tcp://127.0.0.1:4840",
                "loops": [
                    {
                        "id": LOOP,
                        "samples": SAMPLES,
                        "period": 1.0,
                        "nodes": {"y": "FIC101.PV", "u": "ns=2;s=FIC101.OP"},
                    }
                ],
            }
        )
    )
    done = subprocess.run(
        [sys.executable, str(ROOT / "clients" / "opcua.py"), "--config", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2
    assert "loops.0.nodes.y" in done.stderr and "is not an OPC UA node id" in done.stderr, (
        done.stderr
    )


def test_a_writeback_node_the_server_lacks_is_refused_naming_it(tmp_path, port):
    dcs = SimulatedDcs(free_port(), {TAG: plants.dc_motor(seed=15)}, dt=DT)
    writeback = {"loops": {LOOP: {"state": "ns=2;s=NOPE.LW_STATE"}}}
    router = zenoh_router(port)
    try:
        with (
            dcs_running(dcs),
            bridge(bridge_config(tmp_path / "bridge.yaml", dcs, writeback=writeback), port) as proc,
        ):
            assert proc.wait(timeout=30) == 2
            err = proc.stderr.read()
            assert (
                f"writeback.loops.{LOOP}.state: node ns=2;s=NOPE.LW_STATE: BadNodeIdUnknown" in err
            ), err
    finally:
        router.close()


def zenoh_router(port: int):
    import zenoh

    return zenoh.open(router_config(port))
