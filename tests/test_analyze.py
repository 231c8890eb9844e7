"""`loopwatch analyze`: offline replay of CSV files, run through the real command."""

from __future__ import annotations

import csv
import subprocess
import sys

import numpy as np
import pytest

from loopwatch import Detector, LoopSpec
from loopwatch.commands.analyze import OUTPUT_COLUMNS
from loopwatch.commands.cli import main
from loopwatch.sim import plants

PAPER_SPEC = """\
model: {a: [-0.8930], b: [0.1067], nk: 1}
undermodelling: {lags: 20}
training: {samples: 3000}
test: {window: 500, level: 0.01}
"""
TRAIN, N, FAULT_AT, ROWS = 3000, 500, 6000, 9000


def write_csv(path, trace, *, mode=None, header=("t", "u", "y", "r"), extra=False):
    """A CSV of a trace, optionally with a mode column and an unrelated extra column."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        cols = (
            list(header) + (["mode"] if mode is not None else []) + (["comment"] if extra else [])
        )
        w.writerow(cols)
        for i, (t, u, y, r) in enumerate(
            zip(trace.t.tolist(), trace.u.tolist(), trace.y.tolist(), trace.r.tolist())
        ):
            row = [repr(t), repr(u), repr(y), repr(r)][: len(header)]
            if mode is not None:
                row.append(mode[i])
            if extra:
                row.append("note, with a comma")
            w.writerow(row)
    return path


def read_out(path):
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        return reader.fieldnames, list(reader)


def alarms(rows):
    return np.array([r["alarm"] == "1" for r in rows])


@pytest.fixture(scope="module")
def motor(tmp_path_factory):
    """The paper's loop with the pole fault at sample 6000, as a CSV, and its spec."""
    d = tmp_path_factory.mktemp("motor")
    loop = plants.dc_motor(seed=11)
    loop.schedule(plants.Fault("poles", at=FAULT_AT))
    trace = loop.run(ROWS)
    spec = d / "loop.yaml"
    spec.write_text(PAPER_SPEC)
    return trace, spec, write_csv(d / "in.csv", trace, extra=True)


def run_analyze(spec, csv_path, out, *extra):
    return main(["analyze", "--spec", str(spec), "--csv", str(csv_path), "--out", str(out), *extra])


# -- the replay --------------------------------------------------------------------------------


def test_dc_motor_pole_fault_is_flagged_after_the_fault_and_rarely_before(motor, tmp_path, capsys):
    trace, spec, csv_path = motor
    out = tmp_path / "out.csv"
    assert run_analyze(spec, csv_path, out) == 0
    columns, rows = read_out(out)
    assert tuple(columns) == OUTPUT_COLUMNS
    assert len(rows) == ROWS - TRAIN
    assert [float(r["t"]) for r in rows] == trace.t[TRAIN:].tolist()
    alarm = alarms(rows)
    before, after = alarm[: FAULT_AT - TRAIN], alarm[FAULT_AT - TRAIN :]
    assert before.mean() < 0.05
    assert after.mean() > 0.8
    first = int(np.argmax(after))
    assert after[first] and first < 200
    err = capsys.readouterr().err
    assert "first alarm at t=" in err and "sigma_w2=" in err and "rejects H0" in err


def test_output_is_the_detectors_numbers_at_full_precision(motor, tmp_path):
    trace, spec, csv_path = motor
    out = tmp_path / "out.csv"
    assert run_analyze(spec, csv_path, out) == 0
    _, rows = read_out(out)
    det = Detector(
        LoopSpec.model_validate(
            {
                "model": {"a": [-0.8930], "b": [0.1067], "nk": 1},
                "undermodelling": {"lags": 20},
                "training": {"samples": TRAIN},
                "test": {"window": N, "level": 0.01},
            }
        )
    )
    batch = det.fit(trace.u[:TRAIN], trace.y[:TRAIN]).process(trace.u[TRAIN:], trace.y[TRAIN:])
    # repr round-trips: the file holds exactly the detector's floats
    assert [float(r["residual"]) for r in rows] == batch.residual.tolist()
    assert [float(r["variance"]) for r in rows] == batch.variance.tolist()
    full = [float(r["statistic"]) for r in rows[N - 1 :]]
    assert full == batch.statistic[N - 1 :].tolist()
    assert [float(r["mean_statistic"]) for r in rows[N - 1 :]] == batch.mean_statistic[
        N - 1 :
    ].tolist()
    assert np.array_equal(alarms(rows), batch.alarm)
    assert np.array_equal([r["mean_alarm"] == "1" for r in rows], batch.mean_alarm)
    # empty until the window is full, and no alarm then
    assert all(r["statistic"] == "" and r["mean_statistic"] == "" for r in rows[: N - 1])
    assert all(r["alarm"] == "0" and r["mean_alarm"] == "0" for r in rows[: N - 1])
    assert {r["upper"] for r in rows} == {repr(float(batch.upper[0]))}
    assert {r["mode"] for r in rows} == {"auto"}


def test_fopdt_with_an_identified_model(tmp_path, capsys):
    """A plant and a model that nobody tuned the method for: SIMC PI on a dead-time process."""
    loop = plants.fopdt(seed=3)
    loop.schedule(plants.Fault("poles", at=8000))
    trace = loop.run(11000)
    spec = tmp_path / "fopdt.yaml"
    spec.write_text(
        "model: {na: 1, nb: 1, nk: 6}\ntraining: {samples: 3000}\n"
        "test: {window: 500, level: 0.001}\n"
    )
    csv_path = write_csv(tmp_path / "fopdt.csv", trace, header=("t", "u", "y"))
    out = tmp_path / "out.csv"
    assert run_analyze(spec, csv_path, out) == 0
    _, rows = read_out(out)
    alarm = alarms(rows)
    assert alarm[:5000].mean() < 0.05
    assert alarm[5000:].mean() > 0.2
    assert "(identified)" in capsys.readouterr().err


@pytest.mark.parametrize("method", ["cusum", "window"])
def test_auto_orders_are_chosen_and_reported(method, tmp_path, capsys):
    """A model entry with ``auto`` orders: the structure chosen, and its criteria, on stderr
    (each method)."""
    from loopwatch.sim.regulation import regulating_fopdt

    trace = regulating_fopdt(seed=12).run(7000)
    spec = tmp_path / "auto.yaml"
    spec.write_text(
        f"model: {{na: auto, nb: auto, nk: auto}}\ntraining: {{samples: 5000}}\ntest: {{method: {method}}}\n"
    )
    csv_path = write_csv(tmp_path / "auto.csv", trace, header=("t", "u", "y"))
    assert run_analyze(spec, csv_path, tmp_path / "out.csv") == 0
    err = capsys.readouterr().err
    assert "structure chosen: na=2 nb=1 nk=6" in err and "best candidates: delay" in err


def test_a_raised_or_refused_noise_order_is_explained_in_the_summary():
    from loopwatch.commands.analyze import structure_line
    from loopwatch.core.structure import select
    from loopwatch.sim.regulation import regulating_fopdt

    tr = regulating_fopdt(seed=3, load_pole=0.99, load_std=0.032 * 0.0199**0.5).run(10_000)
    s = select(tr.u, tr.y)
    assert s.nd > s.bic_noise_order
    line = structure_line(s.as_dict())
    assert f"noise order {s.nd}, raised from BIC's {s.bic_noise_order} until white" in line
    assert "noise_order_whiteness" in line
    refused = {**s.as_dict(), "nd": s.bic_noise_order}
    refused["criteria"] = {**s.criteria, "noise_order_refused": {"order": s.nd, "pole": 0.9971}}
    line = structure_line(refused)
    assert (
        f"(noise order {s.bic_noise_order}; order {s.nd} refused: a noise pole of 0.9971)" in line
    )


def test_a_cusum_record_that_does_not_identify_the_gain_says_so_and_raises_nothing(
    tmp_path, capsys
):
    # the training rows of tests/test_excitation.py's unexcited loop (set point moved by 0.019),
    # then a test record whose set point moves: no alarm column set (its statistics stay below
    # 1 since the mean tests' allowance; tests/test_excitation.py has a record that crosses)
    from loopwatch.sim.regulation import regulating_fopdt

    train, test = regulating_fopdt(seed=1005).run(5000), regulating_fopdt(seed=2005).run(20_000)
    t = np.arange(25_000, dtype=float)
    trace = plants.Trace(t, np.r_[train.u, test.u], np.r_[train.y, test.y], np.r_[train.r, test.r])
    spec = tmp_path / "cusum.yaml"
    spec.write_text(
        "model: {na: auto, nb: auto, nk: auto}\n"
        "training: {samples: 5000, max_samples: 5000}\n"  # not extended (the next test is)
        "test: {method: cusum}\n"
    )
    out = tmp_path / "out.csv"
    assert run_analyze(spec, write_csv(tmp_path / "in.csv", trace), out) == 0
    err = capsys.readouterr().err
    assert "NOT ALARMING: the training record does not identify the process static gain" in err
    _, rows = read_out(out)
    assert not any(r["alarm"] == "1" or r["mean_alarm"] == "1" for r in rows)


def test_a_cusum_record_that_does_not_identify_the_gain_trains_on_into_the_file(tmp_path, capsys):
    # the same loop, recorded on: as in the daemon, its training doubles to 10,000 rows
    from loopwatch.sim.regulation import regulating_fopdt

    trace = regulating_fopdt(seed=1005).run(16_000)
    spec = tmp_path / "cusum.yaml"
    spec.write_text(
        "model: {na: auto, nb: auto, nk: auto}\ntraining: {samples: 5000}\ntest: {method: cusum}\n"
    )
    out = tmp_path / "out.csv"
    assert run_analyze(spec, write_csv(tmp_path / "in.csv", trace), out) == 0
    err = capsys.readouterr().err
    assert "trained on rows 1-10000" in err and "NOT ALARMING" not in err
    assert "training extended from 5000 to 10000 rows (training.max_samples 40000)" in err
    _, rows = read_out(out)
    assert len(rows) == 6000 and float(rows[0]["t"]) == trace.t[10_000]


def test_manual_rows_are_left_out_of_training_and_test(motor, tmp_path):
    trace, spec, _ = motor
    mode = ["manual"] * 50 + ["auto"] * (TRAIN + 700) + ["Manual"] * 100 + [""] * 2000
    mode = mode[:ROWS] + ["AUTO"] * (ROWS - len(mode))
    csv_path = write_csv(tmp_path / "in.csv", trace, mode=mode)
    out = tmp_path / "out.csv"
    assert run_analyze(spec, csv_path, out) == 0
    _, rows = read_out(out)
    # training took rows 51-3050; every row after that is in OUT.csv
    assert len(rows) == ROWS - 50 - TRAIN
    manual = np.array([r["mode"] == "manual" for r in rows])
    assert manual.sum() == 100 and manual[700:800].all()
    for r in rows[700:800]:
        assert r["t"] != "" and all(r[c] == "" for c in OUTPUT_COLUMNS[1:-1])
    # the window restarts after the manual stretch: N - 1 empty statistics, then full ones
    assert all(r["statistic"] == "" for r in rows[800 : 800 + N - 1])
    assert rows[800 + N - 1]["statistic"] != ""
    assert rows[699]["statistic"] != ""
    # the manual samples still fed the model's history: the residual and variance after the
    # stretch are those of a detector that saw every sample
    det = Detector(
        LoopSpec.model_validate(
            {
                "model": {"a": [-0.8930], "b": [0.1067], "nk": 1},
                "training": {"samples": TRAIN},
                "test": {"window": N, "level": 0.01},
            }
        )
    )
    batch = det.fit(trace.u[50 : 50 + TRAIN], trace.y[50 : 50 + TRAIN]).process(
        trace.u[50 + TRAIN :], trace.y[50 + TRAIN :]
    )
    tested = ~manual
    assert np.allclose(
        [float(r["residual"]) for r in rows if r["mode"] == "auto"],
        batch.residual[tested],
        rtol=1e-12,
        atol=1e-15,
    )
    assert np.allclose(
        [float(r["variance"]) for r in rows if r["mode"] == "auto"],
        batch.variance[tested],
        rtol=1e-12,
    )


def test_plot_writes_a_png(motor, tmp_path):
    _, spec, csv_path = motor
    png = tmp_path / "out.png"
    assert run_analyze(spec, csv_path, tmp_path / "out.csv", "--plot", str(png)) == 0
    assert png.read_bytes().startswith(b"\x89PNG\r\n\x1a\n") and png.stat().st_size > 1000


def test_plot_without_matplotlib_fails_before_writing(motor, tmp_path, monkeypatch, capsys):
    _, spec, csv_path = motor
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    out = tmp_path / "out.csv"
    assert run_analyze(spec, csv_path, out, "--plot", str(tmp_path / "p.png")) == 2
    assert "matplotlib" in capsys.readouterr().err and not out.exists()


# -- errors ------------------------------------------------------------------------------------

GOOD_ROWS = "".join(f"{k},{0.5 + 0.1 * (k % 7)},{0.3 * (k % 5)}\n" for k in range(1, 40))


@pytest.mark.parametrize(
    "name, text, expected",
    [
        (
            "letters.csv",
            "t,u,y\n1,0.5,0.1\n2,abc,0.2\n",
            "letters.csv: row 2, column 'u': 'abc' is not a number",
        ),
        (
            "nan.csv",
            "t,u,y\n1,0.5,0.1\n2,0.5,nan\n",
            "nan.csv: row 2, column 'y': 'nan' is not a finite number",
        ),
        (
            "inf.csv",
            "t,u,y\n1,0.5,0.1\n2,0.5,0.2\n3,-inf,0.1\n",
            "inf.csv: row 3, column 'u': '-inf' is not a finite number",
        ),
        (
            "empty_field.csv",
            "t,u,y\n1,0.5,0.1\n2,,0.2\n",
            "empty_field.csv: row 2, column 'u': the value is empty",
        ),
        (
            "missing.csv",
            "t,y,mode\n1,0.5,auto\n",
            "missing.csv: header: required column 'u' is missing",
        ),
        (
            "time.csv",
            "t,u,y\n1,0.5,0.1\n2,0.5,0.1\n2,0.5,0.1\n",
            "time.csv: row 3, column 't': 2.0 does not come after the previous row's 2.0",
        ),
        (
            "fields.csv",
            "t,u,y\n1,0.5,0.1\n2,0.5\n",
            "fields.csv: row 2: 2 fields, but the header has 3",
        ),
        (
            "mode.csv",
            "t,u,y,mode\n1,0.5,0.1,auto\n2,0.5,0.1,cascade\n",
            "mode.csv: row 2, column 'mode': 'cascade' is neither 'auto' nor 'manual'",
        ),
        (
            "short.csv",
            "t,u,y\n" + GOOD_ROWS,
            "short.csv: 39 data rows, but training.samples is 3000",
        ),
        ("nothing.csv", "", "nothing.csv: the file is empty"),
        ("header_only.csv", "t,u,y\n", "header_only.csv: no data rows after the header"),
    ],
)
def test_bad_csv_exits_2_naming_file_row_and_column(name, text, expected, motor, tmp_path, capsys):
    _, spec, _ = motor
    path = tmp_path / name
    path.write_text(text)
    out = tmp_path / "out.csv"
    assert run_analyze(spec, path, out) == 2
    err = capsys.readouterr().err
    assert expected in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_missing_csv_file(motor, tmp_path, capsys):
    _, spec, _ = motor
    assert run_analyze(spec, tmp_path / "absent.csv", tmp_path / "out.csv") == 2
    assert "absent.csv: cannot read the file: No such file or directory" in capsys.readouterr().err


def test_manual_rows_inside_training_are_an_error(motor, tmp_path, capsys):
    trace, spec, _ = motor
    mode = ["auto"] * ROWS
    mode[1233:1240] = ["manual"] * 7
    path = write_csv(tmp_path / "gap.csv", trace, mode=mode)
    assert run_analyze(spec, path, tmp_path / "out.csv") == 2
    err = capsys.readouterr().err
    assert "gap.csv: row 1234, column 'mode': a manual row among the training rows 1-3000" in err


@pytest.mark.parametrize(
    "name, text, expected",
    [
        ("syntax.yaml", "model: {a: [-0.893], b: [0.1067]\n", "syntax.yaml: line 2, column 1: "),
        ("indent.yaml", "model:\n  a: [1]\n b: [2]\n", "indent.yaml: line 3, column 2: "),
        (
            "field.yaml",
            "model: {a: [-0.893], b: oops}\n",
            "field.yaml: model.b: Input should be a valid list",
        ),
        (
            "typo.yaml",
            "model: {a: [-0.893], b: [0.1067]}\nundermodelling: {lamda: 0.5}\n",
            "typo.yaml: undermodelling.lamda: Extra inputs are not permitted",
        ),
        (
            "orders.yaml",
            "model: {na: 1}\n",
            "orders.yaml: model: give either the coefficients 'a' and 'b'",
        ),
        (
            "level.yaml",
            "model: {a: [-0.893], b: [0.1067]}\ntest: {level: 2}\n",
            "level.yaml: test.level: Input should be less than 1",
        ),
        ("list.yaml", "- model: {}\n", "list.yaml: expected one loop entry"),
        (
            "blank.yaml",
            "",
            "blank.yaml: expected one loop entry (a YAML mapping with 'model', ...), got nothing",
        ),
    ],
)
def test_bad_spec_exits_2_naming_file_and_field(name, text, expected, motor, tmp_path, capsys):
    _, _, csv_path = motor
    spec = tmp_path / name
    spec.write_text(text)
    assert run_analyze(spec, csv_path, tmp_path / "out.csv") == 2
    err = capsys.readouterr().err
    assert expected in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(
    "method, expected",
    [
        ("cusum", "the training input is constant: no structure can be identified"),
        ("window", "the training data do not excite the model"),
    ],
)
def test_estimation_failure_exits_2(method, expected, tmp_path, capsys):
    spec = tmp_path / "ident.yaml"
    spec.write_text(
        f"model: {{na: 1, nb: 1}}\ntraining: {{samples: 200}}\ntest: {{method: {method}}}\n"
    )
    rows = "".join(f"{k},1.0,{2.0 + 0.001 * (k * 7919 % 13)}\n" for k in range(300))
    path = tmp_path / "constant.csv"
    path.write_text("t,u,y\n" + rows)
    assert run_analyze(spec, path, tmp_path / "out.csv") == 2
    err = capsys.readouterr().err
    assert f"constant.csv: training rows 1-200: {expected}" in err


def test_unwritable_output(motor, tmp_path, capsys):
    _, spec, csv_path = motor
    assert run_analyze(spec, csv_path, tmp_path / "no" / "such" / "out.csv") == 2
    assert "out.csv: cannot write" in capsys.readouterr().err


@pytest.mark.slow
def test_exit_codes_of_the_real_command(motor, tmp_path):
    _, spec, _ = motor
    bad = tmp_path / "bad.csv"
    bad.write_text("t,u,y\n1,0.5,0.1\n2,0.5,x1\n")
    cmd = [
        sys.executable,
        "-m",
        "loopwatch.commands.cli",
        "analyze",
        "--spec",
        str(spec),
        "--csv",
        str(bad),
        "--out",
        str(tmp_path / "out.csv"),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"{bad}: row 2, column 'y': 'x1' is not a number"
    assert proc.stdout == ""


def test_missing_option_is_a_usage_error(motor, capsys):
    _, spec, _ = motor
    with pytest.raises(SystemExit) as exc:
        main(["analyze", "--spec", str(spec)])
    assert exc.value.code == 2 and "--csv" in capsys.readouterr().err
