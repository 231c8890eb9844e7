"""Soak test of the daemon: memory over a long run with many loops (a script, not in CI).

Processes, all on 127.0.0.1:

* the daemon, ``python -m loopwatch.commands.cli serve --registry R --state-dir D --listen
  tcp/127.0.0.1:PORT --daemon-id soak`` (it embeds a router), with ``--loops`` DC motor loops
  (default 50) in a registry made by ``clients/plant.py --print-registry``;
* the plant, ``python clients/plant.py --loops ... --connect tcp/127.0.0.1:PORT``, paced at
  ``--rate`` samples per simulated second and ``--speed`` times the wall clock (default 10 Hz x
  20, i.e. 200 samples/s per loop, 10k single-sample messages/s for 50 loops), or
  ``--as-fast-as-possible``; every tenth loop gets a poles fault a third of the way in, so that
  alarms are raised during the run;
* this script, which samples the daemon's resident memory (VmRSS in /proc/<pid>/status) and CPU
  time every ``--interval`` seconds, and queries ``loopwatch/status/**`` for the counters.

Warm-up is the first quarter of the run (at least 15 s): by then every loop is trained and its
window full. The figure is the growth of RSS from the end of the warm-up to the end of the run,
in percent (target: under 10 %), with the least-squares slope of RSS over the same span.

    python benchmarks/soak.py              # 10 minutes
    python benchmarks/soak.py --quick      # 1 minute
    python benchmarks/soak.py --minutes 60 --interval 10

Prints one JSON object on stdout; progress goes to stderr. Exits 1 when a process died or a
measurement failed (``errors`` says why).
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

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import (  # noqa: E402
    client_config,
    die_with_parent,
    emit,
    environment,
    free_port,
    load_average,
    log,
    stop_process,
    wait_until,
)

ROOT = Path(__file__).resolve().parents[1]
PLANT = ROOT / "clients" / "plant.py"
TARGET_GROWTH_PCT = 10.0
DAEMON_ID = "soak"
CLK_TCK = os.sysconf("SC_CLK_TCK")


def rss_kib(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def cpu_seconds(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
        return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime
    except (OSError, ValueError, IndexError):
        return None


def slope_per_minute(points: list[tuple[float, float]]) -> float | None:
    """Least-squares slope of (seconds, value) in value per minute."""
    if len(points) < 2:
        return None
    n = len(points)
    mx = sum(p[0] for p in points) / n
    my = sum(p[1] for p in points) / n
    sxx = sum((p[0] - mx) ** 2 for p in points)
    if sxx == 0:
        return None
    return 60.0 * sum((p[0] - mx) * (p[1] - my) for p in points) / sxx


def status_counters(session) -> dict | None:
    """Summed counters of every loop, and the count per state, or None if the query failed."""
    import msgpack

    total = {
        "loops": 0,
        "samples": 0,
        "tested": 0,
        "alarms_raised": 0,
        "rejected": 0,
        "lost": 0,
        "states": {},
    }
    try:
        for reply in session.get("loopwatch/status/**", timeout=10.0):
            if reply.ok is None:
                return None
            s = msgpack.unpackb(reply.ok.payload.to_bytes())
            c = s["counters"]
            total["loops"] += 1
            for k in ("samples", "tested", "alarms_raised", "lost"):
                total[k] += c.get(k, 0)
            total["rejected"] += sum(c.get("rejected", {}).values())
            total["states"][s["state"]] = total["states"].get(s["state"], 0) + 1
    except Exception:
        return None
    return total


def daemon_status(session) -> dict | None:
    import msgpack

    try:
        for reply in session.get(f"loopwatch/daemons/{DAEMON_ID}/status", timeout=10.0):
            if reply.ok is not None:
                return msgpack.unpackb(reply.ok.payload.to_bytes())
    except Exception:
        return None
    return None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--minutes", type=float, default=10.0, help="length of the run (default %(default)s)"
    )
    p.add_argument("--quick", action="store_true", help="a 1-minute run (overrides --minutes)")
    p.add_argument("--loops", type=int, default=50, help="number of loops (default %(default)s)")
    p.add_argument(
        "--rate",
        type=float,
        default=10.0,
        help="plant samples per simulated second (default %(default)s)",
    )
    p.add_argument(
        "--speed", type=float, default=20.0, help="simulated time / wall time (default %(default)s)"
    )
    p.add_argument("--as-fast-as-possible", action="store_true", help="do not pace the plant")
    p.add_argument(
        "--batch", type=int, default=1, help="samples per plant message (default %(default)s)"
    )
    p.add_argument(
        "--training", type=int, default=1000, help="training samples per loop (default %(default)s)"
    )
    p.add_argument(
        "--window", type=int, default=500, help="test window per loop (default %(default)s)"
    )
    p.add_argument(
        "--interval",
        type=float,
        default=None,
        help="seconds between RSS samples (default 5, quick 2)",
    )
    p.add_argument("--keep", action="store_true", help="keep the temporary directory (logs, state)")
    args = p.parse_args(argv)
    minutes = 1.0 if args.quick else args.minutes
    duration = minutes * 60.0
    interval = args.interval or (2.0 if args.quick else 5.0)
    warmup = max(15.0, duration / 4)

    import zenoh

    tmp = Path(tempfile.mkdtemp(prefix="loopwatch-soak-"))
    loops = [f"soak/m{i:03d}=dc_motor:seed={i}" for i in range(args.loops)]
    ids = [spec.partition("=")[0] for spec in loops]
    loop_args = [a for spec in loops for a in ("--loops", spec)]
    fault_at = f"{duration / 3 * args.speed:.0f}s"  # simulated seconds
    fault_args = [a for lid in ids[::10] for a in ("--fault", f"{lid}@{fault_at}:poles")]
    errors: list[str] = []
    result: dict = {
        "benchmark": "soak",
        "environment": environment(),
        "config": {
            "minutes": minutes,
            "loops": args.loops,
            "rate": args.rate,
            "speed": None if args.as_fast_as_possible else args.speed,
            "batch": args.batch,
            "training": args.training,
            "window": args.window,
            "interval_s": interval,
            "warmup_s": warmup,
            "faulty_loops": len(ids[::10]),
        },
    }
    daemon = plant = session = None
    samples: list[dict] = []
    try:
        reg = tmp / "registry.yaml"
        text = subprocess.run(
            [
                sys.executable,
                str(PLANT),
                *loop_args,
                "--print-registry",
                "--training-samples",
                str(args.training),
                "--window",
                str(args.window),
            ],
            check=True,
            capture_output=True,
            text=True,
        ).stdout
        reg.write_text(text)
        port = free_port()
        daemon_log = open(tmp / "daemon.log", "w")
        daemon = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "loopwatch.commands.cli",
                "serve",
                "--registry",
                str(reg),
                "--state-dir",
                str(tmp / "state"),
                "--listen",
                f"tcp/127.0.0.1:{port}",
                "--daemon-id",
                DAEMON_ID,
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=daemon_log,
            preexec_fn=die_with_parent,
        )
        if (
            not wait_until(
                lambda: (
                    "daemon_started" in (tmp / "daemon.log").read_text()
                    or daemon.poll() is not None
                ),
                timeout=60,
            )
            or daemon.poll() is not None
        ):
            raise RuntimeError(
                f"the daemon did not start: {(tmp / 'daemon.log').read_text()[-2000:]}"
            )
        session = zenoh.open(client_config(port))
        log(
            f"daemon pid {daemon.pid} up on port {port}, {args.loops} loops; RSS {rss_kib(daemon.pid)} KiB"
        )
        pace = (
            ["--as-fast-as-possible"] if args.as_fast_as_possible else ["--speed", str(args.speed)]
        )
        plant_log = open(tmp / "plant.log", "w")
        plant = subprocess.Popen(
            [
                sys.executable,
                str(PLANT),
                *loop_args,
                *fault_args,
                "--rate",
                str(args.rate),
                *pace,
                "--batch",
                str(args.batch),
                "--connect",
                f"tcp/127.0.0.1:{port}",
            ],
            stdin=subprocess.DEVNULL,
            stdout=plant_log,
            stderr=subprocess.STDOUT,
            preexec_fn=die_with_parent,
        )
        started = time.monotonic()
        next_sample = started
        while True:
            now = time.monotonic()
            if now - started > duration:
                break
            if daemon.poll() is not None:
                errors.append(f"the daemon exited with {daemon.returncode}")
                break
            if plant.poll() is not None:
                errors.append(
                    f"the plant exited with {plant.returncode}: {(tmp / 'plant.log').read_text()[-500:]}"
                )
                break
            if now >= next_sample:
                point = {
                    "s": round(now - started, 2),
                    "rss_kib": rss_kib(daemon.pid),
                    "cpu_s": cpu_seconds(daemon.pid),
                    "plant_rss_kib": rss_kib(plant.pid),
                }
                counters = status_counters(session)
                if counters is not None:
                    point.update(
                        samples=counters["samples"],
                        tested=counters["tested"],
                        states=counters["states"],
                    )
                samples.append(point)
                log(
                    f"t={point['s']:6.1f}s RSS {point['rss_kib']} KiB, cpu {point['cpu_s']} s, "
                    f"samples {point.get('samples')}, states {point.get('states')}"
                )
                next_sample += interval
            time.sleep(max(0.0, min(0.2, next_sample - time.monotonic())))
        elapsed = time.monotonic() - started
        final = status_counters(session)
        dstat = daemon_status(session)
        end_point = {
            "s": round(elapsed, 2),
            "rss_kib": rss_kib(daemon.pid),
            "cpu_s": cpu_seconds(daemon.pid),
        }
        if end_point["rss_kib"] is not None:
            samples.append(end_point)

        after = [pt for pt in samples if pt["s"] >= warmup and pt["rss_kib"] is not None]
        if len(after) < 2:
            errors.append("too few RSS samples after the warm-up")
        else:
            rss_warm, rss_end = after[0]["rss_kib"], after[-1]["rss_kib"]
            growth = 100.0 * (rss_end - rss_warm) / rss_warm
            result["rss"] = {
                "start_kib": samples[0]["rss_kib"],
                "after_warmup_kib": rss_warm,
                "end_kib": rss_end,
                "max_kib": max(pt["rss_kib"] for pt in samples if pt["rss_kib"] is not None),
                "growth_after_warmup_pct": growth,
                "slope_after_warmup_kib_per_min": slope_per_minute(
                    [(pt["s"], pt["rss_kib"]) for pt in after]
                ),
                "target_growth_pct": TARGET_GROWTH_PCT,
                "meets_target": growth < TARGET_GROWTH_PCT,
            }
        warm_counts = next((pt for pt in after if "samples" in pt), None)
        if final is None:
            errors.append("the final status query failed")
        else:
            result["processed"] = {
                "messages": final["samples"] // max(1, args.batch),
                "samples": final["samples"],
                "tested": final["tested"],
                "alarms_raised": final["alarms_raised"],
                "rejected": final["rejected"],
                "lost": final["lost"],
                "states": final["states"],
                "loops_answering": final["loops"],
                "samples_per_s": final["samples"] / elapsed,
                "samples_per_s_after_warmup": (
                    (final["samples"] - warm_counts["samples"]) / (elapsed - warm_counts["s"])
                    if warm_counts
                    else None
                ),
            }
            if final["loops"] != args.loops:
                errors.append(f"{final['loops']} of {args.loops} loops answered the status query")
        if dstat is not None:
            result["daemon_counters"] = dstat.get("counters")
        result["daemon_cpu_s"] = end_point["cpu_s"]
        result["elapsed_s"] = elapsed
    except Exception as exc:
        errors.append(f"{type(exc).__name__}: {exc}")
    finally:
        if session is not None:
            try:
                session.close()
            except Exception:
                pass
        result["plant_exit"] = stop_process(plant)
        result["daemon_exit"] = stop_process(daemon)
        logged_errors = []
        try:
            for line in (tmp / "daemon.log").read_text().splitlines():
                if line.startswith("{") and json.loads(line).get("level") == "error":
                    logged_errors.append(line)
        except (OSError, ValueError):
            pass
        result["daemon_log_errors"] = logged_errors[:10]
        result["samples"] = samples
        result["environment"]["loadavg_end"] = load_average()
        result["errors"] = errors
        if args.keep:
            result["tmp"] = str(tmp)
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    emit(result)
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
