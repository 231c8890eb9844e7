"""``loopwatch demo``: the whole product in about a minute, on one machine.

It runs, as separate processes on an embedded Zenoh router, the daemon (``loopwatch serve``), the
simulated plant publisher (``clients/plant.py``) with several loops, and the alarm watcher
(``clients/watch.py``). After commissioning, the paper's pole change is injected into one loop;
the demo shows the alarm when it comes, prints a per-loop summary and writes a PNG of the
faulty loop's statistic against its band.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import yaml
import zenoh

from loopwatch import wire
from loopwatch.commands.figures import pyplot, save
from loopwatch.sim.catalog import parse_loop, registry_entries
from loopwatch.testing import free_port

#: the demo plant: the paper's loop, two variants of it, and two other kinds of loop
LOOPS = [
    "area1/dcmotor1=dc_motor",
    "area1/dcmotor2=dc_motor:gain=1.2,noise_std=0.015",
    "area1/dcmotor3=dc_motor:time_scale=1.5",
    "area2/fic101=fopdt",
    "area2/tic201=sopdt",
]
FAULTY = "area1/dcmotor1"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out", default="demo-out", help="directory for the PNG, the registry, logs and state"
    )
    p.add_argument("--port", type=int, default=0, help="router port on 127.0.0.1 (0: a free one)")
    p.add_argument(
        "--speed", type=float, default=400.0, help="simulated seconds per wall-clock second"
    )
    p.add_argument("--samples", type=int, default=8000, help="samples per loop (1 s apart)")
    p.add_argument("--fault-at", type=int, default=5000, help="sample time (s) of the fault")
    p.add_argument("--timeout", type=float, default=90.0, help="give up after this many seconds")
    p.add_argument(
        "--web",
        nargs="?",
        const="127.0.0.1:8080",
        default=None,
        metavar="HOST:PORT",
        help="also serve the operator's pages (loopwatch web) during the demo, on HOST:PORT "
        "(default 127.0.0.1:8080; port 0: a free one)",
    )
    p.add_argument(
        "--linger",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="with --web: keep everything running this long after the demo, to look around",
    )


def _client(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def _say(text: str) -> None:
    print(text, flush=True)


def _stop(proc: subprocess.Popen, timeout: float = 5.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=timeout)


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{args.port or free_port()}"
    registry = out / "registry.yaml"
    registry.write_text(
        yaml.safe_dump({"loops": registry_entries([parse_loop(s) for s in LOOPS])}, sort_keys=False)
    )
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    procs: list[subprocess.Popen] = []
    session = None
    subs = []
    deadline = time.monotonic() + args.timeout
    try:
        _say(f"loopwatch demo: daemon with an embedded router on {endpoint}; registry {registry}")
        with open(out / "daemon.log", "w") as log:
            daemon = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "loopwatch.commands.cli",
                    "serve",
                    "--registry",
                    str(registry),
                    "--state-dir",
                    str(out / "state"),
                    "--listen",
                    endpoint,
                    "--daemon-id",
                    "demo",
                ],
                stdout=log,
                stderr=log,
                env=env,
            )
        procs.append(daemon)
        session = _wait_for_daemon(endpoint, daemon, deadline)
        if args.web:
            web, address = _start_web(endpoint, args.web, out, env, deadline)
            procs.append(web)
            _say(
                f"[demo] the operator's pages: {address} (also {address}alarms and {address}metrics)"
            )
        faulty: dict[str, list] = {"t": [], "statistic": [], "lower": [], "upper": []}
        alarms: list[dict] = []
        trained: list[str] = []
        lock = threading.Lock()

        def on_stats(sample: zenoh.Sample) -> None:
            m = msgpack.unpackb(sample.payload.to_bytes())
            ts = m["t"] if isinstance(m["t"], list) else [m["t"]]
            st = m["statistic"] if isinstance(m["statistic"], list) else [m["statistic"]]
            with lock:
                faulty["t"].extend(ts)
                faulty["statistic"].extend(st)
                faulty["lower"].extend([m["lower"]] * len(ts))
                faulty["upper"].extend([m["upper"]] * len(ts))

        def on_alarm(sample: zenoh.Sample) -> None:
            with lock:
                alarms.append(msgpack.unpackb(sample.payload.to_bytes()))

        def on_event(sample: zenoh.Sample) -> None:
            m = msgpack.unpackb(sample.payload.to_bytes())
            if m["event"] == "trained":
                with lock:
                    trained.append(m["loop"])
                _say(f"[demo] {m['loop']}: trained, now monitoring")
            elif m["event"] in ("training_failed", "rejected"):
                _say(f"[demo] {m['loop']}: {m['event']}: {m['reason']}")

        subs = [
            session.declare_subscriber(wire.stats_key(FAULTY), on_stats),
            session.declare_subscriber(wire.ALL_ALARMS, on_alarm),
            session.declare_subscriber(wire.ALL_EVENTS, on_event),
        ]
        watcher = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "clients.watch",
                "--connect",
                endpoint,
                "--mode",
                "client",
                "--timeout",
                str(args.timeout),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
        )
        procs.append(watcher)
        threading.Thread(target=_relay, args=(watcher, "[watch] "), daemon=True).start()
        time.sleep(0.5)  # let the watcher's subscription reach the router
        duration = args.samples
        _say(
            f"[demo] plant: {len(LOOPS)} loops at {args.speed:g}x real time, {duration} s of plant time; "
            f"the paper's pole change hits {FAULTY} at t={args.fault_at} s"
        )
        plant = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "clients.plant",
                "--connect",
                endpoint,
                "--mode",
                "client",
                *[a for spec in LOOPS for a in ("--loops", spec)],
                "--fault",
                f"{FAULTY}@{args.fault_at}s:poles",
                "--speed",
                str(args.speed),
                "--rate",
                "1",
                "--batch",
                "20",
                "--duration",
                str(duration),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
        )
        procs.append(plant)
        threading.Thread(target=_relay, args=(plant, "[plant] "), daemon=True).start()
        plant.wait(timeout=max(1.0, deadline - time.monotonic()))
        # the last stats and alarms are on their way: wait until the faulty loop's stats are complete
        _wait(lambda: len(faulty["t"]) >= duration, deadline, 5.0)
        statuses = _statuses(session)
        _summary(statuses, alarms)
        raised = [
            a
            for a in alarms
            if a["loop"] == FAULTY and a["kind"] == "raised" and a["t"] >= args.fault_at
        ]
        png = out / "faulty-loop.png"
        _plot(faulty, args.fault_at, raised, png)
        _say(f"[demo] wrote {png}")
        if raised:
            _say(
                f"[demo] the fault at t={args.fault_at} s was detected at t={raised[0]['t']:g} s "
                f"({raised[0]['t'] - args.fault_at:g} samples later)"
            )
        else:
            _say("[demo] the fault was NOT detected")
        if args.web and args.linger > 0:
            _say(f"[demo] the pages stay up for {args.linger:g} s (Ctrl-C ends the demo)")
            try:
                time.sleep(args.linger)
            except KeyboardInterrupt:
                pass
        return 0 if raised else 1
    except subprocess.TimeoutExpired:
        _say("[demo] timed out")
        return 1
    finally:
        for s in subs:
            s.undeclare()
        if session is not None:
            session.close()
        for p in reversed(procs):
            _stop(p)


def _wait(cond, deadline: float, limit: float) -> bool:
    end = min(deadline, time.monotonic() + limit)
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


def _wait_for_daemon(endpoint: str, daemon: subprocess.Popen, deadline: float) -> zenoh.Session:
    while time.monotonic() < deadline:
        if daemon.poll() is not None:
            raise RuntimeError(f"the daemon exited with code {daemon.returncode}; see its log")
        try:
            session = _client(endpoint)
        except zenoh.ZError:
            time.sleep(0.1)
            continue
        if list(session.liveliness().get(wire.daemon_key("demo"), timeout=1.0)):
            return session
        session.close()
    raise RuntimeError("the daemon did not come up in time")


def _start_web(
    endpoint: str, listen: str, out: Path, env: dict, deadline: float
) -> tuple[subprocess.Popen, str]:
    """``loopwatch web`` on ``listen``, its log in ``out``; returns it and the address it serves."""
    with open(out / "web.log", "w") as log:  # the child keeps its own descriptor
        web = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "loopwatch.commands.cli",
                "web",
                "--connect",
                endpoint,
                "--listen",
                listen,
                "--refresh",
                "2",
            ],
            stdout=subprocess.PIPE,
            stderr=log,
            text=True,
            env=env,
        )
    first: list[str] = []
    reader = threading.Thread(target=lambda: first.append(web.stdout.readline()), daemon=True)
    reader.start()
    reader.join(max(1.0, min(30.0, deadline - time.monotonic())))
    line = first[0] if first else ""
    if "serving " not in line:
        _stop(web)
        raise RuntimeError(f"loopwatch web did not start (see {out / 'web.log'})")
    threading.Thread(target=_relay, args=(web, "[web] "), daemon=True).start()
    return web, line.split("serving ", 1)[1].split()[0]


def _relay(proc: subprocess.Popen, prefix: str) -> None:
    for line in proc.stdout:
        print(prefix + line.rstrip(), flush=True)


def _statuses(session: zenoh.Session) -> list[dict]:
    out = []
    for reply in session.get(wire.ALL_STATUS, timeout=5.0):
        if reply.ok is not None:
            out.append(msgpack.unpackb(reply.ok.payload.to_bytes()))
    return sorted(out, key=lambda s: s["rank"])


def _summary(statuses: list[dict], alarms: list[dict]) -> None:
    _say("")
    _say(
        f"{'rank':>4}  {'loop':<16} {'state':<11} {'samples':>7} {'tested':>7} {'raised':>6}  "
        f"{'statistic':>10}  {'band':<18} {'sigma_w2':>9} {'alpha':>9} {'lambda':>7}"
    )
    for s in statuses:
        p, th = s["params"], s["params"].get("thresholds", {})
        band = f"[{th['lower']:.0f}, {th['upper']:.0f}]" if th else "-"
        stat = f"{s['statistic']:.1f}" if s["statistic"] is not None else "-"
        raised = sum(1 for a in alarms if a["loop"] == s["loop"] and a["kind"] == "raised")
        _say(
            f"{s['rank']:>4}  {s['loop']:<16} {s['state']:<11} {s['counters']['samples']:>7} "
            f"{s['counters']['tested']:>7} {raised:>6}  {stat:>10}  {band:<18} "
            f"{p.get('sigma_w2', float('nan')):>9.2e} {p.get('alpha', float('nan')):>9.2e} "
            f"{p.get('lambda', float('nan')):>7.3f}"
        )
    _say("")


def _plot(faulty: dict, fault_at: float, raised: list[dict], path: Path) -> None:
    import numpy as np

    plt = pyplot()

    t = np.array(faulty["t"], float)
    s = np.array([np.nan if v is None else v for v in faulty["statistic"]], float)
    lo = np.array([np.nan if v is None else v for v in faulty["lower"]], float)
    hi = np.array([np.nan if v is None else v for v in faulty["upper"]], float)
    order = np.argsort(t, kind="stable")
    t, s, lo, hi = t[order], s[order], lo[order], hi[order]
    fig, ax = plt.subplots(figsize=(10, 4.5))
    ax.fill_between(t, lo, hi, color="tab:green", alpha=0.15, label="band of (11)")
    ax.plot(t, s, color="tab:blue", lw=1.2, label="statistic S(N), eq. (8)")
    ax.axvline(fault_at, color="tab:red", ls="--", lw=1, label="pole change injected")
    for a in raised[:1]:
        ax.axvline(a["t"], color="tab:orange", lw=1, label=f"alarm raised (t={a['t']:g} s)")
    ax.set_yscale("log")
    ax.set_xlabel("sample time t [s]")
    ax.set_ylabel("S(N)")
    ax.set_title(f"loopwatch demo: {FAULTY}")
    ax.legend(loc="upper left")
    save(fig, path, dpi=110)
