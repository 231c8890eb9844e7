"""Scale benchmark: many loops on one daemon, and two daemons against one.

Prints one JSON object on stdout (progress on stderr). Everything on 127.0.0.1, every daemon a
real ``loopwatch serve`` process started from persisted baselines (trained once here, written
for every loop), so that no figure includes training.

1. ``one_daemon``: ``--loops`` loops (default 10,000; N=500, L=20) at 1 sample/s each, single-sample
   messages from a paced load generator (one process, one zenoh session). Reports

   * ``startup_s``: from spawning ``loopwatch serve`` to its ``daemon_started`` log line with every
     loop running (state files read, runners restored, subscribers declared);
   * ``cpu_share``: the daemon's CPU time over the measurement, divided by its wall time (1.0 = one
     core), median of 1-second slices;
   * ``rss_per_loop_kb``: (resident memory with the loops, under load) minus (resident memory of
     the same daemon with an empty registry), divided by the loops. Target: at most 20 KB;
   * ``tested`` against ``sent``: every sample was tested.

2. ``two_daemons``: a router process (``loopwatch router``), one or two daemons as its clients and
   the load generator, ``--batch-loops`` loops fed batches of ``--batch`` samples as fast as the
   generator can (congestion control BLOCK, nothing lost). Throughput = samples tested (the
   daemons' own counters) per second from the first put until all are tested; repeats alternate
   the configurations; the ratio is of the medians.

``--quick`` runs a small version (a test keeps the script from rotting).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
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
    ratio,
    rounded,
    stop_process,
    wait_until,
)

from loopwatch.sim.plants import PAPER_MODEL  # noqa: E402

MODEL = PAPER_MODEL  # the paper's model (13)
TRACE = 50_000  # samples of the DC motor trace
START = 4_000  # every loop's baseline ends at this sample of the trace, and its load continues it
T0 = 10_000.0  # the sample time of the load's first sample


def loop_id(i: int) -> str:
    return f"scale/a{i % 10}/l{i}"


def samples_key(i: int) -> str:
    return f"scale/plant/{i}"


def entry(i: int, window: int) -> dict:
    return {
        "id": loop_id(i),
        "samples": samples_key(i),
        "model": MODEL,
        "undermodelling": {"lags": 20},
        "training": {"samples": 3000},
        "test": {"window": window, "level": 0.001},
    }


def trace():
    from loopwatch.sim import plants

    return plants.dc_motor(seed=11).run(TRACE)


def write_baselines(root: Path, loops: int, window: int) -> Path:
    """A registry of ``loops`` loops and a state directory with a trained baseline for each, all
    made from one detector: trained on the trace's first 3000 samples, then run on the next
    ones up to START, so that its window is full of real values and the load's samples (the
    trace from START on, the same for every loop) continue its trajectory without a jump."""
    import msgpack
    import yaml

    from loopwatch.core.detector import Detector
    from loopwatch.monitor.runner import LoopRunner
    from loopwatch.spec import LoopSpec

    tr = trace()
    entries = [entry(i, window) for i in range(loops)]
    spec0 = LoopSpec.model_validate(entries[0])
    det = Detector(spec0).fit(tr.u[:3000], tr.y[:3000])
    det.training = {
        **det.training,
        "period": 1.0,
    }  # the load is 1 sample/s: the gap tolerance becomes 5 s
    # a full window of real values, as a loop has after N samples (zeros would all be one object,
    # and the memory per loop would be measured too low)
    det.process(tr.u[3000:START], tr.y[3000:START])
    runner = LoopRunner(spec0, "bench")
    runner.detector, runner.state = det, "monitoring"
    runner.gate.gap = 5.0
    runner.gate.last_t = T0 - 1.0  # the load continues the trajectory at T0, 1 s later
    template = runner.to_state()
    (root / "loops").mkdir(parents=True, exist_ok=True)
    for _i, e in enumerate(entries):
        dump = LoopSpec.model_validate(e).model_dump(mode="json")
        state = {**template, "spec": dump, "detector": {**template["detector"], "spec": dump}}
        # plain writes: this is set-up, not the daemon's atomic store
        (root / "loops" / (e["id"].replace("/", ".") + ".msgpack")).write_bytes(
            msgpack.packb(state)
        )
    registry = root / "registry.yaml"
    registry.write_text(yaml.safe_dump({"loops": entries}, sort_keys=False))
    return registry


# == the load generator (--generate) ====================================================================


def generate_main(args) -> int:
    """Paced: ``--rate`` samples/s per loop, for ``--seconds``; or batched as fast as possible."""
    import msgpack
    import zenoh
    from _common import client_config

    tr = trace()
    u_all, y_all = tr.u.tolist(), tr.y.tolist()
    packb = msgpack.Packer(use_bin_type=True).pack
    session = zenoh.open(client_config(args.port))
    put = session.put
    block = zenoh.CongestionControl.BLOCK
    keys = [samples_key(i) for i in range(args.loops)]
    sent = 0
    try:
        start = time.monotonic() + 0.5
        print(json.dumps({"start": time.time() + 0.5}), flush=True)
        if args.batch <= 1:
            n, period = args.loops, 1.0 / args.rate
            for s in range(int(args.seconds * args.rate)):
                for i in range(n):
                    due = start + s * period + i * period / n
                    ahead = due - time.monotonic()
                    if ahead > 0.002:  # sleep in slices, never spin: the daemon needs the core
                        time.sleep(ahead)
                    k = START + s
                    put(
                        keys[i],
                        packb({"t": float(args.t0 + s), "u": u_all[k], "y": y_all[k]}),
                        congestion_control=block,
                    )
                    sent += 1
        else:
            b = args.batch
            payloads = []
            for m in range(args.messages):
                for i in range(args.loops):
                    k = START + m * b
                    t0 = args.t0 + m * b
                    payloads.append(
                        (
                            keys[i],
                            packb(
                                {
                                    "t": [float(t0 + j) for j in range(b)],
                                    "u": u_all[k : k + b],
                                    "y": y_all[k : k + b],
                                }
                            ),
                        )
                    )
            first = time.time()
            for key, p in payloads:
                put(key, p, congestion_control=block)
            sent = len(payloads) * b
            print(json.dumps({"first": first, "last": time.time()}), flush=True)
        print(json.dumps({"sent": sent}), flush=True)
        time.sleep(2.0)  # closing at once can drop what is still queued for the router
    finally:
        session.close()
    return 0


# == the baseline (--raw-subscribers) ====================================================================


def raw_main(args) -> int:
    """A plain zenoh router with one no-op subscriber per loop (callback on zenoh's thread, as the
    daemon's ingest workers have them): what the same load costs with no loopwatch in it."""
    import signal
    import threading

    import zenoh
    from _common import router_config

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = zenoh.open(router_config(args.port))
    count = [0]

    def on_sample(sample) -> None:
        sample.payload.to_bytes()
        count[0] += 1

    subs = [
        session.declare_subscriber(
            samples_key(i), zenoh.handlers.Callback(on_sample, indirect=False)
        )
        for i in range(args.loops)
    ]
    print("ready", flush=True)
    try:
        while not stop.wait(0.2):
            pass
    finally:
        for sub in subs:
            sub.undeclare()
        session.close()
        print(json.dumps({"received": count[0]}), flush=True)
    return 0


# == the measurements ==================================================================================


class Proc:
    """A child process whose stderr (JSON log lines) goes to a file."""

    def __init__(self, argv: list[str], log_path: Path, stdout=subprocess.DEVNULL):
        self.log_path = log_path
        self.err = open(log_path, "w")
        self.proc = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=stdout,
            stderr=self.err,
            preexec_fn=die_with_parent,
        )

    def events(self, name: str) -> list[dict]:
        out = []
        for line in self.log_path.read_text().splitlines():
            if line.startswith("{") and f'"{name}"' in line:
                try:
                    out.append(json.loads(line))
                except ValueError:
                    pass
        return out

    def cpu_s(self) -> float:
        fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def rss_kb(self) -> int:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        raise RuntimeError("no VmRSS")

    def stop(self) -> None:
        stop_process(self.proc, timeout=30)
        self.err.close()


def serve(
    tmp: Path, name: str, registry: Path | None, state: Path, *zargs: str, workers: int
) -> Proc:
    argv = [
        sys.executable,
        "-m",
        "loopwatch.commands.cli",
        "serve",
        "--state-dir",
        str(state),
        "--daemon-id",
        name,
        "--ingest-workers",
        str(workers),
        "--flush-interval",
        "30",
        *zargs,
    ]
    if registry is not None:
        argv += ["--registry", str(registry)]
    return Proc(argv, tmp / f"{name}.log")


def started(p: Proc, timeout: float) -> dict:
    ok = wait_until(
        lambda: p.proc.poll() is not None or p.events("daemon_started"), timeout=timeout
    )
    if not ok or p.proc.poll() is not None:
        raise RuntimeError(
            f"{p.log_path.name}: no daemon_started within {timeout} s:\n"
            + p.log_path.read_text()[-2000:]
        )
    return p.events("daemon_started")[0]


def daemon_status(port: int, names: list[str]) -> list[dict]:
    import msgpack
    import zenoh
    from _common import client_config

    with zenoh.open(client_config(port)) as s:
        out = []
        for name in names:
            for reply in s.get(f"loopwatch/daemons/{name}/status", timeout=10.0):
                if reply.ok is not None:
                    out.append(msgpack.unpackb(reply.ok.payload.to_bytes()))
        return out


def generator(
    port: int,
    loops: int,
    *,
    seconds: float = 0,
    rate: float = 1.0,
    batch: int = 1,
    messages: int = 0,
    t0: float = 0.0,
) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            __file__,
            "--generate",
            "--port",
            str(port),
            "--loops",
            str(loops),
            "--seconds",
            str(seconds),
            "--rate",
            str(rate),
            "--batch",
            str(batch),
            "--messages",
            str(messages),
            "--t0",
            str(t0),
        ],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        text=True,
        preexec_fn=die_with_parent,
    )


def cpu_under_load(p: Proc, gen: subprocess.Popen, warmup: float) -> tuple[list[float], list[dict]]:
    """CPU share of ``p`` in 1-second slices while ``gen`` runs, after ``warmup`` seconds."""
    slices, last = [], None
    try:
        time.sleep(warmup)
        while gen.poll() is None:
            now, cpu = time.monotonic(), p.cpu_s()
            if last is not None:
                slices.append((cpu - last[1]) / (now - last[0]))
            last = (now, cpu)
            time.sleep(1.0)
        out = [json.loads(line) for line in gen.stdout.read().splitlines() if line.startswith("{")]
    finally:
        stop_process(gen)
    return slices, out


def raw_baseline(tmp: Path, loops: int, seconds: float) -> dict:
    port = free_port()
    raw = Proc(
        [sys.executable, __file__, "--raw-subscribers", "--port", str(port), "--loops", str(loops)],
        tmp / "raw.log",
        stdout=subprocess.PIPE,
    )
    try:
        if raw.proc.stdout.readline().strip() != b"ready":
            raise RuntimeError(
                "the raw baseline router did not start:\n" + raw.log_path.read_text()[-2000:]
            )
        slices, _ = cpu_under_load(
            raw, generator(port, loops, seconds=seconds, rate=1.0, t0=T0), min(5.0, seconds / 4)
        )
        return {"cpu_share": rounded(median(slices)), "rss_mb": rounded(raw.rss_kb() / 1024)}
    finally:
        raw.stop()


def one_daemon(tmp: Path, loops: int, seconds: float, window: int, workers: int) -> dict:
    log(f"one daemon: writing {loops} baselines")
    registry = write_baselines(tmp / "one", loops, window)
    port = free_port()
    zargs = ("--listen", f"tcp/127.0.0.1:{port}")
    empty = serve(tmp, "empty", None, tmp / "empty-state", *zargs, workers=workers)
    try:
        started(empty, 60)
        time.sleep(1.0)
        rss_empty = empty.rss_kb()
    finally:
        empty.stop()
    log("one daemon: starting with the baselines")
    t_spawn = time.monotonic()
    d = serve(tmp, "one", registry, tmp / "one", *zargs, workers=workers)
    try:
        info = started(d, 600)
        startup = time.monotonic() - t_spawn
        if info["loops"] != loops:
            raise RuntimeError(f"{info['loops']} loops running, not {loops}")
        rss_idle = d.rss_kb()
        log(f"one daemon: up in {startup:.1f} s; {loops} loops at 1 sample/s for {seconds:.0f} s")
        slices, out = cpu_under_load(
            d, generator(port, loops, seconds=seconds, rate=1.0, t0=T0), min(5.0, seconds / 4)
        )
        sent = next(o["sent"] for o in out if "sent" in o)
        rss_load = d.rss_kb()

        def tested():
            st = daemon_status(port, ["one"])
            return st[0]["tested"] if st else -1

        wait_until(lambda: tested() >= sent, timeout=30, interval=0.5)
        done = tested()
    finally:
        d.stop()
    log("one daemon: the raw zenoh baseline under the same load")
    raw = raw_baseline(tmp, loops, seconds)
    return {
        "loops": loops,
        "window": window,
        "ingest_workers": workers,
        "seconds": seconds,
        "startup_s": rounded(startup),
        "sent": sent,
        "tested": done,
        "complete": done >= sent,
        "cpu_share": rounded(median(slices)),
        "cpu_share_slices": [rounded(x) for x in slices],
        "rss_empty_mb": rounded(rss_empty / 1024),
        "rss_idle_mb": rounded(rss_idle / 1024),
        "rss_load_mb": rounded(rss_load / 1024),
        "rss_per_loop_kb": rounded((rss_load - rss_empty) / loops),
        "rss_per_loop_target_kb": 20,
        "meets_target": (rss_load - rss_empty) / loops <= 20,
        "raw_zenoh_baseline": raw,
        "cpu_ratio_to_raw_zenoh": rounded(ratio(median(slices), raw["cpu_share"])),
    }


def two_daemons(
    tmp: Path, loops: int, batch: int, messages: int, repeats: int, workers: int
) -> dict:
    log(f"two daemons: writing {loops} baselines")
    base = tmp / "two"
    registry = write_baselines(base, loops, 500)
    port = free_port()
    router = Proc(
        [
            sys.executable,
            "-m",
            "loopwatch.commands.cli",
            "router",
            "--listen",
            f"tcp/127.0.0.1:{port}",
        ],
        tmp / "router.log",
    )
    runs = {1: [], 2: []}
    try:
        time.sleep(1.0)
        for r in range(repeats):
            for n in (1, 2) if r % 2 == 0 else (2, 1):
                names = [f"b{r}x{k}" for k in range(n)]
                daemons = []
                try:
                    for name in names:
                        state = tmp / f"state-{name}"
                        shutil.copytree(base / "loops", state / "loops")
                        daemons.append(
                            serve(
                                tmp,
                                name,
                                registry,
                                state,
                                "--mode",
                                "client",
                                "--connect",
                                f"tcp/127.0.0.1:{port}",
                                workers=workers,
                            )
                        )
                    for d in daemons:
                        started(d, 300)
                    if not wait_until(
                        lambda: sum(s["loops"] for s in daemon_status(port, names)) == loops,
                        timeout=60,
                        interval=0.5,
                    ):
                        raise RuntimeError(f"{names} do not run the {loops} loops between them")
                    before = sum(s["tested"] for s in daemon_status(port, names))
                    # fresh daemons from the same baselines: the same samples each time
                    gen = generator(port, loops, batch=batch, messages=messages, t0=T0)
                    # read as it comes: the generator lingers before it closes its session
                    out = []
                    while not any("sent" in o for o in out):
                        line = gen.stdout.readline()
                        if not line:
                            raise RuntimeError("the load generator ended without reporting")
                        if line.startswith("{"):
                            out.append(json.loads(line))
                    first = next(o["first"] for o in out if "first" in o)
                    total = next(o["sent"] for o in out if "sent" in o)

                    def tested():
                        return sum(s["tested"] for s in daemon_status(port, names)) - before

                    wait_until(lambda: tested() >= total, timeout=300, interval=0.05)
                    end = time.time()
                    done = tested()
                    gen.wait(timeout=30)
                    rate = done / (end - first)
                    runs[n].append(
                        {
                            "samples": done,
                            "complete": done >= total,
                            "seconds": rounded(end - first),
                            "samples_per_s": round(rate),
                        }
                    )
                    log(f"two daemons: {n} daemon(s): {rate:,.0f} samples/s")
                finally:
                    for d in daemons:
                        d.stop()
                    for name in names:
                        shutil.rmtree(tmp / f"state-{name}", ignore_errors=True)
    finally:
        router.stop()
    one = median([x["samples_per_s"] for x in runs[1]])
    two = median([x["samples_per_s"] for x in runs[2]])
    return {
        "loops": loops,
        "batch": batch,
        "messages_per_loop": messages,
        "ingest_workers": workers,
        "one_daemon_samples_per_s": round(one),
        "two_daemons_samples_per_s": round(two),
        "ratio_two_to_one": rounded(ratio(two, one)),
        "runs": runs,
        "complete": all(x["complete"] for v in runs.values() for x in v),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="a small, rough run (about a minute)")
    p.add_argument("--loops", type=int, help="loops on one daemon (default 10000, quick 500)")
    p.add_argument("--seconds", type=float, help="seconds of 1 Hz load (default 40, quick 10)")
    p.add_argument("--window", type=int, default=500, help="test window N (default 500)")
    p.add_argument(
        "--ingest-workers", type=int, default=2, help="the daemons' --ingest-workers (default 2)"
    )
    p.add_argument(
        "--batch-loops", type=int, help="loops of the two-daemon run (default 1000, quick 100)"
    )
    p.add_argument(
        "--batch", type=int, default=100, help="samples per message of the two-daemon run"
    )
    p.add_argument(
        "--messages", type=int, help="messages per loop of the two-daemon run (default 20, quick 5)"
    )
    p.add_argument("--repeats", type=int, help="repeats of each configuration (default 3, quick 1)")
    p.add_argument(
        "--skip", choices=("one", "two"), action="append", default=[], help=argparse.SUPPRESS
    )
    p.add_argument("--generate", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--raw-subscribers", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, help=argparse.SUPPRESS)
    p.add_argument("--rate", type=float, default=1.0, help=argparse.SUPPRESS)
    p.add_argument("--t0", type=float, default=T0, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.generate:
        return generate_main(args)
    if args.raw_subscribers:
        return raw_main(args)
    q = args.quick
    loops = args.loops or (500 if q else 10_000)
    seconds = args.seconds or (10.0 if q else 40.0)
    result = {"benchmark": "scale", "quick": q, "environment": environment()}
    with tempfile.TemporaryDirectory(prefix="loopwatch-scale-") as d:
        tmp = Path(d)
        if "one" not in args.skip:
            result["one_daemon"] = one_daemon(tmp, loops, seconds, args.window, args.ingest_workers)
        if "two" not in args.skip:
            result["two_daemons"] = two_daemons(
                tmp,
                args.batch_loops or (100 if q else 1000),
                args.batch,
                args.messages or (5 if q else 20),
                args.repeats or (1 if q else 3),
                args.ingest_workers,
            )
    result["environment"]["loadavg_end"] = load_average()
    emit(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
