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

Errors
------
A bad spec, CSV or training set exits with status 2 and one line on stderr that names the
file, and for the CSV the row and the column, e.g.
``IN.csv: row 17, column 'u': 'abc' is not a number`` or ``LOOP.yaml: model.a: ...``.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

import numpy as np

from loopwatch.commands.args import HelpFormatter
from loopwatch.commands.figures import pyplot, save
from loopwatch.commands.inputs import InputError, Samples, load_spec, read_samples, reason
from loopwatch.core.detector import Detector
from loopwatch.core.estimation import EstimationError

FIELDS = ("residual", "variance", "statistic", "lower", "upper", "alarm", "mean_statistic",
          "mean_lower", "mean_upper", "mean_alarm")
OUTPUT_COLUMNS = ("t", *FIELDS, "mode")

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
  is full. Floats are written at full precision.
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
        raise InputError(f"{name}: {len(manual)} data rows{skipped}, but training.samples is "
                         f"{samples} (in {spec_name}) and at least one row more is needed to test")
    inside = np.flatnonzero(manual[start:stop])
    if inside.size:
        row = start + int(inside[0]) + 1
        raise InputError(f"{name}: row {row}, column 'mode': a manual row among the training rows "
                         f"{start + 1}-{stop}; training needs training.samples = {samples} "
                         f"consecutive automatic rows (in {spec_name})")
    return start, stop


# -- the replay --------------------------------------------------------------------------------

def replay(det: Detector, u: np.ndarray, y: np.ndarray, manual: np.ndarray) -> dict[str, np.ndarray]:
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
    return "" if math.isnan(value) else repr(float(value))


def write_output(path: str | Path, t: np.ndarray, fields: dict[str, np.ndarray],
                 manual: np.ndarray) -> None:
    """Write OUT.csv (columns :data:`OUTPUT_COLUMNS`)."""
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(OUTPUT_COLUMNS)
        columns = [fields[f].tolist() for f in FIELDS]
        flags = {"alarm", "mean_alarm"}
        for i, tk in enumerate(t.tolist()):
            if manual[i]:
                w.writerow([repr(tk), *[""] * len(FIELDS), "manual"])
                continue
            cells = [str(int(col[i])) if f in flags else _cell(col[i])
                     for f, col in zip(FIELDS, columns)]
            w.writerow([repr(tk), *cells, "auto"])


def summary(det: Detector, samples: Samples, train: tuple[int, int], fields: dict,
            names: tuple[str, str]) -> str:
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
        # 'auto' orders: the choice and the best few candidates of each search
        best = {k: sorted(v.items(), key=lambda kv: kv[1])[:3]
                for k, v in chosen["criteria"].items()}
        lines.insert(2, f"  structure chosen: na={chosen['na']} nb={chosen['nb']} "
                        f"nk={chosen['nk']} (noise order {chosen['nd']}); best candidates: "
                        + "; ".join(f"{k} " + ", ".join(f"{c}={v:.1f}" for c, v in b)
                                    for k, b in best.items() if b))
    if full.any():
        lines.append(f"  (11) rejects H0 in {np.mean(alarm[full] > 0.5):.2%} of the full windows "
                     f"({episodes(alarm)} alarm episodes); the mean test in "
                     f"{np.mean(fields['mean_alarm'][full] > 0.5):.2%}")
    if first.size:
        i = stop + int(first[0])
        lines.append(f"  first alarm at t={float(samples.t[i])!r} (row {i + 1})")
    else:
        lines.append("  no alarm")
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
        ax1.fill_between(t, 0, 1, where=alarm, transform=ax1.get_xaxis_transform(),
                         color="tab:red", alpha=0.15, lw=0, label="H0 rejected")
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
    parser.add_argument("--spec", required=True, metavar="LOOP.yaml",
                        help="one loop entry (model, undermodelling, training, test)")
    parser.add_argument("--csv", required=True, metavar="IN.csv", help="the recorded samples")
    parser.add_argument("--out", required=True, metavar="OUT.csv", help="the per-sample results")
    parser.add_argument("--plot", metavar="OUT.png",
                        help="draw the statistic with its band, and the residual (needs matplotlib)")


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
    start, stop = training_rows(samples.manual, spec.training.samples, csv_name, spec_name)
    det = Detector(spec)
    try:
        det.fit(samples.u[start:stop], samples.y[start:stop])
    except (EstimationError, ValueError) as exc:
        raise InputError(f"{csv_name}: training rows {start + 1}-{stop}: {exc}") from None
    test = slice(stop, None)
    fields = replay(det, samples.u[test], samples.y[test], samples.manual[test])
    try:
        write_output(out_path, samples.t[test], fields, samples.manual[test])
    except OSError as exc:
        raise InputError(f"{out_path}: cannot write: {reason(exc)}") from None
    if plot_path is not None:
        try:
            plot(plot_path, samples.t[test], fields, spec.test.window)
        except OSError as exc:
            raise InputError(f"{plot_path}: cannot write: {reason(exc)}") from None
    return summary(det, samples, (start, stop), fields, (csv_name, str(out_path)))


def run(args: argparse.Namespace) -> int:
    """Run ``loopwatch analyze``; 0 on success, 2 on bad input (one message on stderr)."""
    try:
        report = analyze(args.spec, args.csv, args.out, args.plot)
    except InputError as exc:
        print(exc, file=sys.stderr)
        return 2
    print(report, file=sys.stderr)
    return 0
