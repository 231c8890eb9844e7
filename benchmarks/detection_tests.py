"""Issue 11's experiment: the paper's window test against the whitened-innovation tests.

For each simulated plant kind it measures, over seeded runs (training and test records from
different seeds):

* ``false_per_1e6``: false ``raised`` per 10^6 fault-free samples of one loop. For the paper's
  window test these are the alarm episodes of :class:`loopwatch.monitor.alarms.AlarmTracker` at
  the registry defaults (level 1e-4, on-delay 100, off-delay N = 500); for a sequential test
  every threshold crossing (the CUSUM restarts at 0 after it), for the score test every
  rejecting block;
* ``delay``: samples from each fault to the first alarm at or after it (``null``: none within
  ``--after`` samples).

and on the Tennessee Eastman records (``benchmarks/data/tep``) the fraction of samples that any
of the six single-loop pairs flags on the normal run ``d00_te`` and on the faults 1, 4 and 14
(rows 160 on).

Settings, fixed before any test run was looked at (see ``docs/method.md``): target ARL0 one
false alarm per loop per week at the sample period, 604,800 samples at 1 s and 3,360 at the
TEP's 3 min; 5,000 training samples per simulated loop (the TEP's 500 of ``d00``); structure
``auto`` (dead time up to 60 samples, 20 on the TEP's 500 samples); L = 20; CUSUM design shift
0.5 sigma and variance ratio 2; score blocks of 500 samples (50 on the TEP). Methods:

* ``window``: the paper's test through :class:`loopwatch.Detector` at the registry defaults;
* ``cusum``: the four CUSUMs (mean up/down, variance up/down), combined ARL0 = target;
* ``score``: the local-approach score test alone, ARL0 = target;
* ``combined``: the four CUSUMs and the score test, combined ARL0 = target;
* ``cusum_runner`` (plants only): the four CUSUMs as the daemon runs them, a
  :class:`~loopwatch.monitor.runner.LoopRunner` with ``test: {method: cusum}`` and the default
  ARL0 (a week at 1 s), its ``raised`` events counted (a crossing within ``off_delay`` samples
  of an active alarm of the same test raises nothing new). Its test records follow its
  training record after a gap of ``GAP`` samples (the daemon's warm-up refills the filters).

Usage: ``python benchmarks/detection_tests.py [--quick] [--seeds K] [--samples N] [--no-tep]``
(prints one JSON object; progress on stderr).
"""

from __future__ import annotations

import argparse
import gzip
import json
import sys
import time
from pathlib import Path

import numpy as np

from loopwatch import Detector, LoopSpec
from loopwatch.core.innovation import InnovationMonitor
from loopwatch.monitor.alarms import AlarmTracker
from loopwatch.monitor.runner import LoopRunner
from loopwatch.sim import plants
from loopwatch.sim.regulation import regulating_fopdt
from loopwatch.wire import SampleBlock

WEEK_S = 7 * 24 * 3600
GAP = 10  # samples of time between a runner's training and a test record (its gap rule: 5)
TRAIN = 5000
PLANTS = {
    # name: (constructor, the window test's model entry as a user would give it)
    "dc_motor": (lambda seed: plants.dc_motor(seed=seed), {"a": [-0.8930], "b": [0.1067], "nk": 1}),
    "fopdt_regulation": (lambda seed: regulating_fopdt(seed=seed), {"na": 1, "nb": 1, "nk": 6}),
    "sopdt": (lambda seed: plants.sopdt(seed=seed), {"na": 1, "nb": 1, "nk": 4}),
    # loopwatch-plant's: square-wave set point, white measurement noise only
    "fopdt": (lambda seed: plants.fopdt(seed=seed), {"na": 1, "nb": 1, "nk": 6}),
    # a level: its poles fault is a leak (sim.plants.integrating)
    "integrating": (lambda seed: plants.integrating(seed=seed), {"na": 1, "nb": 1, "nk": 4}),
    # the loop in regulation with a slower load (pole 0.99, the default's standard deviation):
    # docs/method.md, "Slow load disturbances"
    "slow_load": (
        lambda seed: regulating_fopdt(seed=seed, load_pole=0.99, load_std=0.032 * 0.0199**0.5),
        {"na": 1, "nb": 1, "nk": 6},
    ),
}
# (label, fault kind, magnitude: None is the plant's default)
FAULTS = (
    ("poles", "poles", None),
    ("gain_x1.3", "gain", 1.3),
    ("noise_x2", "noise", 2.0),
    ("bias", "bias", None),
    ("drift", "drift", None),
    ("stiction", "stiction", None),
)
METHODS = ("window", "cusum", "score", "combined")
TEP_DIR = Path(__file__).parent / "data" / "tep"
# XMV(k) -> XMEAS(j), from the data README (0-based columns: XMEAS(j) is j-1, XMV(k) is 40+k)
TEP_LOOPS = {
    "loop5": (5, 5),
    "loop7": (7, 12),
    "loop8": (8, 15),
    "loop10": (10, 21),
    "loop11": (11, 17),
    "loop18": (10, 9),
}


def tep_monitors(train: np.ndarray, arl0: float) -> dict[str, tuple[int, int, InnovationMonitor]]:
    """Each pair of :data:`TEP_LOOPS`: its input and output columns and its four CUSUMs fitted
    on ``train`` as the TEP experiments fit them (dead time up to 20, blocks of 50)."""
    out = {}
    for loop, (k, j) in TEP_LOOPS.items():
        cu, cy = 40 + k, j - 1
        out[loop] = (
            cu,
            cy,
            InnovationMonitor.fit(
                train[:, cu], train[:, cy], arl0=arl0, block=50, max_delay=20, score=False
            ),
        )
    return out


def monitors(u, y, arl0: float, **kw) -> dict[str, InnovationMonitor]:
    """The three new methods, each with its share of the target ARL0 (see the module doc)."""
    n_cusum = 4
    return {
        "cusum": InnovationMonitor.fit(u, y, arl0=arl0 * n_cusum / 5, **kw),
        "score": InnovationMonitor.fit(u, y, arl0=arl0 / 5, **kw),
        "combined": InnovationMonitor.fit(u, y, arl0=arl0, **kw),
    }


def alarm_times(method: str, mon: InnovationMonitor, u, y) -> list[int]:
    a = mon.alarms(u, y)
    keys = {
        "cusum": ("mean_up", "mean_down", "variance_up", "variance_down"),
        "score": ("score",),
        "combined": tuple(a),
    }[method]
    return sorted(k for key in keys for k in a[key])


def window_spec(entry: dict) -> LoopSpec:
    return LoopSpec.model_validate(
        {
            "model": entry,
            "undermodelling": {"lags": 20},
            "training": {"samples": TRAIN},
            "test": {"method": "window"},  # an entry of orders alone now gets the CUSUMs
        }
    )


def window_raised(det: Detector, u, y) -> list[int]:
    out = det.process(u, y)
    s = det.spec
    tracker = AlarmTracker(
        "x", on_delay=s.alarm.on_delay, off_delay=s.alarm.off_delay or s.test.window
    )
    tested = ~np.isnan(out.statistic)
    th = det.thresholds
    decisions = [("variance", out.alarm, out.statistic, th.lower, th.upper)]
    events = tracker.observe_many(decisions, tested, np.arange(len(out.alarm)))
    return [int(e["t"]) for e in events if e["kind"] == "raised"]


def runner_spec(lags: int, energy_input: str = "level") -> LoopSpec:
    return LoopSpec.model_validate(
        {
            "id": "bench/cusum",
            "model": {"na": "auto", "nb": "auto", "nk": "auto"},
            "undermodelling": {"lags": lags, "input": energy_input},
            "training": {"samples": TRAIN},
            "test": {"method": "cusum"},
        }
    )


def runner_trained(spec: LoopSpec, tr) -> dict:
    """A cusum runner's state after its training on ``tr`` (sample times 0, 1, ...), fed as the
    runner asks: a fit its record cannot support trains on (``training.max_samples``), so ``tr``
    should be that long. Its first ``training.samples`` are the record of a loop that is not
    extended."""
    r = LoopRunner(spec, "bench")
    k = 0
    while r.state == "training":
        counters = r.status()["counters"]
        need = counters["training_needed"] - counters["training_collected"]
        if k + need > len(tr.u):
            raise RuntimeError(f"the training record ({len(tr.u)}) is shorter than {k + need}")
        b = slice(k, k + need)
        out = r.feed(
            SampleBlock(np.arange(k, k + need, dtype=float), tr.u[b], tr.y[b], None, None, True)
        )
        k += need
        if out.fit:
            r.commission(r.train())
    if r.state != "monitoring":
        raise RuntimeError(f"cusum runner did not train: {r.reason}")
    return r.to_state()


def runner_events(spec: LoopSpec, state: dict, rec, block: int = 1000) -> list[tuple[int, str]]:
    """``(sample index in rec, test)`` of the ``raised`` events of a runner restored from
    ``state``, in time order. The record is not the training record's continuation (another
    seed): it starts after a gap in time, so that the daemon's warm-up refills the filters (the
    first ``max(lag, L) + 1`` samples are not tested), as a real discontinuity would."""
    r = LoopRunner(spec, "bench", state)
    t0 = state["last"]["t"] + 1 + GAP  # after the training record's last sample
    out = []
    for k in range(0, len(rec.u), block):
        t = t0 + np.arange(k, min(k + block, len(rec.u)), dtype=float)
        o = r.feed(SampleBlock(t, rec.u[k : k + block], rec.y[k : k + block], None, None, True))
        out += [(int(e["t"] - t0), str(e["test"])) for e in o.alarms if e["kind"] == "raised"]
    return sorted(out)


def runner_raised(spec: LoopSpec, state: dict, rec, **kw) -> list[int]:
    """The sample indices of :func:`runner_events`."""
    return [k for k, _ in runner_events(spec, state, rec, **kw)]


def plant_experiment(
    name: str, seeds, n: int, at: int, after: int, lags: int = 20, energy_input: str = "level"
) -> dict:
    make, entry = PLANTS[name]
    arl0 = WEEK_S  # dt = 1 s
    methods = (*METHODS, "cusum_runner")
    false = {m: 0 for m in methods}
    per_seed = {m: [] for m in methods}
    total = 0
    delays = {f[0]: {m: [] for m in methods} for f in FAULTS}
    rspec = runner_spec(lags, energy_input)
    change = rspec.undermodelling.input == "change"
    fits, unsupported = [], []
    by_test: dict[str, int] = {}
    for seed in seeds:
        # the runner may train on (training.max_samples); the others take the first TRAIN
        tr = make(1000 + seed).run(rspec.training.most())
        u, y = tr.u[:TRAIN], tr.y[:TRAIN]
        det = Detector(window_spec(entry)).fit(u, y)
        state = det.to_state()
        t0 = time.perf_counter()
        mons = monitors(u, y, arl0, lags=lags, input_change=change)
        fits.append((time.perf_counter() - t0) / 3)
        c = mons["combined"]
        if not c.supported:
            unsupported.append(c.reason)
        rstate = runner_trained(rspec, tr)
        test = make(2000 + seed).run(n)
        total += n
        per_seed["window"].append(len(window_raised(Detector.from_state(state), test.u, test.y)))
        for m in METHODS[1:]:
            per_seed[m].append(len(alarm_times(m, mons[m], test.u, test.y)))
        events = runner_events(rspec, rstate, test)
        per_seed["cusum_runner"].append(len(events))
        for _, name in events:
            by_test[name] = by_test.get(name, 0) + 1
        for m in methods:
            false[m] += per_seed[m][-1]
        for label, kind, mag in FAULTS:
            loop = make(3000 + seed)
            loop.schedule(plants.Fault(kind, at=at, magnitude=mag))
            rec = loop.run(at + after)
            hits = {"window": window_raised(Detector.from_state(state), rec.u, rec.y)}
            for m in METHODS[1:]:
                hits[m] = alarm_times(m, mons[m], rec.u, rec.y)
            hits["cusum_runner"] = runner_raised(rspec, rstate, rec)
            for m in methods:
                later = [k - at for k in hits[m] if k >= at]
                delays[label][m].append(later[0] if later else None)
        print(f"  {name} seed {seed}: false so far {false}", file=sys.stderr, flush=True)
    s = mons["combined"].structure
    return {
        "plant": name,
        "samples": total,
        "train": TRAIN,
        "arl0": arl0,
        "false_per_1e6": {m: false[m] * 1e6 / total for m in methods},
        "false_count": false,
        "false_count_per_seed": per_seed,
        "cusum_runner_by_test": by_test,
        "delay": delays,
        "fit_seconds_median": float(np.median(fits)),
        "structure_last_seed": {"na": s.na, "nb": s.nb, "nk": s.nk, "nd": s.nd},
        "undermodelling_input": rspec.undermodelling.input,
        "unsupported": unsupported,
    }


def _tep(name: str) -> np.ndarray:
    with gzip.open(TEP_DIR / name) as f:
        d = np.loadtxt(f)
    return d.T if d.shape[0] == 52 else d


def tep_experiment(energy_input: str = "level") -> dict:
    arl0 = WEEK_S / 180.0
    train = _tep("d00.dat.gz")
    runs = {
        "d00_te": _tep("d00_te.dat.gz"),
        "d01_te": _tep("d01_te.dat.gz"),
        "d04_te": _tep("d04_te.dat.gz"),
        "d14_te": _tep("d14_te.dat.gz"),
    }
    change = runner_spec(20, energy_input).undermodelling.input == "change"
    flags = {m: {r: np.zeros(960, bool) for r in runs} for m in METHODS}
    # the same, of the loops that alarm (trained and supported): what an operator sees
    alarming = {m: {r: np.zeros(960, bool) for r in runs} for m in METHODS}
    per_loop = {}
    for loop, (k, j) in TEP_LOOPS.items():
        cu, cy = 40 + k, j - 1
        u, y = train[:, cu], train[:, cy]
        spec = LoopSpec.model_validate(
            {
                "model": {"na": 2, "nb": 2, "nk": 1},
                "undermodelling": {"lags": 20},
                "training": {"samples": 480},
                "test": {"window": 50},
            }
        )
        det = Detector(spec).fit(u[:480], y[:480])
        state = det.to_state()
        try:
            mons = monitors(u, y, arl0, block=50, max_delay=20, input_change=change)
        except ValueError as exc:  # training_failed, reported with its reason
            per_loop[loop] = {"training_failed": str(exc)}
            mons = None
        info = {}
        for r, d in runs.items():
            out = Detector.from_state(state).process(d[:, cu], d[:, cy])
            fw = np.nan_to_num(out.alarm.astype(float)).astype(bool) & ~np.isnan(out.statistic)
            flags["window"][r] |= fw
            alarming["window"][r] |= fw
            info[r] = {"window": float(fw.mean())}
            if mons is not None:
                for m in METHODS[1:]:
                    f = mons[m].flags(d[:, cu], d[:, cy])
                    keys = {
                        "cusum": [x for x in f if x != "score"],
                        "score": ["score"],
                        "combined": list(f),
                    }[m]
                    fm = np.any([f[x] for x in keys], axis=0)
                    flags[m][r] |= fm
                    if mons[m].supported:
                        alarming[m][r] |= fm
                    info[r][m] = float(fm.mean())
        if mons is not None:
            s = mons["combined"].structure
            per_loop[loop] = {
                "structure": {"na": s.na, "nb": s.nb, "nk": s.nk, "nd": s.nd},
                "supported": mons["combined"].supported,
                "reason": mons["combined"].reason,
                "flagged": info,
            }

    def rates(f: dict) -> dict:
        return {
            "d00_te_flagged_any_loop": float(f["d00_te"].mean()),
            **{
                f"{r}_detection_rate": float(f[r][160:].mean())
                for r in ("d01_te", "d04_te", "d14_te")
            },
        }

    summary = {m: rates(flags[m]) for m in METHODS}
    summary.update({f"{m}_alarming_loops_only": rates(alarming[m]) for m in METHODS[1:]})
    return {
        "arl0": arl0,
        "train": len(train),
        "loops": per_loop,
        "summary": summary,
        "pca_reference": {
            "far_d00_te": {"T2": 0.014, "Q": 0.016},
            "detection": {
                "d01_te": {"T2": 0.992, "Q": 0.997},
                "d04_te": {"T2": 0.044, "Q": 0.962},
                "d14_te": {"T2": 0.842, "Q": 1.0},
            },
            "source": "Russell, Chiang and Braatz 2000, Tables 3-4",
        },
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="one seed, short records")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--samples", type=int, default=200_000, help="fault-free test samples per seed")
    p.add_argument(
        "--at",
        type=int,
        default=2150,
        help="fault onset (2150: on no square-wave edge, no multiple of 200 or 300)",
    )
    p.add_argument("--after", type=int, default=6000, help="samples simulated after the fault")
    p.add_argument("--plants", default=",".join(PLANTS))
    p.add_argument("--no-tep", action="store_true")
    p.add_argument(
        "--first-seed", type=int, default=0, help="seeds first-seed, first-seed + 1, ..."
    )
    p.add_argument(
        "--input",
        choices=("level", "change"),
        default="level",
        help="undermodelling.input of the new tests (default level, the spec's)",
    )
    p.add_argument(
        "--lags",
        type=int,
        default=20,
        help="L of the new tests' normalisation (0: innovation variance only)",
    )
    args = p.parse_args(argv)
    seeds = range(args.first_seed, args.first_seed + (1 if args.quick else args.seeds))
    n = 20_000 if args.quick else args.samples
    results = []
    for name in args.plants.split(","):
        print(name, file=sys.stderr, flush=True)
        results.append(plant_experiment(name, seeds, n, args.at, args.after, args.lags, args.input))
    out = {"seeds": len(seeds), "samples_per_seed": n, "lags": args.lags, "results": results}
    if not args.no_tep:
        out["tep"] = tep_experiment(args.input)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
