"""``loopwatch analyze``: replay a recorded CSV through one loop's detector, offline.

The loop is one registry entry (a YAML mapping validated by :class:`~loopwatch.spec.LoopSpec`).
The first ``training.samples`` automatic rows train the detector (:meth:`Detector.fit`), and
every row after them is tested, in one :meth:`Detector.process` call when no row is in manual
mode. The output has one row per tested row.

Input
-----
A header with the columns ``t``, ``u``, ``y`` (names are matched without surrounding blanks and
case), optionally ``r`` (a finite number, read for ``loopwatch assess``; the detector needs only
``u`` and ``y``) and ``mode``; any other column is ignored. ``t``, ``u`` and ``y`` must be finite numbers and ``t``
must increase strictly. Blank lines are skipped and not counted: row N is the N-th data row.

Manual mode
-----------
``mode`` is ``auto``, ``manual`` (in any case) or empty (automatic). Manual rows are excluded
from training and from the test, but not from the model's history: the ARX model describes the
process, whoever sets ``u``, so the samples of a manual stretch are passed through the detector
to keep the model's past inputs and outputs right, and their results are dropped. The window
is then emptied (:meth:`Detector.reset_window`), because a window that spans a manual stretch
would mix two operating regimes; so the statistic is empty again for the ``N - 1`` automatic
rows that follow. Manual rows are written to the output with ``mode`` ``manual`` and all
other fields but ``t`` empty. Leading manual rows are skipped; the training rows must then be
consecutive automatic rows, because training across a manual stretch would splice two records.

Output
------
``t,residual,variance,statistic,lower,upper,alarm,mean_statistic,mean_lower,mean_upper,
mean_alarm,mode`` with floats at full precision (``repr``). ``alarm`` is 1 when the variance
test (11) rejects H0 and ``mean_alarm`` when the mean test does; both are 0 while the window is
filling, when ``statistic`` and ``mean_statistic`` are empty.

With ``test.method: cusum``
--------------------------
The loop is trained as the daemon trains it (:class:`~loopwatch.core.cusum_detector.CusumDetector`:
structure, ARARX model, calibrated CUSUMs; the ARL0's default from the training rows' median
sample period; a record that cannot support the loop extended, doubling, up to
``training.max_samples``, while the rows after it are automatic and one is left to test) and
the same columns mean what the stats do for that method (``docs/protocol.md``): the innovation
and its variance, ``statistic`` and ``mean_statistic`` the larger variance and mean CUSUM as a
fraction of its threshold (``lower`` empty, ``upper`` 1), ``alarm`` and ``mean_alarm`` a
crossing at the row.

Every loop of a registry (``--registry``)
-----------------------------------------
``loopwatch analyze --registry PLANT.yaml --csv EXPORT.csv --out DIR`` (or ``--parquet``, with
pyarrow): a historian's wide export, a time column (``--time-column``, default the first) and
one column per tag. Each registry entry names its columns under ``columns: {u, y, r, mode}``
(``r`` and ``mode`` optional); every value a loop uses must be a finite number (a blank cell is
an error naming the row and the column, not a skipped sample). Each loop is trained and tested
as above; in ``DIR``: ``loops/<loop id>.csv`` (each loop's OUT.csv), ``summary.csv`` ranked worst
first (:func:`rank`; columns :data:`SUMMARY_COLUMNS`, then the loop assessments of the whole
record, :func:`assessed`) and ``report.md`` with one PNG per loop (``plots/``, unless
``--no-plots``). A loop whose training fails is reported ``failed`` with its reason.
A Parquet export is read a loop at a time (only that loop's columns), so memory does not grow
with the plant; ``--jobs N`` analyses the loops in N worker processes, with the same outputs
as ``--jobs 1`` (the default: one loop after another in this process).

Errors
------
A bad spec, CSV or training set exits with status 2 and one line on stderr that names the
file, and for the CSV the row and the column, e.g.
``IN.csv: row 17, column 'u': 'abc' is not a number`` or ``LOOP.yaml: model.a: ...``.
"""

from __future__ import annotations

import argparse
import csv
import ctypes
import math
import os
import signal
import sys
import time
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from loopwatch.assess import score
from loopwatch.commands.args import HelpFormatter
from loopwatch.commands.figures import pyplot, save
from loopwatch.commands.inputs import (
    InputError,
    Samples,
    WideRecord,
    assess_samples,
    load_spec,
    read_registry,
    read_samples,
    reason,
)
from loopwatch.core.cusum_detector import MEAN_BITS, VARIANCE_BITS, CusumDetector
from loopwatch.core.detector import Detector
from loopwatch.core.estimation import EstimationError
from loopwatch.core.structure import bic_noise_order
from loopwatch.spec import LoopSpec

FIELDS = (
    "residual",
    "variance",
    "statistic",
    "lower",
    "upper",
    "alarm",
    "mean_statistic",
    "mean_lower",
    "mean_upper",
    "mean_alarm",
)
OUTPUT_COLUMNS = ("t", *FIELDS, "mode")
#: the summary of ``--registry``, before the assessments' columns
SUMMARY_COLUMNS = (
    "rank",
    "loop",
    "state",
    "alarms",
    "first_alarm_t",
    "rejected_share",
    "tested",
    "error",
)

EPILOG = """\
IN.csv: a header with t,u,y (required), r and mode (optional); other columns are ignored.
  t, u, y must be finite numbers, t strictly increasing. Blank lines are skipped; row N in
  messages is the N-th data row.
mode: 'auto', 'manual' (any case) or empty (= auto). Manual rows are excluded from training
  and from the test: they only advance the model's history, the window restarts after them
  (statistic empty for N-1 rows), and they appear in OUT.csv with mode 'manual' and empty
  fields. Leading manual rows are skipped; the training.samples rows after them must all be
  automatic.
OUT.csv: one row per tested row: t,residual,variance,statistic,lower,upper,alarm,
  mean_statistic,mean_lower,mean_upper,mean_alarm,mode. alarm is 1 when (11) rejects H0,
  mean_alarm when the mean test does; statistic and mean_statistic are empty until the window
  is full. Floats are written at full precision. With test.method cusum: the innovation, its
  variance, the larger variance (mean) CUSUM over its threshold (band: empty to 1), and a
  crossing at the row.
Exit status: 0 on success, 2 on a bad spec, CSV or training set (one message on stderr naming
  the file, row and column).
"""


def training_rows(manual: np.ndarray, samples: int, name: str, spec_name: str) -> tuple[int, int]:
    """``(start, stop)``: the training rows, ``samples`` automatic rows after any manual ones.

    Raises
    ------
    InputError
        When too few rows are left, or a manual row falls among the training rows.

    >>> training_rows(np.array([True, False, False, False, False]), 3, "IN.csv", "LOOP.yaml")
    (1, 4)
    """
    auto = np.flatnonzero(~manual)
    start = int(auto[0]) if auto.size else len(manual)
    stop = start + samples
    if stop >= len(manual):
        skipped = f" after {start} leading manual rows" if start else ""
        raise InputError(
            f"{name}: {len(manual)} data rows{skipped}, but training.samples is "
            f"{samples} (in {spec_name}) and at least one row more is needed to test"
        )
    inside = np.flatnonzero(manual[start:stop])
    if inside.size:
        row = start + int(inside[0]) + 1
        raise InputError(
            f"{name}: row {row}, column 'mode': a manual row among the training rows "
            f"{start + 1}-{stop}; training needs training.samples = {samples} "
            f"consecutive automatic rows (in {spec_name})"
        )
    return start, stop


# -- the replay --------------------------------------------------------------------------------


def replay(
    det: Detector, u: np.ndarray, y: np.ndarray, manual: np.ndarray
) -> dict[str, np.ndarray]:
    """Test the samples; one float array per field of :data:`FIELDS`, NaN on manual rows.

    The alarms are 0.0 or 1.0 (NaN on manual rows), so that every field has the same type.
    Manual rows carry the model's history on, and the window restarts after them.
    """
    batch = det.process(u, y, tested=~manual)
    out = {f: np.array(getattr(batch, f), float) for f in FIELDS}
    for f in FIELDS:
        out[f][manual] = np.nan
    return out


def episodes(alarm: np.ndarray) -> int:
    """How many runs of alarms there are (what an operator would see as separate alarms).

    >>> episodes(np.array([0, 1, 1, 0, 1, np.nan, 1]))
    3
    """
    on = np.nan_to_num(np.asarray(alarm, float)) > 0.5
    return int(on[0] + np.sum(on[1:] & ~on[:-1])) if on.size else 0


def _cell(value: float) -> str:
    # repr is the shortest string that reads back as the same float
    return "" if value != value else repr(value)


def _texts(values: np.ndarray) -> list[str]:
    """The cells of one float column, as :func:`_cell` writes them.

    Formatting floats is most of OUT.csv's cost, and some columns (the thresholds) hold a few
    values: those are formatted once each. Distinct values are found on the bits, so that
    ``-0.0`` and ``0.0`` stay apart as their reprs do.

    >>> _texts(np.array([0.5, -0.0, 0.5, np.nan, 0.0, 0.5]))
    ['0.5', '-0.0', '0.5', '', '0.0', '0.5']
    """
    values = np.ascontiguousarray(values, dtype=np.float64)
    bits, inverse = np.unique(values.view(np.int64), return_inverse=True)
    if 2 * len(bits) > len(values):
        return [_cell(v) for v in values.tolist()]
    cells = np.array([_cell(v) for v in bits.view(np.float64).tolist()], dtype=object)
    return cells[inverse.reshape(-1)].tolist()


def write_output(
    path: str | Path, t: np.ndarray, fields: dict[str, np.ndarray], manual: np.ndarray
) -> None:
    """Write OUT.csv (columns :data:`OUTPUT_COLUMNS`).

    The bytes are what ``csv.writer`` writes (no cell needs quoting: numbers and two words),
    made a column at a time: a historian import writes 10^8 cells."""
    flags = {"alarm", "mean_alarm"}
    manual = np.asarray(manual, bool)
    columns = [[repr(v) for v in t.tolist()]]
    for f in FIELDS:
        if f in flags:
            text = np.where(np.nan_to_num(fields[f]) > 0.5, "1", "0").tolist()
        else:
            text = _texts(fields[f])
        columns.append(
            [("" if m else v) for v, m in zip(text, manual.tolist())] if manual.any() else text
        )
    columns.append(np.where(manual, "manual", "auto").tolist())
    with open(path, "w", newline="", encoding="utf-8") as fh:
        fh.write(",".join(OUTPUT_COLUMNS) + "\r\n")
        fh.writelines(",".join(row) + "\r\n" for row in zip(*columns))


def first_alarm(samples: Samples, stop: int, first: np.ndarray) -> str:
    """The summary's last line: the first alarm's time and row (``first``: the tested rows in
    alarm, from the end of training ``stop``)."""
    if not first.size:
        return "  no alarm"
    i = stop + int(first[0])
    return f"  first alarm at t={float(samples.t[i])!r} (row {i + 1})"


def structure_line(chosen: dict) -> str:
    """The summary's line for orders chosen on the training data: the choice and the best few
    candidates of each search (its criterion values, lower is better), and where the noise
    order is not BIC's, why (``core.noise.select_noise_order``)."""
    criteria = dict(chosen["criteria"])
    refused = criteria.pop("noise_order_refused", None)
    best = {
        k: sorted(v.items(), key=lambda kv: kv[1])[:3]
        for k, v in criteria.items()
        if isinstance(v, dict)
    }
    short = bic_noise_order(criteria)
    short = chosen["nd"] if short is None else short
    noise = f"noise order {chosen['nd']}"
    if short != chosen["nd"]:
        noise += f", raised from BIC's {short} until white at low frequencies"
    if refused:
        noise += f"; order {refused['order']} refused: a noise pole of {refused['pole']}"
    return (
        f"  structure chosen: na={chosen['na']} nb={chosen['nb']} "
        f"nk={chosen['nk']} ({noise}); best candidates: "
        + "; ".join(f"{k} " + ", ".join(f"{c}={v:.1f}" for c, v in b) for k, b in best.items() if b)
    )


def summary(
    det: Detector, samples: Samples, train: tuple[int, int], fields: dict, names: tuple[str, str]
) -> str:
    """The short report printed on stderr."""
    p = det.params()
    m, th = p["model"], p["thresholds"]
    start, stop = train
    tested = samples.manual[stop:]
    full = ~np.isnan(fields["statistic"])
    alarm = fields["alarm"]
    first = np.flatnonzero(alarm > 0.5)
    spec = det.spec
    lines = [
        f"loopwatch analyze: {names[0]} -> {names[1]}",
        f"  trained on rows {start + 1}-{stop}: model a={m['a']} b={m['b']} nk={m['nk']} "
        f"u0={m['u0']:.6g} y0={m['y0']:.6g} ({'identified' if spec.model.identified else 'given'})",
        f"  {p['estimator']} estimate: sigma_w2={p['sigma_w2']:.6g} alpha={p['alpha']:.6g} "
        f"lambda={p['lambda']:.6g}" + "".join(f"; {b}" for b in p["on_bound"]),
        f"  thresholds ({th['calibration']}, N={spec.test.window}, level {spec.test.level:g}): "
        f"S in [{th['lower']:.6g}, {th['upper']:.6g}], M in [{th['mean_lower']:.6g}, "
        f"{th['mean_upper']:.6g}]",
        f"  tested {len(tested)} rows ({int(tested.sum())} manual, skipped), "
        f"{int(full.sum())} with a full window",
    ]
    chosen = p["training"].get("structure")
    if chosen is not None:
        lines.insert(2, structure_line(chosen))
    if full.any():
        lines.append(
            f"  (11) rejects H0 in {np.mean(alarm[full] > 0.5):.2%} of the full windows "
            f"({episodes(alarm)} alarm episodes); the mean test in "
            f"{np.mean(fields['mean_alarm'][full] > 0.5):.2%}"
        )
    lines.append(first_alarm(samples, stop, first))
    return "\n".join(lines)


def plot(path: str | Path, t: np.ndarray, fields: dict[str, np.ndarray], window: int) -> None:
    """Draw the statistic against its band and the residual over ``t`` into a PNG."""
    plt = pyplot()
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    ax1.plot(t, fields["statistic"], lw=0.8, label=f"S(N), N = {window}")
    ax1.plot(t, fields["upper"], "k-", lw=1.0, label="upper")
    ax1.plot(t, fields["lower"], "k--", lw=1.0, label="lower")
    alarm = np.nan_to_num(fields["alarm"]) > 0.5
    if alarm.any():
        ax1.fill_between(
            t,
            0,
            1,
            where=alarm,
            transform=ax1.get_xaxis_transform(),
            color="tab:red",
            alpha=0.15,
            lw=0,
            label="H0 rejected",
        )
    stat = fields["statistic"]
    if np.isfinite(stat).any() and np.nanmax(stat) > 10 * np.nanmax(fields["upper"]):
        ax1.set_yscale("log")  # a fault can lift S by orders of magnitude
    ax1.set_ylabel("statistic")
    ax1.legend(loc="upper left", fontsize="small")
    ax2.plot(t, fields["residual"], lw=0.6)
    ax2.set_ylabel("residual")
    ax2.set_xlabel("t")
    save(fig, path)


# -- command line ------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``loopwatch analyze``."""
    parser.formatter_class = HelpFormatter
    parser.epilog = EPILOG
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument(
        "--spec", metavar="LOOP.yaml", help="one loop entry (model, undermodelling, training, test)"
    )
    which.add_argument(
        "--registry",
        metavar="PLANT.yaml",
        help="every loop of a registry file, from a historian's wide export: each entry "
        "names its tag columns under columns: {u, y, r, mode}",
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "--csv", metavar="IN.csv", help="the recorded samples (with --registry: a wide CSV)"
    )
    source.add_argument(
        "--parquet",
        metavar="IN.parquet",
        help="with --registry: a wide Parquet file (needs pyarrow, extra 'parquet')",
    )
    parser.add_argument(
        "--out",
        required=True,
        metavar="OUT",
        help="the per-sample results: a CSV file with --spec, a directory with --registry",
    )
    parser.add_argument(
        "--plot",
        metavar="OUT.png",
        help="draw the statistic with its band, and the residual (needs matplotlib)",
    )
    parser.add_argument(
        "--time-column",
        metavar="NAME",
        help="with --registry: the time column (default: the first column)",
    )
    parser.add_argument(
        "--no-plots", action="store_true", help="with --registry: no PNG per loop in the report"
    )
    parser.add_argument(
        "--jobs",
        type=_jobs,
        default=1,
        metavar="N",
        help="with --registry: analyse the loops in N worker processes (default 1: one after "
        "another in this process); the outputs are the same whatever N",
    )


def _jobs(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number of processes >= 1, got {text!r}")
    return n


def analyze(spec_path, csv_path, out_path, plot_path=None) -> str:
    """Do the whole of ``loopwatch analyze``; returns the summary.

    Raises
    ------
    InputError
        On a bad spec, CSV or training set, and when an output cannot be written.
    """
    spec_name, csv_name = str(spec_path), str(csv_path)
    if plot_path is not None:
        try:
            pyplot()  # fail before the work, not after it
        except RuntimeError as exc:
            raise InputError(f"--plot: {exc}") from None
    spec = load_spec(spec_path)
    samples = read_samples(csv_path)
    det, (start, stop), fields = train_and_test(spec, samples, csv_name, spec_name)
    test = slice(stop, None)
    try:
        write_output(out_path, samples.t[test], fields, samples.manual[test])
    except OSError as exc:
        raise InputError(f"{out_path}: cannot write: {reason(exc)}") from None
    if plot_path is not None:
        try:
            plot(plot_path, samples.t[test], fields, spec.test.window)
        except OSError as exc:
            raise InputError(f"{plot_path}: cannot write: {reason(exc)}") from None
    report = summary_cusum if isinstance(det, CusumDetector) else summary
    return report(det, samples, (start, stop), fields, (csv_name, str(out_path)))


def train_and_test(spec: LoopSpec, samples: Samples, csv_name: str, spec_name: str):
    """Train on the first automatic rows, test the rest: ``(detector, (start, stop), fields)``."""
    start, stop = training_rows(samples.manual, spec.training.samples, csv_name, spec_name)
    if spec.test.method == "cusum":
        return _train_and_test_cusum(spec, samples, (start, stop), csv_name)
    det = Detector(spec)
    try:
        det.fit(samples.u[start:stop], samples.y[start:stop])
    except (EstimationError, ValueError) as exc:
        raise InputError(f"{csv_name}: training rows {start + 1}-{stop}: {exc}") from None
    test = slice(stop, None)
    return det, (start, stop), replay(det, samples.u[test], samples.y[test], samples.manual[test])


# -- test.method cusum -------------------------------------------------------------------------


def _train_and_test_cusum(spec: LoopSpec, samples: Samples, rows: tuple[int, int], csv_name: str):
    start, stop = rows
    t = samples.t[start:stop]
    period = float(np.median(np.diff(t))) if len(t) > 1 else None
    earlier = None
    while True:
        det = CusumDetector(spec)
        try:
            det.fit(samples.u[start:stop], samples.y[start:stop], period=period, earlier=earlier)
        except (EstimationError, ValueError) as exc:
            raise InputError(f"{csv_name}: training rows {start + 1}-{stop}: {exc}") from None
        # a record that does not support the loop trains on, as the daemon's does, while the
        # file has the automatic rows for it and one more to test
        longer = spec.training.extended(stop - start)
        if (
            det.supported
            or longer is None
            or start + longer >= len(samples.manual)
            or samples.manual[stop : start + longer].any()
        ):
            break
        earlier, stop = (det.monitor.gain if det.monitor is not None else None), start + longer
    test = slice(stop, None)
    fields = replay_cusum(det, samples.u[test], samples.y[test], samples.manual[test])
    return det, (start, stop), fields


def replay_cusum(
    det: CusumDetector, u: np.ndarray, y: np.ndarray, manual: np.ndarray
) -> dict[str, np.ndarray]:
    """:func:`replay` for the cusum method (the fields of docs/protocol.md, "Statistics out"):
    ``statistic`` and ``mean_statistic`` the larger variance and mean CUSUM as a fraction of its
    threshold (band: nil to 1), ``alarm`` and ``mean_alarm`` a crossing at the row. Manual rows
    carry the filters on and leave the CUSUMs where they are."""
    e, var, _, mask, vstat, mstat = det.process(u, y, ~manual)
    n = len(e)
    if not det.supported:
        mask = np.zeros(n, np.int64)  # the training cannot support the ARL0: no alarm
    out = {
        "residual": e,
        "variance": var,
        "statistic": vstat,
        "lower": np.full(n, np.nan),
        "upper": np.ones(n),
        "alarm": ((mask & VARIANCE_BITS) != 0).astype(float),
        "mean_statistic": mstat,
        "mean_lower": np.full(n, np.nan),
        "mean_upper": np.ones(n),
        "mean_alarm": ((mask & MEAN_BITS) != 0).astype(float),
    }
    for f in FIELDS:
        out[f][manual] = np.nan
    return out


def summary_cusum(
    det: CusumDetector,
    samples: Samples,
    train: tuple[int, int],
    fields: dict,
    names: tuple[str, str],
) -> str:
    """:func:`summary` for the cusum method."""
    p = det.params()
    s, m = p["structure"], p["model"]
    start, stop = train
    tested = samples.manual[stop:]
    crossed = np.nan_to_num(np.fmax(fields["alarm"], fields["mean_alarm"])) > 0.5
    first = np.flatnonzero(crossed)
    lines = [
        f"loopwatch analyze: {names[0]} -> {names[1]}",
        f"  trained on rows {start + 1}-{stop}: cusum on the whitened innovations, ARARX "
        f"na={s['na']} nb={s['nb']} nk={s['nk']} nd={s['nd']}, a={m['a']} b={m['b']} d={m['d']}",
        f"  arl0 {p['arl0']:.0f} samples; thresholds "
        + ", ".join(f"{k} {h:.4g}" for k, h in p["thresholds"].items())
        + ("" if p["supported"] else f"; NOT ALARMING: {p['reason']}"),
        f"  tested {len(tested)} rows ({int(tested.sum())} manual, skipped)",
        f"  crossings: {int(np.nansum(fields['alarm']))} of the variance tests, "
        f"{int(np.nansum(fields['mean_alarm']))} of the mean tests",
    ]
    if det.spec.model.selected:
        lines.insert(2, structure_line(s))
    if stop - start > det.spec.training.samples:
        lines.insert(
            2,
            f"  training extended from {det.spec.training.samples} to {stop - start} rows "
            f"(training.max_samples {det.spec.training.most()}): the shorter record did not "
            "support the loop",
        )
    lines.append(first_alarm(samples, stop, first))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run ``loopwatch analyze``; 0 on success, 2 on bad input (one message on stderr)."""
    if args.registry is not None:
        try:
            report = analyze_registry(
                args.registry,
                args.csv,
                args.parquet,
                args.out,
                plots=not args.no_plots,
                time_column=args.time_column,
                jobs=args.jobs,
            )
        except InputError as exc:
            print(exc, file=sys.stderr)
            return 2
        print(report, file=sys.stderr)
        return 0
    if args.csv is None or args.parquet is not None:
        print(
            "loopwatch analyze: --spec reads --csv IN.csv (--parquet goes with --registry)",
            file=sys.stderr,
        )
        return 2
    if args.jobs != 1:
        print(
            "loopwatch analyze: --jobs goes with --registry (--spec is one loop)", file=sys.stderr
        )
        return 2
    try:
        report = analyze(args.spec, args.csv, args.out, args.plot)
    except InputError as exc:
        print(exc, file=sys.stderr)
        return 2
    print(report, file=sys.stderr)
    return 0


# -- every loop of a registry, from a historian's wide export (--registry) ---------------------


def _file_of(loop: str) -> str:
    return loop  # loop ids are '/'-separated safe chunks: they make nested paths as they are


@dataclass(frozen=True)
class _Job:
    """What every loop of one ``analyze --registry`` run shares (sent once to each worker)."""

    name: str
    registry: str
    out: Path
    plots: bool
    sample_time: float


def _analyse_loop(job: _Job, loop: str, spec: LoopSpec, samples: Samples) -> dict:
    """One loop of ``--registry``: train, test, write its OUT.csv (and PNG); its summary row."""
    t, manual, out = samples.t, samples.manual, job.out
    row = {
        "loop": loop,
        "state": "failed",
        "alarms": 0,
        "first_alarm_t": None,
        "rejected_share": None,
        "tested": 0,
        "error": None,
    }
    try:
        det, (_, stop), fields = train_and_test(spec, samples, job.name, job.registry)
    except InputError as exc:
        row["error"] = str(exc)
        row.update(assessed(spec, samples, job.sample_time))
        return row
    test = slice(stop, None)
    path = out / "loops" / f"{_file_of(loop)}.csv"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_output(path, t[test], fields, manual[test])
    except OSError as exc:
        raise InputError(f"{path}: cannot write: {reason(exc)}") from None
    alarm = fields["alarm"]
    if spec.test.method == "cusum":
        alarm = np.fmax(alarm, fields["mean_alarm"])  # all four CUSUMs alarm
    full = ~np.isnan(fields["statistic"])
    first = np.flatnonzero(alarm > 0.5)
    row.update(
        state="alarm" if alarm[-1] > 0.5 else "monitoring",
        alarms=episodes(alarm),
        first_alarm_t=float(t[stop + first[0]]) if first.size else None,
        rejected_share=float(np.mean(alarm[full] > 0.5)) if full.any() else None,
        tested=int((~manual[test]).sum()),
    )
    row.update(assessed(spec, samples, job.sample_time))
    if job.plots:
        png = out / "plots" / f"{_file_of(loop)}.png"
        try:
            png.parent.mkdir(parents=True, exist_ok=True)
            plot(png, t[test], fields, spec.test.window)
        except OSError as exc:
            raise InputError(f"{png}: cannot write: {reason(exc)}") from None
        row["plot"] = str(png.relative_to(out))
    return row


_worker_job: _Job | None = None


def _worker_start(job: _Job, parent: int) -> None:
    global _worker_job
    _worker_job = job
    if sys.platform.startswith("linux"):
        # a worker outlives an analyze killed by a signal (no cleanup runs): have the kernel end it
        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # killed before the line above: nobody to work for
        os._exit(1)


def _worker_loop(loop: str, spec: LoopSpec, samples: Samples) -> dict:
    assert _worker_job is not None, "the pool's initializer sets the job"
    return _analyse_loop(_worker_job, loop, spec, samples)


def _rows(job: _Job, record: WideRecord, jobs: int, reading: list[float]) -> list[dict]:
    """The summary rows in the registry's order: one loop after another, or ``jobs`` worker
    processes (each loop's results do not depend on where it ran). ``reading`` collects the
    seconds spent reading columns (in this process, one loop at a time, whatever ``jobs``)."""

    def read(loop):
        began = time.perf_counter()
        samples = record.samples(loop)
        reading.append(time.perf_counter() - began)
        return samples

    if jobs == 1:
        return [_analyse_loop(job, loop, spec, read(loop)) for loop, spec in record.specs.items()]
    # spawn, not fork: this process has pyarrow's threads; at most 2 loops a worker in flight,
    # so that no more than a few loops' columns are in memory
    pool = ProcessPoolExecutor(
        jobs,
        mp_context=get_context("spawn"),
        initializer=_worker_start,
        initargs=(job, os.getpid()),
    )
    rows, pending = [], deque()
    try:
        for loop, spec in record.specs.items():
            pending.append(pool.submit(_worker_loop, loop, spec, read(loop)))
            while len(pending) >= 2 * jobs:
                rows.append(pending.popleft().result())
        rows += [f.result() for f in pending]
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return rows


def analyze_registry(
    registry,
    csv_path,
    parquet_path,
    out_dir,
    *,
    plots: bool = True,
    time_column: str | None = None,
    jobs: int = 1,
) -> str:
    """Do the whole of ``analyze --registry``; returns the printed summary.

    ``jobs`` worker processes analyse the loops (1: this process, one after another); the
    outputs are the same whatever ``jobs``."""
    started = time.perf_counter()
    record = read_registry(registry, csv_path, parquet_path, time_column, "analyze --registry")
    name, t = record.name, record.t
    read = time.perf_counter() - started
    sample_time = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    out = Path(out_dir)
    try:
        (out / "loops").mkdir(parents=True, exist_ok=True)
        if plots:
            (out / "plots").mkdir(exist_ok=True)
    except OSError as exc:
        raise InputError(
            f"{out}: cannot create the output directory: {exc.strerror or exc}"
        ) from None
    job = _Job(name, str(registry), out, plots, sample_time)
    reading: list[float] = []
    ranked = rank(_rows(job, record, jobs, reading))
    write_summary(out / "summary.csv", ranked)
    write_report(out / "report.md", ranked, name, str(registry))
    read += sum(reading)
    done = time.perf_counter() - started
    alarmed = sum(r["alarms"] > 0 for r in ranked)
    failed = sum(r["state"] == "failed" for r in ranked)
    return (
        f"loopwatch analyze: {len(ranked)} loops of {registry} from {name} ({len(t)} rows) -> {out}\n"
        f"  {alarmed} with alarms, {failed} failed to train; read in {read:.1f} s, "
        f"analysed in {done - read:.1f} s\n"
        f"  summary: {out / 'summary.csv'}, report: {out / 'report.md'}"
    )


def assessed(spec: LoopSpec, samples: Samples, sample_time: float) -> dict:
    """The loop assessments of the whole record (``docs/assessments.md``), as summary columns;
    the dead time is ``assess.dead_time`` or the model's ``nk``, the limits ``quality.u_min``
    and ``u_max`` when both are given."""
    a = assess_samples(samples, "", spec=spec, sample_time=sample_time)
    osc, sti = a["oscillation"], a["stiction"]
    return {
        "assess_score": score(a),
        "service_factor": a["service_factor"],
        "oscillating": None if osc is None else osc["detected"],
        "period_s": None if osc is None or not osc["detected"] else osc["period_s"],
        "stiction": None if sti is None else sti["detected"],
        "stiction_index": None if sti is None else sti["index"],
        "harris_index": a["harris_index"],
    }


def rank(rows: list[dict]) -> list[dict]:
    """Worst first: an alarm standing at the end, then alarm episodes, then the assessments'
    score, then the rejecting share; loops that failed to train last.

    >>> [r["loop"] for r in rank([
    ...     {"loop": "a", "state": "monitoring", "alarms": 0, "assess_score": 1.2, "rejected_share": 0.0},
    ...     {"loop": "b", "state": "alarm", "alarms": 1, "assess_score": 0.0, "rejected_share": 0.2},
    ...     {"loop": "c", "state": "failed", "alarms": 0, "assess_score": 2.0, "rejected_share": None},
    ...     {"loop": "d", "state": "monitoring", "alarms": 3, "assess_score": 0.0, "rejected_share": 0.1},
    ...     {"loop": "e", "state": "monitoring", "alarms": 0, "assess_score": 0.1, "rejected_share": 0.0}])]
    ['b', 'd', 'a', 'e', 'c']
    """

    def key(r):
        return (
            r["state"] == "failed",
            r["state"] != "alarm",
            -r["alarms"],
            -(r.get("assess_score") or 0.0),
            -(r["rejected_share"] or 0.0),
        )

    ranked = sorted(rows, key=key)
    return [{"rank": i + 1, **r} for i, r in enumerate(ranked)]


def _columns(rows: list[dict]) -> list[str]:
    extra = [k for r in rows for k in r if k not in SUMMARY_COLUMNS and k != "plot"]
    return [*SUMMARY_COLUMNS, *dict.fromkeys(extra)]


def _text(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return str(v)


def write_summary(path: Path, rows: list[dict]) -> None:
    columns = _columns(rows)
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(columns)
        for r in rows:
            w.writerow([_text(r.get(c)) for c in columns])


def write_report(path: Path, rows: list[dict], source: str, registry: str) -> None:
    columns = [c for c in _columns(rows) if c != "error"]
    lines = [
        f"# loopwatch: bad actors of {source}",
        "",
        f"{len(rows)} loops of `{registry}`, worst first. Each loop was trained on its first "
        "`training.samples` automatic rows and tested on the rest (`loops/<loop>.csv`).",
        "",
        "| " + " | ".join(columns) + " |",
        "|" + "---|" * len(columns),
    ]
    for r in rows:
        cells = [
            _text(r.get(c)) if c != "rejected_share" or r.get(c) is None else f"{r[c]:.2%}"
            for c in columns
        ]
        lines.append("| " + " | ".join(cells) + " |")
    failed = [r for r in rows if r.get("error")]
    if failed:
        lines += ["", "## Not analysed", ""] + [f"- `{r['loop']}`: {r['error']}" for r in failed]
    plotted = [r for r in rows if r.get("plot")]
    if plotted:
        lines += ["", "## Loops", ""]
        for r in plotted:
            lines += [
                f"### {r['rank']}. {r['loop']} ({r['state']}, {r['alarms']} alarms)",
                "",
                f"![{r['loop']}]({r['plot']})",
                "",
            ]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
