"""`loopwatch paper`: the reproduction of Section 5, run through the real command."""

from __future__ import annotations

import contextlib
import io
import json
import sys

import numpy as np
import pytest

from loopwatch.commands import paper
from loopwatch.commands.cli import main

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """The default reproduction, once for the module: its JSON and its figures."""
    figures = tmp_path_factory.mktemp("figures")
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(["paper", "--json", "--plots", str(figures)])
    return rc, out.getvalue(), figures


def test_json_is_one_object_with_the_documented_keys(full_run):
    rc, stdout, _ = full_run
    assert rc == 0
    result = json.loads(stdout)  # one object, nothing else on stdout
    assert set(result["n1"]) >= {
        "false_alarm_rate_undermodelling",
        "false_alarm_rate_noise_only",
        "two_sided_rejection_rate",
    }
    assert set(result["n500"]) >= {
        "h0_rejection_rate",
        "detection_delay_samples",
        "in_rejection_before_fault",
    }
    assert set(result["estimates"]) >= {"sigma_w2", "alpha", "lambda", "on_bound"}
    assert set(result["marginal"]) >= {
        "sigma_w2",
        "alpha",
        "lambda",
        "alpha_ratio",
        "n1_false_alarm_rate_undermodelling",
    }
    assert set(result["constant_variance"]) >= {
        "sigma2",
        "n1_false_alarm_rate",
        "n500_h0_rejection_rate",
        "detection_delay_samples",
    }
    setup = result["setup"]
    assert setup["training"] == {"seed": 0, "samples": 3000}
    assert setup["test"]["seed"] == 1 and setup["test"]["samples"] == 20000
    assert setup["fault"] == {"kind": "poles", "at": 10000, "denominator": [1.0, -1.70, 0.75]}
    assert setup["reference"] == {"kind": "square_wave", "low": 0.5, "high": 1.0, "period": 400}
    assert setup["model"] == {"a": [-0.8930], "b": [0.1067], "nk": 1}


def test_json_confirms_the_papers_claims(full_run):
    result = json.loads(full_run[1])
    n1, n500 = result["n1"], result["n500"]
    # Figure 6: the undermodelling-aware threshold cuts the false alarms that the noise-only
    # threshold gives
    assert n1["false_alarm_rate_undermodelling"] < 0.05
    assert n1["false_alarm_rate_noise_only"] > 0.15
    # Figures 8 and 9: the N = 500 test rejects soon after the fault, and rarely before it
    assert n500["detection_delay_samples"] is not None
    assert 0 <= n500["detection_delay_samples"] < 200
    assert not n500["in_rejection_before_fault"]
    assert n500["h0_rejection_rate"] < 0.2
    # the noise-only threshold is c_{0.975} of chi2(1) times 0.01^2
    assert n1["noise_only_threshold"] == pytest.approx(5.0239 * 1e-4, rel=1e-4)


def test_json_shows_the_weaknesses_the_docs_discuss(full_run):
    result = json.loads(full_run[1])
    est, marg, n500 = result["estimates"], result["marginal"], result["n500"]
    # the diagonal estimate's lambda runs to its upper bound
    assert est["lambda"] > 0.9999 and any("upper bound" in b for b in est["on_bound"])
    # model (13)'s DC gain is not the process's, so the residual has a mean and the mean test
    # rejects everywhere
    assert n500["training_z_mean"] == pytest.approx(-0.64, abs=0.05)
    assert n500["mean_test_rejection_rate"] == 1.0
    # the marginal likelihood under feedback: alpha orders of magnitude too large, thresholds
    # so wide that nothing is ever above them
    assert marg["alpha_ratio"] > 1e3
    assert marg["n1_false_alarm_rate_undermodelling"] < 0.001
    # an estimated constant variance (L = 0) does about as well at N = 1: most of Figure 6's
    # gap is the known sigma_w2 being the wrong variance for an equation error, not undermodelling
    const = result["constant_variance"]
    assert const["n1_false_alarm_rate"] < 0.05 and const["detection_delay_samples"] is not None


def test_plots_writes_the_eight_figures_as_png(full_run):
    _, stdout, figures = full_run
    written = sorted(p.name for p in figures.iterdir())
    assert written == sorted(paper.FIGURES)
    for name in paper.FIGURES:
        data = (figures / name).read_bytes()
        assert len(data) > 1000 and data.startswith(PNG_SIGNATURE), name
    assert len(json.loads(stdout)["figures"]) == 8


def test_table_is_the_default_output(capsys):
    assert main(["paper", "--samples", "2000", "--fault-at", "1000", "--seed", "3"]) == 0
    out = capsys.readouterr().out
    assert "false-alarm rate, undermodelling-aware threshold" in out
    assert "noise-only threshold" in out and "upper threshold only" in out
    assert "detection delay after the fault" in out
    assert "seed 3" in out and "seed 4" in out
    with pytest.raises(json.JSONDecodeError):
        json.loads(out)


def test_the_three_records_and_the_shared_estimate():
    rep = paper.reproduce(samples=1500, fault_at=800)
    # the faulty record is the fault-free one until the fault acts
    assert np.array_equal(rep.clean.y[:800], rep.faulty.y[:800])
    assert not np.array_equal(rep.clean.y[800:], rep.faulty.y[800:])
    assert not np.array_equal(rep.train.y[:1500], rep.clean.y)
    # N = 1 and N = 500 normalise by the same sigma2(k), from the same training estimate
    b = rep.batches
    assert np.array_equal(b["n1", "clean"].variance, b["n500", "clean"].variance)
    assert np.all(b["n1_noise_only", "clean"].variance == 1e-4)
    # with N = 1 the statistic is eps^2 / sigma2(k), present from the first sample
    n1 = b["n1", "clean"]
    assert np.allclose(n1.statistic, n1.residual**2 / n1.variance, rtol=1e-12)
    # the JSON is strict: no NaN anywhere
    json.dumps(rep.summary, allow_nan=False)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--samples", "2000", "--fault-at", "2000"], "--fault-at must be in [1, 1999]"),
        (["--train", "60"], "training.samples: Input should be greater than or equal to 100"),
        (["--train", "120", "--lags", "100"], "training.samples is 120, but"),
    ],
)
def test_inconsistent_settings_exit_2_with_one_message(argv, message, capsys):
    assert main(["paper", *argv]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert message in captured.err and len(captured.err.strip().splitlines()) == 1


@pytest.mark.parametrize("argv", [["--level", "1.5"], ["--samples", "400"], ["--lags", "-1"]])
def test_bad_option_values_are_usage_errors(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["paper", *argv])
    assert exc.value.code == 2
    assert "error" in capsys.readouterr().err


def test_plots_without_matplotlib_is_a_clear_error(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # makes `import matplotlib` fail
    assert main(["paper", "--plots", str(tmp_path / "f")]) == 2
    err = capsys.readouterr().err
    assert "matplotlib" in err and "pip install" in err
    assert not (tmp_path / "f").exists()
