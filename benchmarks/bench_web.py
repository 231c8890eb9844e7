"""Web benchmark: ``loopwatch web`` watching a daemon with 10,000 loops.

Prints one JSON object on stdout (progress on stderr). Everything on 127.0.0.1, every part a
real process: ``loopwatch serve`` with ``--loops`` persisted baselines (bench_scale's), its
paced load generator at 1 sample/s per loop (so 10,000 stats messages/s come out of the
daemon), ``loopwatch web`` as a client of the daemon's router, and Debian's Chromium driven by
Playwright.

1. ``page``: the bad-actor page loaded in Chromium until its first 50 rows are drawn, median of
   ``--repeats`` loads, idle and while the stats flow; the same-run baseline is the same page
   filtered to one loop (the server still ranks all of them; the page draws one row). Also the
   JSON API (``/api/loops`` one page and all of it) and ``/metrics``: time and size.
2. ``cpu``: the web server's CPU time per wall second (1.0 = one core), median of 1-s slices
   under the stats load; the baseline is a bare Zenoh client that subscribes to the same stats
   and only decodes them, measured in the same slices.
3. ``alarm_latency``: ``--clients`` event-stream clients (one process) connected while the stats
   flow; ``--alarms`` alarm messages in the daemon's format are put on
   ``loopwatch/loops/<loop>/alarms`` (``sent``: the wall time of the put); the latency is from
   the put to each client's receipt of the ``alarm`` event, p50/p99 over every client and alarm.
   The baseline is a bare Zenoh subscriber in the same client process receiving the same puts.
   The alarms are put by this script, not raised by the daemon: a daemon's alarm and these are the
   same message on the same key, and the web server cannot tell them apart; fault-driven alarms
   at 10,000 loops would need hundreds of samples per loop to raise and clear.

``--quick`` runs a small version (a test keeps the script from rotting).
"""

from __future__ import annotations

import argparse
import http.client
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    die_with_parent,
    emit,
    environment,
    free_port,
    load_average,
    log,
    median,
    percentile,
    ratio,
    rounded,
    stop_process,
    wait_until,
)
from bench_scale import T0, Proc, generator, loop_id, serve, started, write_baselines  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
]


def _get(base: str, path: str, timeout: float = 60.0) -> tuple[float, int, bytes]:
    host, _, port = base.removeprefix("http://").rstrip("/").partition(":")
    conn = http.client.HTTPConnection(host, int(port), timeout=timeout)
    try:
        t0 = time.perf_counter()
        conn.request("GET", path)
        r = conn.getresponse()
        body = r.read()
        return time.perf_counter() - t0, r.status, body
    finally:
        conn.close()


# == the event-stream clients (--sse) ====================================================================


def sse_main(args) -> int:
    """``--clients`` event-stream clients of ``--url`` and one bare Zenoh subscriber to the alarms;
    prints ``ready`` once all are connected, then, at SIGTERM or after ``--alarms`` alarms reached
    every client, one JSON line of latencies (seconds)."""
    import signal

    import msgpack
    import zenoh
    from _common import client_config

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    latencies: list[float] = []
    to_web: list[float] = []  # the put to the web server's Zenoh callback (its "received")
    zenoh_latencies: list[float] = []
    lock = threading.Lock()
    connected = threading.Semaphore(0)
    host, _, port = args.url.removeprefix("http://").rstrip("/").partition(":")

    def client() -> None:
        conn = http.client.HTTPConnection(host, int(port), timeout=120)
        conn.request("GET", "/api/events")
        r = conn.getresponse()
        connected.release()
        event = None
        try:
            for raw in r:
                line = raw.decode()
                if line.startswith("event: "):
                    event = line[7:].strip()
                elif line.startswith("data: ") and event == "alarm":
                    now = time.time()
                    data = json.loads(line[6:])
                    if data.get("sent") is not None:
                        with lock:
                            latencies.append(now - data["sent"])
                            to_web.append(data["received"] - data["sent"])
                if stop.is_set():
                    return
        except (OSError, http.client.HTTPException, AttributeError):
            pass

    def on_alarm(sample) -> None:
        now = time.time()
        m = msgpack.unpackb(sample.payload.to_bytes())
        with lock:
            zenoh_latencies.append(now - m["sent"])

    session = zenoh.open(client_config(args.port))
    sub = session.declare_subscriber("loopwatch/loops/**/alarms", on_alarm)
    threads = [threading.Thread(target=client, daemon=True) for _ in range(args.clients)]
    for t in threads:
        t.start()
    for _ in threads:
        connected.acquire(timeout=30)
    time.sleep(0.5)  # the subscriber's declaration reaches the router
    print("ready", flush=True)
    want = args.clients * args.alarms
    while not stop.wait(0.2):
        with lock:
            if len(latencies) >= want and len(zenoh_latencies) >= args.alarms:
                break
    sub.undeclare()
    session.close()
    with lock:
        print(
            json.dumps({"sse": latencies, "to_web": to_web, "zenoh": zenoh_latencies}), flush=True
        )
    return 0


# == the baseline subscriber (--raw-stats) =================================================================


def raw_stats_main(args) -> int:
    """A bare Zenoh client on ``loopwatch/loops/**/stats`` that decodes every message and keeps
    nothing: the floor of what receiving the daemon's stats costs in Python."""
    import signal

    import msgpack
    import zenoh
    from _common import client_config

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    count = [0]
    unpackb = msgpack.unpackb

    def on_stats(sample) -> None:
        unpackb(sample.payload.to_bytes())
        count[0] += 1

    session = zenoh.open(client_config(args.port))
    sub = session.declare_subscriber("loopwatch/loops/**/stats", on_stats)
    print("ready", flush=True)
    try:
        while not stop.wait(0.2):
            pass
    finally:
        sub.undeclare()
        session.close()
        print(json.dumps({"received": count[0]}), flush=True)
    return 0


# == the measurements ==================================================================================


def start_web(tmp: Path, port: int, refresh: float) -> tuple[Proc, str]:
    web = Proc(
        [
            sys.executable,
            "-m",
            "loopwatch.commands.cli",
            "web",
            "--connect",
            f"tcp/127.0.0.1:{port}",
            "--listen",
            "127.0.0.1:0",
            "--refresh",
            str(refresh),
        ],
        tmp / "web.log",
        stdout=subprocess.PIPE,
    )
    line = web.proc.stdout.readline().decode()
    if "serving " not in line:
        raise RuntimeError("loopwatch web did not start:\n" + web.log_path.read_text()[-2000:])
    return web, line.split("serving ", 1)[1].split()[0].rstrip("/")


def page_loads(base: str, tmp: Path, repeats: int, query: str, rows: int) -> dict:
    """Seconds from navigation to the page's first ``rows`` rows drawn, in Chromium."""
    from playwright.sync_api import sync_playwright

    times, dom = [], None
    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(tmp / f"profile-{len(query)}-{time.time_ns()}"),
            executable_path=CHROMIUM,
            headless=True,
            args=FLAGS,
        )
        try:
            for _ in range(repeats):
                page = context.new_page()
                t0 = time.perf_counter()
                page.goto(base + "/" + query)
                page.wait_for_function(
                    f"document.querySelectorAll('#loops tbody tr').length === {rows}",
                    timeout=30_000,
                )
                times.append(time.perf_counter() - t0)
                dom = page.evaluate("document.getElementsByTagName('*').length")
                page.close()
        finally:
            context.close()
    return {
        "median_s": rounded(median(times)),
        "first_s": rounded(times[0]),
        "all_s": [rounded(t) for t in times],
        "dom_elements": dom,
    }


def api_timings(base: str, repeats: int) -> dict:
    page = [_get(base, "/api/loops?limit=50")[0] for _ in range(repeats)]
    full = [_get(base, "/api/loops") for _ in range(3)]
    metrics = [_get(base, "/metrics") for _ in range(3)]
    return {
        "loops_page_50_median_s": rounded(median(page)),
        "loops_all_median_s": rounded(median([t for t, _, _ in full])),
        "loops_all_mb": rounded(len(full[0][2]) / 1e6),
        "metrics_median_s": rounded(median([t for t, _, _ in metrics])),
        "metrics_mb": rounded(len(metrics[0][2]) / 1e6),
        "metrics_lines": metrics[0][2].count(b"\n"),
    }


def cpu_slices(procs: dict[str, Proc], seconds: float, stop_early=None) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {k: [] for k in procs}
    last = None
    end = time.monotonic() + seconds
    while time.monotonic() < end and not (stop_early and stop_early()):
        now = time.monotonic()
        cpu = {k: p.cpu_s() for k, p in procs.items()}
        if last is not None:
            for k in procs:
                out[k].append((cpu[k] - last[1][k]) / (now - last[0]))
        last = (now, cpu)
        time.sleep(1.0)
    return out


def alarm_latency(base: str, port: int, tmp: Path, clients: int, alarms: int, loops: int) -> dict:
    import msgpack
    import zenoh
    from _common import client_config

    sse = subprocess.Popen(
        [
            sys.executable,
            __file__,
            "--sse",
            "--url",
            base,
            "--port",
            str(port),
            "--clients",
            str(clients),
            "--alarms",
            str(alarms),
        ],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        text=True,
        preexec_fn=die_with_parent,
    )
    try:
        if sse.stdout.readline().strip() != "ready":
            raise RuntimeError("the event-stream clients did not connect")
        session = zenoh.open(client_config(port))
        try:
            time.sleep(0.5)
            for k in range(alarms):
                loop = loop_id((k * 7919) % loops)
                message = {
                    "loop": loop,
                    "event_id": f"{loop}#{k + 1}",
                    "kind": "raised",
                    "test": "variance",
                    "t": T0 + k,
                    "statistic": 900.0,
                    "lower": 440.0,
                    "upper": 565.0,
                    "daemon": "one",
                    "sent": time.time(),
                }
                session.put(
                    f"loopwatch/loops/{loop}/alarms",
                    msgpack.packb(message),
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
                time.sleep(0.1)
        finally:
            session.close()
        out = sse.communicate(timeout=60)[0]
    finally:
        stop_process(sse)
    got = json.loads(out.strip().splitlines()[-1])
    s, z = got["sse"], got["zenoh"]
    return {
        "clients": clients,
        "alarms": alarms,
        "received": len(s),
        "expected": clients * alarms,
        "p50_ms": rounded(percentile(s, 50) * 1e3),
        "p99_ms": rounded(percentile(s, 99) * 1e3),
        "max_ms": rounded(max(s) * 1e3),
        "target_p99_ms": 500,
        "put_to_web_callback": {
            "p50_ms": rounded(percentile(got["to_web"], 50) * 1e3),
            "p99_ms": rounded(percentile(got["to_web"], 99) * 1e3),
        },
        "meets_target": percentile(s, 99) < 0.5,
        "zenoh_baseline": {
            "p50_ms": rounded(percentile(z, 50) * 1e3),
            "p99_ms": rounded(percentile(z, 99) * 1e3),
            "received": len(z),
        },
        "p99_ratio_to_zenoh": rounded(ratio(percentile(s, 99), percentile(z, 99))),
    }


def run(
    tmp: Path, loops: int, seconds: float, clients: int, alarms: int, repeats: int, refresh: float
) -> dict:
    log(f"writing {loops} baselines")
    registry = write_baselines(tmp / "plant", loops, 500)
    port = free_port()
    d = serve(tmp, "one", registry, tmp / "plant", "--listen", f"tcp/127.0.0.1:{port}", workers=2)
    web = raw = gen = None
    try:
        started(d, 600)
        log("daemon up; starting loopwatch web")
        web, base = start_web(tmp, port, refresh)
        if not wait_until(
            lambda: json.loads(_get(base, "/api/info")[2])["summary"]["loops"] >= loops,
            timeout=120,
            interval=0.5,
        ):
            raise RuntimeError("loopwatch web did not learn every loop")
        rss_idle = web.rss_kb()
        log("idle: page loads and the API")
        idle = {
            "page": page_loads(base, tmp, repeats, "", 50),
            "baseline_one_loop_page": page_loads(base, tmp, repeats, f"?area={loop_id(0)}", 1),
            "api": api_timings(base, 10),
        }
        raw = Proc(
            [sys.executable, __file__, "--raw-stats", "--port", str(port)],
            tmp / "raw.log",
            stdout=subprocess.PIPE,
        )
        if raw.proc.stdout.readline().strip() != b"ready":
            raise RuntimeError("the baseline subscriber did not start")
        log(f"load: {loops} loops at 1 sample/s for {seconds:.0f} s")
        gen = generator(port, loops, seconds=seconds, rate=1.0, t0=T0)
        time.sleep(min(5.0, seconds / 5))
        cpu = cpu_slices({"web": web, "raw": raw}, seconds * 0.3)
        log("load: page loads while the stats flow")
        loaded_page = page_loads(base, tmp, repeats, "", 50)
        log(f"load: {clients} event-stream clients, {alarms} alarms")
        latency = alarm_latency(base, port, tmp, clients, alarms, loops)
        cpu_sse = cpu_slices(
            {"web": web, "raw": raw}, 5.0, stop_early=lambda: gen.poll() is not None
        )
        rss_load = web.rss_kb()
        gen.wait(timeout=seconds * 3 + 60)
        stats_seen = json.loads(_get(base, "/api/info")[2])["summary"]
    finally:
        for p in (gen,):
            if p is not None:
                stop_process(p)
        for p in (raw, web, d):
            if p is not None:
                p.stop()
    web_cpu, raw_cpu = median(cpu["web"]), median(cpu["raw"])
    return {
        "loops": loops,
        "seconds": seconds,
        "refresh_s": refresh,
        "page": {
            "idle": idle["page"],
            "under_load": loaded_page,
            "baseline_one_loop_page_idle": idle["baseline_one_loop_page"],
            "ratio_to_one_loop_page": rounded(
                ratio(idle["page"]["median_s"], idle["baseline_one_loop_page"]["median_s"])
            ),
            "target_s": 1.0,
            "meets_target": max(idle["page"]["median_s"], loaded_page["median_s"]) < 1.0,
        },
        "api_idle": idle["api"],
        "cpu": {
            "web_share": rounded(web_cpu),
            "web_slices": [rounded(x) for x in cpu["web"]],
            "web_share_with_event_clients": rounded(median(cpu_sse["web"]))
            if cpu_sse["web"]
            else None,
            "raw_subscriber_share": rounded(raw_cpu),
            "ratio_to_raw_subscriber": rounded(ratio(web_cpu, raw_cpu)),
            "rss_idle_mb": rounded(rss_idle / 1024),
            "rss_load_mb": rounded(rss_load / 1024),
        },
        "alarm_latency": latency,
        "summary_at_end": stats_seen,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="a small, rough run (about a minute)")
    p.add_argument("--loops", type=int, help="loops on the daemon (default 10000, quick 300)")
    p.add_argument("--seconds", type=float, help="seconds of 1 Hz load (default 60, quick 25)")
    p.add_argument("--clients", type=int, default=20, help="event-stream clients (default 20)")
    p.add_argument("--alarms", type=int, help="alarms put (default 200, quick 30)")
    p.add_argument("--repeats", type=int, help="page loads per figure (default 5, quick 2)")
    p.add_argument("--refresh", type=float, default=5.0, help="loopwatch web --refresh (default 5)")
    p.add_argument("--sse", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--raw-stats", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--url", help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.sse:
        return sse_main(args)
    if args.raw_stats:
        return raw_stats_main(args)
    q = args.quick
    args.alarms = args.alarms or (30 if q else 200)
    result = {"benchmark": "web", "quick": q, "environment": environment()}
    with tempfile.TemporaryDirectory(prefix="loopwatch-web-") as d:
        result["web"] = run(
            Path(d),
            args.loops or (300 if q else 10_000),
            args.seconds or (25.0 if q else 60.0),
            args.clients,
            args.alarms,
            args.repeats or (2 if q else 5),
            args.refresh,
        )
    result["environment"]["loadavg_end"] = load_average()
    emit(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
