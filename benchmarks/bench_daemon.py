"""Benchmark of the daemon over Zenoh on loopback: ingest, latency and hot registration.

Targets (from the issue, for this 2-core machine):

* single-sample messages ingested: at least 100k messages/s;
* batched samples ingested: at least 2M samples/s;
* latency from a sample published to its stats received, at a paced 10k messages/s: p99 at
  most 2 ms;
* 1,000 loops hot-registered over Zenoh (``loopwatch/registry/<loop>`` puts) in at most 2 s.

Three processes, all on 127.0.0.1:

* the daemon, ``python -m loopwatch.commands.cli serve ... --listen tcp/127.0.0.1:PORT`` (it embeds a
  router), with a registry file of four loops that the run first trains;
* the load generator, this script with ``--worker``, a zenoh client that publishes msgpack
  samples with congestion control BLOCK (``put``'s default is DROP) and reports its send times;
* this script, a zenoh client that counts the stats messages, queries the daemon's status
  counters and computes the figures.

The baselines come from the same run and the same topology, on a fourth process (this script
with ``--raw-router``): a plain Python zenoh router whose subscriber only counts (the raw
single-message rate) or republishes each message on another key (the ``echo`` floor of any
Python daemon that receives and publishes per message, and the raw round latency). Repeats of
the baselines and of the daemon alternate, so that the noise of a shared machine hits both.

    python benchmarks/bench_daemon.py            # ~2 min
    python benchmarks/bench_daemon.py --quick    # ~20 s smoke run
    python benchmarks/bench_daemon.py --assess   # the same with the online assessments on

``--assess`` turns on every benchmarked loop's online assessments (``assess: {enabled: true}``,
the default horizon and refresh): each sample is also copied into the assessments' ring, and the
daemon's assessing thread computes them off the sample path while the load runs.

Prints one JSON object on stdout; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import (  # noqa: E402
    client_config,
    die_with_parent,
    emit,
    environment,
    free_port,
    load_average,
    log,
    median,
    package_version,
    percentile,
    ratio,
    router_config,
    stop_process,
    wait_until,
)

from loopwatch.sim.plants import PAPER_MODEL  # noqa: E402

TARGETS = {
    "single_msgs_per_s": 100_000.0,
    "batched_samples_per_s": 2_000_000.0,
    "latency_p99_ms": 2.0,
    "hot_registration_s": 2.0,
}
MODEL = PAPER_MODEL  # the paper's model (13)
TRAINING = 3000
LOOPS = 4
DAEMON_ID = "bench"
RAW_IN, ECHO_IN, ECHO_OUT, RAW_STATS = (
    "bench/raw/in",
    "bench/echo/in",
    "bench/echo/out",
    "bench/raw/stats",
)


def loop_id(i: int) -> str:
    return f"bench/l{i}"


def samples_key(i: int) -> str:
    return f"bench/plant/l{i}"


#: the registry's test entry; ``--method cusum`` replaces it with ``{"method": "cusum"}`` and
#: the model with the orders of the DC motor's process (12) (cusum identifies its own)
WINDOW_TEST: dict = {"window": 500, "level": 0.001}
TEST: dict = WINDOW_TEST
CUSUM_MODEL = {"na": 2, "nb": 2, "nk": 3}


def use_method(method: str) -> None:
    """The registry entries' test method, ``window`` or ``cusum``, and its training length."""
    global TEST, TRAINING
    TEST = {"method": "cusum"} if method == "cusum" else WINDOW_TEST
    # 3,000 samples of this plant hold too few of the cusum variance increase's excursions
    # (docs/method.md, "Slow load disturbances"): its loops would train on to 6,000
    TRAINING = 6000 if method == "cusum" else 3000


def loop_entry(samples: str, assess: bool = False) -> dict:
    entry = {
        "samples": samples,
        "model": CUSUM_MODEL if TEST.get("method") == "cusum" else MODEL,
        "undermodelling": {"lags": 20},
        "training": {"samples": TRAINING},
        "test": TEST,
    }
    if assess:
        entry["assess"] = {"enabled": True}
    return entry


# == the load generator (--worker) ====================================================================


class SyntheticPlant:
    """Stationary data of the DC motor's process (12) under a square-wave input with dither,
    vectorised and continuing across calls, so that the loop's detector sees one unbroken
    trajectory (a jump between repeats could raise an alarm, and an alarm writes state)."""

    A = [1.0, -1.7558, 0.7923]
    DT = 0.01
    B = [0.0, 0.0, 0.0, 0.059, -0.0272]

    def __init__(self, seed: int):
        import numpy as np
        from scipy.signal import lfilter_zi

        self.np = np
        self.rng = np.random.default_rng(seed)
        self.k = 0
        self.zi = lfilter_zi(self.B, self.A) * 0.75

    def run(self, n: int):
        from scipy.signal import lfilter

        np = self.np
        k = np.arange(self.k, self.k + n)
        u = (
            0.75
            + 0.25 * np.sign(np.sin(2 * np.pi * (k + 0.5) / 400))
            + self.rng.normal(0.0, 0.05, n)
        )
        x, self.zi = lfilter(self.B, self.A, u, zi=self.zi)
        y = x + self.rng.normal(0.0, 0.01, n)
        self.k += n
        return (k * self.DT).tolist(), u.tolist(), y.tolist()


def worker_main() -> int:
    """Read one JSON command a line on stdin, answer one JSON line on stdout."""
    import msgpack
    import zenoh

    packb = msgpack.Packer(use_bin_type=True).pack
    sessions: dict[int, zenoh.Session] = {}
    publishers: dict[tuple[int, str], zenoh.Publisher] = {}
    plants: dict[str, SyntheticPlant] = {}

    def session(port: int):
        if port not in sessions:
            sessions[port] = zenoh.open(client_config(port))
        return sessions[port]

    def publisher(port: int, key: str):
        if (port, key) not in publishers:
            publishers[port, key] = session(port).declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
        return publishers[port, key]

    def publish(cmd: dict) -> dict:
        port, keys, n, batch = (
            cmd["port"],
            cmd["keys"],
            int(cmd["messages"]),
            int(cmd.get("batch", 1)),
        )
        rate = cmd.get("rate")
        pubs = [publisher(port, k) for k in keys]
        if not wait_until(
            lambda: all(p.matching_status.matching for p in pubs), timeout=10.0, interval=0.02
        ):
            return {"ok": False, "error": f"no subscriber matched {keys} within 10 s"}
        prep = time.perf_counter()
        # message i of the run goes to keys[i % len(keys)]; t is the plant's own sample time, which
        # goes on across runs (a daemon may check that sample times advance evenly), so message i
        # of a one-key run has t = t_first + i * DT: that matches stats to send times
        data = {}
        for j, key in enumerate(keys):
            m = len(range(j, n, len(keys)))
            if key not in plants:
                plants[key] = SyntheticPlant(seed=len(plants) + 1)
            data[key] = plants[key].run(m * batch)
        puts, payloads = [], []
        for i in range(n):
            key = keys[i % len(keys)]
            t, u, y = data[key]
            a = (i // len(keys)) * batch
            if batch == 1:
                msg = {"t": t[a], "u": u[a], "y": y[a]}
            else:
                msg = {"t": t[a : a + batch], "u": u[a : a + batch], "y": y[a : a + batch]}
            puts.append(pubs[i % len(keys)].put)
            payloads.append(packb(msg))
        prep = time.perf_counter() - prep
        send_ns = None
        if rate:
            period = 1e9 / float(rate)
            send_ns = [0] * n
            clock, sleep = time.perf_counter_ns, time.sleep
            start = clock() + 2_000_000
            for i in range(n):
                due = start + int(i * period)
                now = clock()
                if (
                    due > now
                ):  # sleep, never spin: a spinning publisher would take a core from the daemon
                    sleep((due - now) * 1e-9)
                send_ns[i] = clock()
                puts[i](payloads[i])
            t_first, t_last = send_ns[0], clock()
        else:
            t_first = time.perf_counter_ns()
            for put, p in zip(puts, payloads):
                put(p)
            t_last = time.perf_counter_ns()
        return {
            "ok": True,
            "t_first_ns": t_first,
            "t_last_ns": t_last,
            "messages": n,
            "samples": n * batch,
            "sample_t_first": data[keys[0]][0][0],
            "payload_bytes": len(payloads[0]),
            "prepare_s": prep,
            "send_ns": send_ns,
        }

    try:
        for line in sys.stdin:
            cmd = json.loads(line)
            if cmd.get("op") == "close":
                break
            try:
                res = publish(cmd)
            except Exception as exc:  # answer, so that the parent never waits for nothing
                res = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
            sys.stdout.write(json.dumps(res) + "\n")
            sys.stdout.flush()
    finally:
        for p in publishers.values():
            p.undeclare()
        for s in sessions.values():
            s.close()
    return 0


# == the baseline router (--raw-router) ==================================================================


def raw_router_main(port: int) -> int:
    """A plain zenoh router: counts RAW_IN, republishes ECHO_IN on ECHO_OUT, reports counts."""
    import zenoh

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    s = zenoh.open(router_config(port))
    counts = [0, 0]  # messages, perf_counter_ns of the last one
    clock = time.perf_counter_ns

    def on_raw(sample):
        counts[0] += 1
        counts[1] = clock()

    echo = s.declare_publisher(ECHO_OUT)
    echo_put = echo.put

    def on_echo(sample):
        # what a daemon does at the least: take the bytes, publish bytes
        echo_put(sample.payload.to_bytes())

    def on_query(query):
        query.reply(RAW_STATS, json.dumps({"messages": counts[0], "last_ns": counts[1]}))

    entities = [
        s.declare_subscriber(RAW_IN, on_raw),
        s.declare_subscriber(ECHO_IN, on_echo),
        s.declare_queryable(RAW_STATS, on_query),
        echo,
    ]
    try:
        stop.wait()
    finally:
        for e in entities:
            e.undeclare()
        s.close()
    return 0


# == the measuring process =====================================================================================


class Tap:
    """A subscriber callback that counts messages and, when asked, keeps them with their arrival
    time (decoded later, so that the callback stays light)."""

    def __init__(self):
        self.reset()

    def reset(self, record: bool = False):
        self.n, self.last, self.record, self.items = 0, 0, record, []

    def __call__(self, sample):
        now = time.perf_counter_ns()
        if self.record:
            self.items.append((sample.payload.to_bytes(), now))
        self.n += 1
        self.last = now


class Worker:
    """The load generator process, driven by JSON lines."""

    def __init__(self, stderr):
        self.proc = subprocess.Popen(
            [sys.executable, os.path.abspath(__file__), "--worker"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=stderr,
            text=True,
            bufsize=1,
            preexec_fn=die_with_parent,
        )
        self.lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.put(line)
        self.lines.put(None)

    def call(self, cmd: dict, timeout: float = 120.0) -> dict:
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        try:
            line = self.lines.get(timeout=timeout)
        except queue.Empty:
            raise RuntimeError(f"load generator did not answer within {timeout} s") from None
        if line is None:
            raise RuntimeError(f"load generator exited (code {self.proc.poll()})")
        res = json.loads(line)
        if not res.get("ok"):
            raise RuntimeError(f"load generator: {res.get('error')}")
        return res

    def close(self):
        try:
            if self.proc.poll() is None:
                self.proc.stdin.write(json.dumps({"op": "close"}) + "\n")
                self.proc.stdin.flush()
                self.proc.wait(timeout=10)
        except Exception:
            pass
        stop_process(self.proc)


def wait_count(counter, expected: int, timeout: float, idle: float = 3.0) -> int:
    """Wait until ``counter()`` reaches ``expected``, or stops growing for ``idle`` s, or
    ``timeout`` s have passed; returns the last count."""
    deadline = time.monotonic() + timeout
    last, last_change = counter(), time.monotonic()
    while last < expected:
        time.sleep(0.005)
        now, n = time.monotonic(), counter()
        if n != last:
            last, last_change = n, now
        elif now - last_change > idle or now > deadline:
            break
    return last


class Bench:
    def __init__(self, args, tmp: str):
        self.args = args
        self.tmp = tmp
        self.procs: list[subprocess.Popen] = []
        self.sessions = []
        self.entities = []
        self.worker: Worker | None = None
        self.daemon = self.daemon_err = None
        self.daemon_log = os.path.join(tmp, "daemon.log")
        self.logs = open(os.path.join(tmp, "processes.log"), "w")

    # -- set-up --------------------------------------------------------------------------------

    def start(self):
        import zenoh

        self.zenoh = zenoh
        self.dport, self.rport = free_port(), free_port()
        registry = os.path.join(self.tmp, "registry.yaml")
        with open(registry, "w") as f:  # JSON is YAML
            json.dump(
                {
                    "loops": [
                        {"id": loop_id(i), **loop_entry(samples_key(i), self.args.assess)}
                        for i in range(LOOPS)
                    ]
                },
                f,
            )
        daemon_err = self.daemon_err = open(self.daemon_log, "w")
        log(
            f"starting the daemon on tcp/127.0.0.1:{self.dport} and the baseline router on {self.rport}"
        )
        self.daemon = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "loopwatch.commands.cli",
                "serve",
                "--registry",
                registry,
                "--state-dir",
                os.path.join(self.tmp, "state"),
                "--listen",
                f"tcp/127.0.0.1:{self.dport}",
                "--daemon-id",
                DAEMON_ID,
            ],
            stdout=daemon_err,
            stderr=daemon_err,
            stdin=subprocess.DEVNULL,
            preexec_fn=die_with_parent,
        )
        self.procs.append(self.daemon)
        self.raw = subprocess.Popen(
            [sys.executable, os.path.abspath(__file__), "--raw-router", "--port", str(self.rport)],
            stdout=self.logs,
            stderr=self.logs,
            stdin=subprocess.DEVNULL,
            preexec_fn=die_with_parent,
        )
        self.procs.append(self.raw)
        self.worker = Worker(self.logs)
        self.procs.append(self.worker.proc)
        # our own sessions, as clients; a router that is not up yet is retried by zenoh
        self.ds = self.open_client(self.dport)
        self.rs = self.open_client(self.rport)
        if not wait_until(lambda: self._daemon_up(), timeout=60, interval=0.2):
            raise RuntimeError(
                "the daemon did not answer its status query within 60 s:\n" + self.daemon_tail()
            )
        if not wait_until(lambda: self.raw_stats() is not None, timeout=30, interval=0.2):
            raise RuntimeError("the baseline router did not come up within 30 s")
        self.stats = [Tap() for _ in range(LOOPS)]
        self.alarms = Tap()
        self.echo = Tap()
        for i, tap in enumerate(self.stats):
            self.entities.append(
                self.ds.declare_subscriber(f"loopwatch/loops/{loop_id(i)}/stats", tap)
            )
        self.entities.append(
            self.ds.declare_subscriber("loopwatch/loops/bench/**/alarms", self.alarms)
        )
        self.entities.append(self.rs.declare_subscriber(ECHO_OUT, self.echo))

    def open_client(self, port: int):
        conf = client_config(port)
        conf.insert_json5("connect/timeout_ms", "30000")
        s = self.zenoh.open(conf)
        self.sessions.append(s)
        return s

    def _daemon_up(self) -> bool:
        if self.daemon.poll() is not None:
            raise RuntimeError(
                f"the daemon exited with code {self.daemon.returncode}:\n" + self.daemon_tail()
            )
        return bool(self.query(self.ds, f"loopwatch/daemons/{DAEMON_ID}/status", timeout=1.0))

    def daemon_tail(self, n: int = 20) -> str:
        try:
            with open(self.daemon_log) as f:
                return "".join(f.readlines()[-n:])
        except OSError:
            return ""

    def query(self, session, selector: str, timeout: float = 5.0) -> list:
        import msgpack

        out = []
        for reply in session.get(selector, timeout=timeout):
            if reply.ok is not None:
                data = reply.ok.payload.to_bytes()
                try:
                    out.append(msgpack.unpackb(data, raw=False))
                except Exception:
                    out.append(json.loads(data))
        return out

    def status(self, i: int) -> dict:
        replies = self.query(self.ds, f"loopwatch/status/{loop_id(i)}")
        if not replies:
            raise RuntimeError(f"no status reply for {loop_id(i)}")
        return replies[0]

    def tested(self, loops) -> int:
        return sum(self.status(i)["counters"]["tested"] for i in loops)

    def raw_stats(self):
        replies = self.query(self.rs, RAW_STATS, timeout=2.0)
        return replies[0] if replies else None

    def stop(self):
        for e in self.entities:
            try:
                e.undeclare()
            except Exception:
                pass
        for s in self.sessions:
            try:
                s.close()
            except Exception:
                pass
        if self.worker is not None:
            self.worker.close()
        for p in self.procs[::-1]:
            # the daemon flushes every loop's state on SIGTERM; 1,000 loops take a while
            stop_process(p, timeout=30.0 if p is self.daemon else 10.0)
        self.logs.close()
        if self.daemon_err is not None:
            self.daemon_err.close()

    # -- the experiments ---------------------------------------------------------------------------

    def train(self):
        batch = 500
        per_loop = TRAINING // batch + 1
        log(f"training {LOOPS} loops ({TRAINING} samples each, in batches of {batch})")
        self.worker.call(
            {
                "op": "publish",
                "port": self.dport,
                "keys": [samples_key(i) for i in range(LOOPS)],
                "messages": per_loop * LOOPS,
                "batch": batch,
            }
        )

        def all_monitoring():
            try:
                states = [self.status(i)["state"] for i in range(LOOPS)]
            except RuntimeError:  # no status reply while the daemon fits, on a loaded machine
                return False
            if "failed" in states:
                raise RuntimeError(
                    f"training failed: {[self.status(i).get('reason') for i in range(LOOPS)]}"
                )
            return all(s in ("monitoring", "alarm") for s in states)

        if not wait_until(all_monitoring, timeout=60, interval=0.1):
            raise RuntimeError(
                "the loops did not reach monitoring within 60 s:\n" + self.daemon_tail()
            )

    def run_daemon(self, loops: list[int], messages: int, batch: int = 1) -> dict:
        """Publish to the loops (round robin), count their stats, check the tested counters."""
        taps = [self.stats[i] for i in loops]
        for t in taps:
            t.reset()
        before = self.tested(loops)
        res = self.worker.call(
            {
                "op": "publish",
                "port": self.dport,
                "keys": [samples_key(i) for i in loops],
                "messages": messages,
                "batch": batch,
            }
        )
        # done when every stats message is in and the daemon's own counter has every sample, or
        # when neither has moved for a second: a stats publisher with congestion control DROP
        # (zenoh's default, which the daemon once used) can lose some, and a daemon may send one
        # stats message for several samples or leave some samples untested
        deadline = time.monotonic() + 120.0
        moved, seen, tested, next_query = time.monotonic(), None, before, 0.0
        while True:
            now = time.monotonic()
            got = sum(t.n for t in taps)
            if now >= next_query or got >= messages:
                tested, next_query = self.tested(loops), now + 0.1
            if (got >= messages and tested - before >= res["samples"]) or now > deadline:
                break
            if (got, tested) != seen:
                seen, moved = (got, tested), now
            elif now - moved > 1.0:
                break
            time.sleep(0.005)
        last = max(t.last for t in taps)
        seconds = (last - res["t_first_ns"]) * 1e-9
        return {
            "messages": messages,
            "samples": res["samples"],
            "seconds": seconds,
            "messages_per_s": messages / seconds,
            "samples_per_s": res["samples"] / seconds,
            "publisher_messages_per_s": messages
            / max((res["t_last_ns"] - res["t_first_ns"]) * 1e-9, 1e-9),
            "stats_received": got,
            "tested": tested - before,
            "complete": tested - before == res["samples"],
            "payload_bytes": res["payload_bytes"],
        }

    def run_raw(self, messages: int) -> dict:
        before = self.raw_stats()["messages"]
        res = self.worker.call(
            {"op": "publish", "port": self.rport, "keys": [RAW_IN], "messages": messages}
        )
        deadline = time.monotonic() + 60.0
        while (st := self.raw_stats())[
            "messages"
        ] - before < messages and time.monotonic() < deadline:
            time.sleep(0.01)
        seconds = (st["last_ns"] - res["t_first_ns"]) * 1e-9
        got = st["messages"] - before
        return {
            "messages": messages,
            "received": got,
            "complete": got == messages,
            "seconds": seconds,
            "messages_per_s": got / seconds,
            "payload_bytes": res["payload_bytes"],
        }

    def run_echo(self, messages: int) -> dict:
        self.echo.reset()
        res = self.worker.call(
            {"op": "publish", "port": self.rport, "keys": [ECHO_IN], "messages": messages}
        )
        got = wait_count(lambda: self.echo.n, messages, timeout=60, idle=1.0)
        seconds = (self.echo.last - res["t_first_ns"]) * 1e-9
        return {
            "messages": messages,
            "received": got,
            "complete": got == messages,
            "seconds": seconds,
            "messages_per_s": got / seconds,
        }

    def run_latency(self, which: str, rate: float, seconds: float) -> dict:
        import msgpack

        n = int(rate * seconds)
        if which == "daemon":
            tap, port, key = self.stats[0], self.dport, samples_key(0)
        else:
            tap, port, key = self.echo, self.rport, ECHO_IN
        tap.reset(record=True)
        alarms_before = self.alarms.n
        res = self.worker.call(
            {
                "op": "publish",
                "port": port,
                "keys": [key],
                "messages": n,
                "rate": rate,
            },
            timeout=seconds * 3 + 60,
        )
        wait_count(lambda: tap.n, n, timeout=30, idle=1.0)
        items, tap.items, tap.record = tap.items, [], False
        send, t0 = res["send_ns"], res["sample_t_first"]
        lat = []
        for payload, at in items:
            t = msgpack.unpackb(payload, raw=False)["t"]
            # one stats message per sample, or one for several (t is then an array)
            for tk in t if isinstance(t, list) else [t]:
                seq = round((tk - t0) / SyntheticPlant.DT)
                if 0 <= seq < n:
                    lat.append((at - send[seq]) * 1e-3)
        achieved = n / max((res["t_last_ns"] - res["t_first_ns"]) * 1e-9, 1e-9)
        return {
            "messages": n,
            "received": len(lat),
            "rate_achieved": achieved,
            "p50_us": percentile(lat, 50),
            "p90_us": percentile(lat, 90),
            "p99_us": percentile(lat, 99),
            "p999_us": percentile(lat, 99.9),
            "max_us": max(lat) if lat else None,
            "alarms_during": self.alarms.n - alarms_before,
            "_lat": lat,
        }

    def hot_registration(self, n: int, timeout: float) -> dict:
        import msgpack

        lock = threading.Lock()
        seen = {"registered": 0, "other": 0, "last": 0, "first_other": None, "times": []}

        def on_event(sample):
            now = time.perf_counter_ns()
            ev = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
            with lock:
                if ev.get("event") == "registered":
                    seen["registered"] += 1
                    seen["last"] = now
                    seen["times"].append(now)
                else:
                    seen["other"] += 1
                    seen["first_other"] = seen["first_other"] or ev

        sub = self.ds.declare_subscriber("loopwatch/loops/bench/hot/**/events", on_event)
        time.sleep(0.3)  # let the subscription reach the router
        entries = [
            (
                f"loopwatch/registry/bench/hot/h{i:04d}",
                json.dumps(loop_entry(f"bench/plant/hot/h{i:04d}")),
            )
            for i in range(n)
        ]
        block = self.zenoh.CongestionControl.BLOCK
        put = self.ds.put
        log(f"hot registration of {n} loops")
        t0 = time.perf_counter_ns()
        for key, text in entries:
            put(key, text, congestion_control=block)
        t_puts = time.perf_counter_ns()
        got = wait_count(lambda: seen["registered"] + seen["other"], n, timeout=timeout, idle=10.0)
        t_events = seen["last"]
        sub.undeclare()
        # and the status view: how many of the loops a status query returns, and how long it takes
        q0 = time.perf_counter()
        replies = self.query(self.ds, "loopwatch/status/bench/hot/**", timeout=20.0)
        q1 = time.perf_counter()
        times = sorted(seen["times"])
        out = {
            "loops": n,
            "registered_events": seen["registered"],
            "other_events": seen["other"],
            "first_other_event": seen["first_other"],
            "puts_seconds": (t_puts - t0) * 1e-9,
            "seconds": (t_events - t0) * 1e-9 if got >= n and seen["registered"] == n else None,
            "seconds_to_last_event_seen": (t_events - t0) * 1e-9 if t_events else None,
            "status_replies": len(replies),
            "status_query_seconds": q1 - q0,
        }
        for frac in (0.1, 0.5, 0.9):
            k = int(frac * n) - 1
            if 0 <= k < len(times):
                out[f"seconds_to_{int(frac * 100)}pct"] = (times[k] - t0) * 1e-9
        return out


def breakdown(quick: bool, assess: bool = False) -> dict:
    """The daemon's per-message Python work in-process, without zenoh, stage by stage, on a
    trained runner. A single sample: ``hot_path`` (what the daemon runs for one: the struct read
    and ``runner.fast_single``, giving the stats bytes; ``hot_path_share`` is the fraction it
    finished), and for information the general path that any other message takes:
    ``decode_samples`` (of which ``msgpack.unpackb``), ``runner.feed`` (of which the detector
    step) and ``encode`` of the stats. A batch: the general path. Each stage runs over a list of messages, so
    the figures are per message (single) or per sample (batches of 1000); ``min`` is the least
    disturbed repeat on a shared machine, ``median`` the typical one."""
    import msgpack
    import numpy as np

    from loopwatch import wire
    from loopwatch.monitor.runner import LoopRunner
    from loopwatch.spec import LoopSpec

    spec = LoopSpec.model_validate({"id": "bench/x", **loop_entry("bench/plant/x", assess)})
    runner = LoopRunner(spec, DAEMON_ID)
    plant = SyntheticPlant(seed=99)
    t, u, y = plant.run(TRAINING)
    out = runner.feed(wire.decode_samples(wire.encode({"t": t, "u": u, "y": y})))
    if not out.fit:
        raise RuntimeError("the runner did not ask for a fit after its training samples")
    if hasattr(runner, "commission"):
        runner.commission(runner.train())
    else:  # the runner's older API
        runner.fit()
    if runner.state not in ("monitoring", "alarm"):
        raise RuntimeError(f"runner is {runner.state} after training")
    n, batch = (5_000, 1000) if quick else (20_000, 1000)
    repeats = 3 if quick else 7
    packb = msgpack.Packer(use_bin_type=True).pack
    unpackb, decode, feed, encode = msgpack.unpackb, wire.decode_samples, runner.feed, wire.encode
    # the kernel the hot path runs (test.method cusum: its CUSUMs' kernel, which has none)
    det = runner.cusum if getattr(runner, "cusum", None) is not None else runner.detector
    update = det.step
    single: dict[str, list] = {
        k: []
        for k in (
            "hot_path",
            "msgpack_unpackb",
            "decode_samples",
            "runner_feed",
            "detector_update",
            "encode_stats",
        )
    }
    # the daemon's hot path for a single sample, as the daemon's ingest runs it
    hot = runner.fast_single
    if "payload" not in inspect.signature(hot).parameters:  # older trees read the struct first
        fast, unpack34 = runner.fast_single, wire.SINGLE.unpack
        _T, _U, _Y = wire.SINGLE_HEADS

        def hot(payload):
            h1, a, h2, b, h3, c = unpack34(payload)
            if h1 == _T and h2 == _U and h3 == _Y and (a + b + c) * 0.0 == 0.0:
                return fast(a, b, c)
            return None

    hot_share = []
    batched: dict[str, list] = {
        k: []
        for k in (
            "msgpack_unpackb",
            "decode_samples",
            "runner_feed",
            "detector_process",
            "encode_stats",
        )
    }

    def timed(fn, items, into, per):
        t0 = time.perf_counter_ns()
        res = [fn(x) for x in items]
        into.append((time.perf_counter_ns() - t0) / per)
        return res

    for _ in range(repeats):
        t, u, y = plant.run(n)
        payloads = [packb({"t": a, "u": b, "y": c}) for a, b, c in zip(t, u, y)]
        timed(unpackb, payloads, single["msgpack_unpackb"], n * 1e3)
        blocks = timed(decode, payloads, single["decode_samples"], n * 1e3)
        outs = timed(feed, blocks, single["runner_feed"], n * 1e3)
        pairs = list(zip(u, y))
        t0 = time.perf_counter_ns()
        for a, b in pairs:
            update(a, b)
        single["detector_update"].append((time.perf_counter_ns() - t0) / n / 1e3)
        timed(lambda o: encode(o.stats), outs, single["encode_stats"], n * 1e3)
        t, u, y = plant.run(n)
        payloads = [packb({"t": a, "u": b, "y": c}) for a, b, c in zip(t, u, y)]
        got = timed(hot, payloads, single["hot_path"], n * 1e3)
        hot_share.append(sum(type(g) is bytes for g in got) / n)  # samples the hot path finished

        t, u, y = plant.run(n)
        payloads = [
            packb({"t": t[j : j + batch], "u": u[j : j + batch], "y": y[j : j + batch]})
            for j in range(0, n, batch)
        ]
        timed(unpackb, payloads, batched["msgpack_unpackb"], n)
        blocks = timed(decode, payloads, batched["decode_samples"], n)
        outs = timed(feed, blocks, batched["runner_feed"], n)
        arrays = [(np.asarray(b.u), np.asarray(b.y)) for b in blocks]
        if det is runner.detector:
            process = det.process
        else:  # test.method cusum: its kernel over the arrays, as the runner runs it
            from loopwatch.core.innovation_kernel import run

            def process(u, y, step=det.step):
                return run(step, u, y, np.ones(len(u), bool))

        timed(lambda uy: process(*uy), arrays, batched["detector_process"], n)
        timed(lambda o: encode(o.stats), outs, batched["encode_stats"], n)

    def summary(stages, unit, key):
        out = {k: {"min": min(v), "median": median(v)} for k, v in stages.items()}
        # the general path is decode + feed + encode (unpackb and the detector are parts)
        for stat in ("min", "median"):
            out.setdefault(key, {})[stat] = sum(
                out[k][stat] for k in ("decode_samples", "runner_feed", "encode_stats")
            )
        out["unit"] = unit
        return out

    s, b = (
        summary(single, "us per message", "general_total"),
        summary(batched, "ns per sample", "total"),
    )
    # a single sample takes the hot path (struct read, runner.fast_single, pre-packed stats);
    # the general path is what any other message takes
    s["total"] = s["hot_path"]
    s["hot_path_share"] = min(hot_share)
    s["implied_max_messages_per_s"] = 1e6 / s["total"]["min"]
    b["implied_max_samples_per_s"] = 1e9 / b["total"]["min"]
    return {
        "single": s,
        f"batch{batch}": b,
        "repeats": repeats,
        "samples_per_repeat": n,
        "note": "Python work only; zenoh's receive and put come on top (see raw_echo)",
    }


def summarize(runs: list[dict], key: str) -> dict:
    return {
        "median": median([r[key] for r in runs]),
        "repeats": [r[key] for r in runs],
        "complete": all(r.get("complete", True) for r in runs),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--quick", action="store_true", help="a ~20 s smoke run with fewer, smaller repeats"
    )
    p.add_argument(
        "--repeats", type=int, help="repeats of each throughput measurement (default 5, quick 2)"
    )
    p.add_argument(
        "--messages",
        type=int,
        help="single-sample messages per repeat (default 100000, quick 20000)",
    )
    p.add_argument(
        "--hot-loops", type=int, help="loops registered over Zenoh (default 1000, quick 200)"
    )
    p.add_argument(
        "--method",
        choices=("window", "cusum"),
        default="window",
        help="the loops' test.method (default window: the paper's test at window 500, level 0.001)",
    )
    p.add_argument(
        "--assess",
        action="store_true",
        help="turn on the online assessments of every benchmarked loop (assess.enabled)",
    )
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--raw-router", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        return worker_main()
    if args.raw_router:
        return raw_router_main(args.port)

    use_method(args.method)
    quick = args.quick
    repeats = args.repeats or (2 if quick else 5)
    m_single = args.messages or (20_000 if quick else 100_000)
    m_raw = 2 * m_single
    batch, m_batch = 1000, (200 if quick else 1000)
    lat_rate, lat_seconds, lat_repeats = 10_000.0, (1.0 if quick else 2.0), (1 if quick else 3)
    # the daemon's registration cost grows with the loops already registered: a quick run
    # registers fewer, and says so (its meets_target is then null)
    hot_n = args.hot_loops or (200 if quick else 1000)

    # a SIGTERM (a test's time-out, say) still runs the clean-up below
    def on_term(*_):
        raise SystemExit(143)

    signal.signal(signal.SIGTERM, on_term)
    started = time.perf_counter()
    env = environment()
    env.update(
        zenoh=package_version("eclipse-zenoh"),
        msgpack=package_version("msgpack"),
        loopwatch=package_version("loopwatch"),
    )
    result: dict = {
        "benchmark": "daemon",
        "quick": quick,
        "method": args.method,
        "assess": args.assess,
        "repeats": repeats,
        "environment": env,
        "targets": TARGETS,
    }
    errors = []

    log("in-process breakdown of the per-message work (no zenoh)")
    try:
        result["breakdown"] = breakdown(quick, args.assess)
    except Exception as exc:  # an API change must not stop the Zenoh measurements
        result["breakdown"] = {"error": f"{type(exc).__name__}: {exc}"}
        errors.append(f"breakdown: {exc}")

    tmp = tempfile.mkdtemp(prefix="loopwatch-bench-")
    bench = Bench(args, tmp)
    try:
        bench.start()
        bench.train()
        log("warm-up")
        bench.run_raw(m_single // 4)
        bench.run_echo(m_single // 4)
        bench.run_daemon([0], m_single // 4)
        raw, echo, single, multi, batched = [], [], [], [], []
        for r in range(repeats):
            steps = [
                ("raw", lambda: raw.append(bench.run_raw(m_raw))),
                ("echo", lambda: echo.append(bench.run_echo(m_single))),
                ("daemon single", lambda: single.append(bench.run_daemon([0], m_single))),
                (
                    f"daemon {LOOPS} loops",
                    lambda: multi.append(bench.run_daemon(list(range(LOOPS)), m_single)),
                ),
                ("daemon batched", lambda: batched.append(bench.run_daemon([1], m_batch, batch))),
            ]
            for _name, step in steps[r % len(steps) :] + steps[: r % len(steps)]:
                step()
            log(
                f"repeat {r + 1}/{repeats}: raw {raw[-1]['messages_per_s']:.0f} msg/s, "
                f"echo {echo[-1]['messages_per_s']:.0f} msg/s, daemon {single[-1]['messages_per_s']:.0f} msg/s, "
                f"{LOOPS} loops {multi[-1]['messages_per_s']:.0f} msg/s, "
                f"batched {batched[-1]['samples_per_s']:.0f} samples/s"
            )
        lat_d, lat_r = [], []
        for r in range(lat_repeats):
            lat_r.append(bench.run_latency("echo", lat_rate, lat_seconds))
            lat_d.append(bench.run_latency("daemon", lat_rate, lat_seconds))
            log(
                f"latency {r + 1}/{lat_repeats}: daemon p50 {lat_d[-1]['p50_us']:.0f} us p99 "
                f"{lat_d[-1]['p99_us']:.0f} us; raw echo p50 {lat_r[-1]['p50_us']:.0f} us p99 {lat_r[-1]['p99_us']:.0f} us"
            )
        # that the assessments ran (or did not) during the load: each loop's latest, from its status
        assessed = {loop_id(i): bench.status(i).get("assessments") for i in range(LOOPS)}
        if args.assess and not any(assessed.values()):
            raise RuntimeError("--assess: no loop has assessments after the load")
        if not args.assess and any(assessed.values()):
            raise RuntimeError("assessments found on loops that should have none")
        hot = bench.hot_registration(hot_n, timeout=30 if quick else 90)
        log(f"hot registration: {hot}")

        raw_s, echo_s = summarize(raw, "messages_per_s"), summarize(echo, "messages_per_s")
        single_s = summarize(single, "messages_per_s")
        single_s.update(
            target=TARGETS["single_msgs_per_s"],
            meets_target=single_s["median"] >= TARGETS["single_msgs_per_s"],
            ratio_to_raw=ratio(single_s["median"], raw_s["median"]),
            ratio_to_echo=ratio(single_s["median"], echo_s["median"]),
            paired_ratio_to_raw=median(
                [ratio(a["messages_per_s"], b["messages_per_s"]) for a, b in zip(single, raw)]
            ),
            publisher_messages_per_s=median([x["publisher_messages_per_s"] for x in single]),
            stats_received=[x["stats_received"] for x in single],
            tested=[x["tested"] for x in single],
            messages=m_single,
            payload_bytes=single[0]["payload_bytes"],
        )
        multi_s = summarize(multi, "messages_per_s")
        multi_s.update(
            loops=LOOPS,
            ratio_to_single_loop=ratio(multi_s["median"], single_s["median"]),
            stats_received=[x["stats_received"] for x in multi],
            tested=[x["tested"] for x in multi],
            note="messages/s summed over the loops, each loop on its own subscriber",
        )
        batch_s = summarize(batched, "samples_per_s")
        batch_s.update(
            target=TARGETS["batched_samples_per_s"],
            meets_target=batch_s["median"] >= TARGETS["batched_samples_per_s"],
            batch=batch,
            messages=m_batch,
            payload_bytes=batched[0]["payload_bytes"],
            messages_per_s=median([x["messages_per_s"] for x in batched]),
            tested=[x["tested"] for x in batched],
        )
        all_d = [v for x in lat_d for v in x.pop("_lat")]
        all_r = [v for x in lat_r for v in x.pop("_lat")]
        p99_ms = median([x["p99_us"] for x in lat_d]) / 1e3
        latency = {
            "rate": lat_rate,
            "seconds_per_repeat": lat_seconds,
            "repeats": lat_repeats,
            "p50_ms": median([x["p50_us"] for x in lat_d]) / 1e3,
            "p99_ms": p99_ms,
            "pooled_p99_ms": percentile(all_d, 99) / 1e3,
            "pooled_max_ms": max(all_d) / 1e3,
            "target_p99_ms": TARGETS["latency_p99_ms"],
            "meets_target": p99_ms <= TARGETS["latency_p99_ms"],
            "raw_echo_p50_ms": median([x["p50_us"] for x in lat_r]) / 1e3,
            "raw_echo_p99_ms": median([x["p99_us"] for x in lat_r]) / 1e3,
            "raw_echo_pooled_p99_ms": percentile(all_r, 99) / 1e3,
            "ratio_p99_to_raw": ratio(p99_ms * 1e3, median([x["p99_us"] for x in lat_r])),
            "daemon_runs": lat_d,
            "raw_echo_runs": lat_r,
        }
        hot_ok = hot["seconds"] is not None and hot["seconds"] <= TARGETS["hot_registration_s"]
        hot.update(
            target_s=TARGETS["hot_registration_s"],
            target_loops=1000,
            meets_target=hot_ok if hot_n >= 1000 else (False if not hot_ok else None),
        )
        result.update(
            {
                "raw_zenoh": {
                    **raw_s,
                    "messages": m_raw,
                    "payload_bytes": raw[0]["payload_bytes"],
                    "what": "publisher client -> router subscriber that counts",
                },
                "raw_echo": {
                    **echo_s,
                    "messages": m_single,
                    "what": "publisher client -> router subscriber that republishes -> client subscriber",
                },
                "ingest_single": single_s,
                "ingest_parallel_loops": multi_s,
                "ingest_batched": batch_s,
                "latency": latency,
                "hot_registration": hot,
                "alarms_seen": bench.alarms.n,
                "assessments": {
                    k: None if a is None else {"t": a["t"], "samples": a["samples"]}
                    for k, a in assessed.items()
                },
            }
        )
        result["meets_targets"] = {
            "single": single_s["meets_target"],
            "batched": batch_s["meets_target"],
            "latency": latency["meets_target"],
            "hot_registration": hot["meets_target"],
        }
        result["all_targets_met"] = all(v is True for v in result["meets_targets"].values())
        result["complete"] = all(x["complete"] for x in (raw_s, echo_s, single_s, multi_s, batch_s))
    except Exception as exc:
        errors.append(f"{type(exc).__name__}: {exc}")
        log(f"failed: {type(exc).__name__}: {exc}")
    finally:
        log("stopping processes")
        bench.stop()
        result["daemon_log_tail"] = (
            [ln for ln in bench.daemon_tail(5).splitlines()] if errors else None
        )
        shutil.rmtree(tmp, ignore_errors=True)
    env["loadavg_end"] = load_average()
    result["errors"] = errors
    result["seconds"] = time.perf_counter() - started
    emit(result)
    return 1 if any(not e.startswith("breakdown") for e in errors) else 0


if __name__ == "__main__":
    sys.exit(main())
