"""``loopwatch analyze --registry PLANT.yaml --csv EXPORT.csv --out DIR``: every loop of a registry
from a historian's wide export, offline: the bad-actor list of last month's data.

Input
-----
A wide table: a time column (``--time-column``, default the first) and one column per tag, as
CSV (``--csv``) or Parquet (``--parquet``, needs pyarrow). Each registry entry names its
columns under ``columns: {u: ..., y: ..., r: ..., mode: ...}`` (``r`` and ``mode`` optional;
``mode`` holds ``auto``, ``manual`` or nothing, as in ``analyze --spec``). Every value a loop
uses must be a finite number: a blank cell is an error naming the row and column, not a
silently skipped sample. Entries without ``columns`` are an error naming the entry.

Each loop is trained and tested exactly as ``loopwatch analyze --spec`` does it.

Output, in ``DIR``
------------------
* ``loops/<loop id>.csv``: each loop's OUT.csv (the columns of ``analyze --spec``);
* ``summary.csv``: one row per loop, ranked worst first (an alarm standing at the end, then
  alarm episodes, then the share of full windows that reject): ``rank, loop, state, alarms,
  first_alarm_t, rejected_share, tested, error`` and the assessment columns, where
  ``loopwatch.assess`` provides them (``assess_replay(spec, t, u, y, fields) -> dict``);
* ``report.md``: the same table, with one PNG per loop (``plots/<loop id>.png``) unless
  ``--no-plots``.

A loop that cannot be trained (too few rows, a failed fit) is ranked last with state
``failed`` and its reason; the others go on.
"""

from __future__ import annotations

import csv
import math
import time
from pathlib import Path

import numpy as np

from loopwatch.commands.analyze import (
    InputError,
    Samples,
    episodes,
    parse_mode,
    parse_number,
    plot,
    train_and_test,
    write_output,
)
from loopwatch.spec import LoopSpec
from loopwatch.spec.registry import RegistryError, load_file

try:  # the clean hook for the loop assessments, where that package is installed
    from loopwatch.assess import assess_replay  # type: ignore[import-not-found]
except ImportError:
    assess_replay = None

SUMMARY_COLUMNS = ("rank", "loop", "state", "alarms", "first_alarm_t", "rejected_share", "tested", "error")


def _pyarrow():
    try:
        import pyarrow  # noqa: F401
        import pyarrow.csv
        import pyarrow.parquet
    except ImportError:
        return None
    return pyarrow


def read_table(csv_path, parquet_path, wanted: set[str], time_column: str | None):
    """``(name, time column name, {column: array})``: the columns that the loops use, as float
    arrays (``mode`` columns as strings)."""
    pa = _pyarrow()
    if parquet_path is not None:
        if pa is None:
            raise InputError("--parquet: reading Parquet needs pyarrow: pip install 'loopwatch[parquet]'")
        name = str(parquet_path)
        try:
            schema = pa.parquet.read_schema(parquet_path)
        except (OSError, pa.ArrowException) as exc:
            raise InputError(f"{name}: cannot read the Parquet file: {exc}") from None
        header = list(schema.names)
        tcol = _time_column(header, time_column, name)
        _check_columns(header, wanted, name)
        table = pa.parquet.read_table(parquet_path, columns=[tcol, *sorted(wanted - {tcol})])
        return name, tcol, {c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names}
    name = str(csv_path)
    try:
        with open(csv_path, newline="", encoding="utf-8-sig") as fh:
            header = [h.strip() for h in next(csv.reader(fh), [])]
    except OSError as exc:
        raise InputError(f"{name}: cannot read the file: {exc.strerror or exc}") from None
    if not header:
        raise InputError(f"{name}: the file is empty; expected a header: a time column and one column per tag")
    tcol = _time_column(header, time_column, name)
    _check_columns(header, wanted, name)
    if pa is not None:   # about 20 times faster than the csv module on a plant's export
        opts = pa.csv.ConvertOptions(include_columns=[tcol, *sorted(wanted - {tcol})],
                                     column_types={c: pa.string() for c in [tcol, *wanted]},
                                     strings_can_be_null=False)
        try:
            table = pa.csv.read_csv(csv_path, read_options=pa.csv.ReadOptions(encoding="utf-8"),
                                    convert_options=opts)
        except pa.ArrowException as exc:
            raise InputError(f"{name}: not a valid CSV file: {exc}") from None
        text = {c.strip(): table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names}
    else:
        text = _read_csv_columns(csv_path, header, {tcol, *wanted}, name)
    return name, tcol, text


def _read_csv_columns(path, header: list[str], wanted: set[str], name: str) -> dict:
    index = {c: header.index(c) for c in wanted}
    cols: dict[str, list] = {c: [] for c in wanted}
    with open(path, newline="", encoding="utf-8-sig") as fh:
        reader = csv.reader(fh)
        next(reader)
        row = 0
        for fields in reader:
            if not fields:
                continue
            row += 1
            if len(fields) != len(header):
                raise InputError(f"{name}: row {row}: {len(fields)} fields, but the header has {len(header)}")
            for c, i in index.items():
                cols[c].append(fields[i])
    return {c: np.array(v, dtype=object) for c, v in cols.items()}


def _time_column(header: list[str], time_column: str | None, name: str) -> str:
    if time_column is None:
        return header[0]
    if time_column not in header:
        raise InputError(f"{name}: header: --time-column {time_column!r} is not a column")
    return time_column


def _check_columns(header: list[str], wanted: set[str], name: str) -> None:
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise InputError(f"{name}: header: column {dup[0]!r} appears {header.count(dup[0])} times")
    missing = sorted(wanted - set(header))
    if missing:
        raise InputError(f"{name}: header: column {missing[0]!r} (named in the registry) is missing"
                         + (f", and {len(missing) - 1} more" if len(missing) > 1 else ""))


def numbers(values: np.ndarray, name: str, column: str) -> np.ndarray:
    """A column as finite floats; the first bad cell is an error naming its row.

    >>> numbers(np.array(["1", " 2.5"], dtype=object), "X.csv", "FIC101.PV")
    array([1. , 2.5])
    >>> numbers(np.array(["1", ""], dtype=object), "X.csv", "FIC101.PV")
    Traceback (most recent call last):
    ...
    loopwatch.commands.analyze.InputError: X.csv: row 2, column 'FIC101.PV': the value is empty
    """
    if values.dtype.kind == "f":
        out = values.astype(float)
    else:
        try:
            out = values.astype(float)
        except (ValueError, TypeError):
            out = None
        if out is None:
            for i, v in enumerate(values):   # the slow way, only to name the culprit
                parse_number(str(v), name, i + 1, column)
    bad = np.flatnonzero(~np.isfinite(out))
    if bad.size:
        parse_number(str(values[bad[0]]) if values[bad[0]] is not None else "", name, int(bad[0]) + 1, column)
        raise InputError(f"{name}: row {bad[0] + 1}, column '{column}': not a finite number")
    return out


def _entries(registry) -> dict[str, LoopSpec]:
    try:
        specs = load_file(registry)
    except RegistryError as exc:
        raise InputError(str(exc)) from None
    if not specs:
        raise InputError(f"{registry}: no loops")
    for i, (loop, spec) in enumerate(specs.items()):
        if spec.columns is None:
            raise InputError(f"{registry}: loops[{i}] ({loop}): columns: required by analyze --registry "
                             "(the tag columns: {u: ..., y: ..., r: ..., mode: ...})")
    return specs


def _file_of(loop: str) -> str:
    return loop   # loop ids are '/'-separated safe chunks: they make nested paths as they are


def analyze_registry(registry, csv_path, parquet_path, out_dir, *, plots: bool = True,
                     time_column: str | None = None) -> str:
    """Do the whole of ``analyze --registry``; returns the printed summary."""
    started = time.perf_counter()
    specs = _entries(registry)
    wanted = set()
    for spec in specs.values():
        c = spec.columns
        wanted.update(v for v in (c.u, c.y, c.r, c.mode) if v is not None)
    name, tcol, table = read_table(csv_path, parquet_path, wanted, time_column)
    t = numbers(table[tcol], name, tcol)
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        raise InputError(f"{name}: row {back[0] + 2}, column '{tcol}': {t[back[0] + 1]!r} does not come "
                         f"after the previous row's {t[back[0]]!r} (time must increase)")
    read = time.perf_counter()
    out = Path(out_dir)
    try:
        (out / "loops").mkdir(parents=True, exist_ok=True)
        if plots:
            (out / "plots").mkdir(exist_ok=True)
    except OSError as exc:
        raise InputError(f"{out}: cannot create the output directory: {exc.strerror or exc}") from None
    converted: dict[str, np.ndarray] = {}

    def column(col: str) -> np.ndarray:
        if col not in converted:
            converted[col] = numbers(table[col], name, col)
        return converted[col]

    rows = []
    for loop, spec in specs.items():
        c = spec.columns
        manual = np.zeros(len(t), bool)
        if c.mode is not None:
            manual = np.array([parse_mode("" if v is None else str(v), name, i + 1)
                               for i, v in enumerate(table[c.mode])], bool)
        samples = Samples(t, column(c.u), column(c.y), manual)
        row = {"loop": loop, "state": "failed", "alarms": 0, "first_alarm_t": None, "rejected_share": None,
               "tested": 0, "error": None}
        try:
            det, (_, stop), fields = train_and_test(spec, samples, name, str(registry))
        except InputError as exc:
            row["error"] = str(exc)
            rows.append(row)
            continue
        test = slice(stop, None)
        path = out / "loops" / f"{_file_of(loop)}.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_output(path, t[test], fields, manual[test])
        alarm = fields["alarm"]
        full = ~np.isnan(fields["statistic"])
        first = np.flatnonzero(alarm > 0.5)
        row.update(state="alarm" if alarm[-1] > 0.5 else "monitoring", alarms=episodes(alarm),
                   first_alarm_t=float(t[stop + first[0]]) if first.size else None,
                   rejected_share=float(np.mean(alarm[full] > 0.5)) if full.any() else None,
                   tested=int((~manual[test]).sum()))
        if assess_replay is not None:
            row.update(assess_replay(spec, t[test], samples.u[test], samples.y[test], fields))
        if plots:
            png = out / "plots" / f"{_file_of(loop)}.png"
            png.parent.mkdir(parents=True, exist_ok=True)
            plot(png, t[test], fields, spec.test.window)
            row["plot"] = str(png.relative_to(out))
        rows.append(row)
    ranked = rank(rows)
    write_summary(out / "summary.csv", ranked)
    write_report(out / "report.md", ranked, name, str(registry))
    done = time.perf_counter()
    alarmed = sum(r["alarms"] > 0 for r in ranked)
    failed = sum(r["state"] == "failed" for r in ranked)
    return (f"loopwatch analyze: {len(ranked)} loops of {registry} from {name} ({len(t)} rows) -> {out}\n"
            f"  {alarmed} with alarms, {failed} failed to train; read in {read - started:.1f} s, "
            f"analysed in {done - read:.1f} s\n"
            f"  summary: {out / 'summary.csv'}, report: {out / 'report.md'}")


def rank(rows: list[dict]) -> list[dict]:
    """Worst first: an alarm standing at the end, then episodes, then the rejecting share;
    loops that failed to train last.

    >>> [r["loop"] for r in rank([{"loop": "a", "state": "monitoring", "alarms": 0, "rejected_share": 0.0},
    ...                           {"loop": "b", "state": "alarm", "alarms": 1, "rejected_share": 0.2},
    ...                           {"loop": "c", "state": "failed", "alarms": 0, "rejected_share": None},
    ...                           {"loop": "d", "state": "monitoring", "alarms": 3, "rejected_share": 0.1}])]
    ['b', 'd', 'a', 'c']
    """
    def key(r):
        return (r["state"] == "failed", r["state"] != "alarm", -r["alarms"], -(r["rejected_share"] or 0.0))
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
    lines = [f"# loopwatch: bad actors of {source}", "",
             f"{len(rows)} loops of `{registry}`, worst first. Each loop was trained on its first "
             "`training.samples` automatic rows and tested on the rest (`loops/<loop>.csv`).", "",
             "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        cells = [_text(r.get(c)) if c != "rejected_share" or r.get(c) is None else f"{r[c]:.2%}"
                 for c in columns]
        lines.append("| " + " | ".join(cells) + " |")
    failed = [r for r in rows if r.get("error")]
    if failed:
        lines += ["", "## Not analysed", ""] + [f"- `{r['loop']}`: {r['error']}" for r in failed]
    plotted = [r for r in rows if r.get("plot")]
    if plotted:
        lines += ["", "## Loops", ""]
        for r in plotted:
            lines += [f"### {r['rank']}. {r['loop']} ({r['state']}, {r['alarms']} alarms)", "",
                      f"![{r['loop']}]({r['plot']})", ""]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
