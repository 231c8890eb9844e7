"""``loopwatch paper``: reproduce Section 5 of the paper on its simulated DC motor-generator.

The paper's example is the process (12) under the PI controller (14), monitored with the
first-order model (13), ``L = 20`` lags of undermodelling and the test (11) at level 0.05, once
with ``N = 1`` (Figures 6 and 7) and once with ``N = 500`` (Figures 8 and 9). The paper gives
neither the reference signal nor the poles after its fault; this module uses the square wave of
:func:`loopwatch.sim.plants.dc_motor` (0.5 and 1.0, period 400) and its ``poles`` fault, the
denominator ``1 - 1.70 q^-1 + 0.75 q^-2``.

Three records are simulated: a training record (``seed``), a fault-free test record
(``seed + 1``) for the false-alarm figures, and the same test record with the fault from
``fault_at`` on for the detection delay. Because the simulator draws its noise the same way
whatever the faults, the faulty record equals the fault-free one before the fault, so the two
differ only by what the fault does.

Everything statistical is done by :class:`~loopwatch.core.detector.Detector`; this module only
builds the specs, runs the plant, and counts. The ``N = 1`` thresholds come from detectors
with ``window = 1``: their statistic is ``eps^2 / sigma2(k)`` and their upper threshold
``c_{1-a/2}``, so "``eps^2 > c_{1-a/2} sigma2(k)``" is "statistic above upper". The noise-only
threshold of Figure 6 is a detector with ``lags = 0`` and the known ``sigma_w2 = 0.01^2``.

Examples
--------
>>> rep = reproduce(samples=2000, fault_at=1000)
>>> n1 = rep.summary["n1"]
>>> n1["false_alarm_rate_undermodelling"] < 0.05 < 0.15 < n1["false_alarm_rate_noise_only"]
True
>>> rep.summary["n500"]["detection_delay_samples"] < 200
True
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from loopwatch.commands import figures
from loopwatch.commands.args import HelpFormatter, int_at_least
from loopwatch.commands.args import level as test_level
from loopwatch.commands.figures import pyplot
from loopwatch.core.detector import Batch, Detector
from loopwatch.core.estimation import EstimationError
from loopwatch.sim import plants
from loopwatch.spec import LoopSpec
from loopwatch.spec.registry import format_validation

#: Model (13): ``y(t) = 0.8930 y(t-1) + 0.1067 u(t-1)``.
MODEL = plants.PAPER_MODEL
#: The reference (not given in the paper): a square wave, low, high and period in samples.
REFERENCE = {"low": 0.5, "high": 1.0, "period": 400}
#: The paper's measurement noise, sigma_w = 0.01.
NOISE_STD = 0.01
#: The window of Figures 8 and 9.
WINDOW = 500
FAULT_KIND = "poles"

DEFAULTS = {
    "seed": 0,
    "train": 3000,
    "samples": 20_000,
    "fault_at": 10_000,
    "lags": 20,
    "level": 0.05,
}

FIGURES = (
    "fig2_bode.png",
    "fig3_input.png",
    "fig4_output.png",
    "fig5_residuals.png",
    "fig6_squared_residuals_n1.png",
    "fig7_decision_n1.png",
    "fig8_statistic_n500.png",
    "fig9_decision_n500.png",
)

#: Samples shown either side of the fault in the per-sample Figures 3 to 7: the whole record
#: of 20,000 samples of a 400-sample square wave would be a solid band.
ZOOM = 1500


# -- small pure helpers ------------------------------------------------------------------------


def rate(mask) -> float | None:
    """The fraction of True in ``mask``, or None when it is empty.

    >>> rate([True, False, False, False]), rate([])
    (0.25, None)
    """
    mask = np.asarray(mask, bool)
    return float(mask.mean()) if mask.size else None


def delay_from(mask, start: int) -> int | None:
    """Samples from index ``start`` to the first True at or after it, or None if there is none.

    >>> delay_from([True, False, False, True, True], 1), delay_from([True, False], 1)
    (2, None)
    """
    hits = np.flatnonzero(np.asarray(mask, bool)[start:])
    return int(hits[0]) if hits.size else None


def upper_exceedance(batch: Batch) -> np.ndarray:
    """Samples whose statistic is above the upper threshold (only that side of (11)).

    NaN statistics (a window not yet full) count as no exceedance.
    """
    with np.errstate(invalid="ignore"):
        return np.asarray(batch.statistic > batch.upper)


def full_windows(batch: Batch) -> np.ndarray:
    """Samples whose window is full, i.e. whose statistic exists."""
    return ~np.isnan(batch.statistic)


def bode(b, a, w) -> tuple[np.ndarray, np.ndarray]:
    """Magnitude (dB) and unwrapped phase (degrees) of ``B(q^-1)/A(q^-1)`` at ``w`` rad/sample.

    ``b`` and ``a`` are coefficient lists in powers of ``q^-1``, starting with ``q^0``.

    ``0.5 q^-1 / (1 - 0.5 q^-1)`` has unit gain at DC, and a gain of 1/3 and a phase of -180
    degrees at the Nyquist frequency:

    >>> mag, ph = bode([0.0, 0.5], [1.0, -0.5], [1e-6, np.pi])
    >>> bool(abs(mag[0]) < 1e-9), round(float(mag[1]), 3), round(float(ph[1]), 1)
    (True, -9.542, -180.0)
    """
    from scipy.signal import freqz

    _, h = freqz(np.asarray(b, float), np.asarray(a, float), worN=np.asarray(w, float))
    return 20.0 * np.log10(np.abs(h)), np.degrees(np.unwrap(np.angle(h)))


def dc_gain(b, a) -> float:
    """Steady-state gain ``B(1) / A(1)`` of ``B(q^-1) / A(q^-1)`` (coefficients from ``q^0``).

    >>> round(dc_gain([0.0, 0.1067], [1.0, -0.8930]), 4)
    0.9972
    """
    return float(np.sum(b) / np.sum(a))


def _finite_or_none(x):
    """JSON has no NaN or infinity; a quantity that does not exist is null."""
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite_or_none(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


# -- the experiment ----------------------------------------------------------------------------


def make_loop(seed: int) -> plants.ClosedLoop:
    """The paper's loop: process (12) under PI (14), with the reference spelled out."""
    return plants.dc_motor(
        seed=seed,
        noise_std=NOISE_STD,
        reference=plants.square_wave(REFERENCE["low"], REFERENCE["high"], REFERENCE["period"]),
    )


def loop_spec(
    *,
    train: int,
    lags: int,
    level: float,
    window: int,
    estimator: str = "diagonal",
    noise_variance: float | None = None,
) -> LoopSpec:
    """A spec of model (13) with the given undermodelling, training and test settings."""
    return LoopSpec.model_validate(
        {
            "model": MODEL,
            "undermodelling": {"lags": lags, "estimator": estimator},
            "noise_variance": noise_variance,
            "training": {"samples": train},
            "test": {"window": window, "level": level, "calibration": "chi2"},
        }
    )


def fit_and_replay(
    spec: LoopSpec, train: plants.Trace, *records: plants.Trace
) -> tuple[Detector, list[Batch]]:
    """Fit one detector and test each record from the same trained state.

    Each record gets its own copy of the trained detector (through its state), so that a record
    does not start with the window left by the one before.
    """
    det = Detector(spec).fit(train.u, train.y)
    state = det.to_state()
    return det, [Detector.from_state(state).process(r.u, r.y) for r in records]


@dataclass
class Reproduction:
    """The records, the detectors and the batches of one run, and their :attr:`summary`.

    ``detectors`` is keyed by test: ``"n1"`` (undermodelling-aware, N = 1), ``"n1_noise_only"``
    (the known ``sigma_w2``, L = 0), ``"n500"``, ``"marginal_n1"``, ``"marginal_n500"`` (the
    marginal estimator), ``"constant_n1"``, ``"constant_n500"`` (L = 0, the variance estimated);
    ``batches`` by ``(test, record)``, record ``"clean"`` or ``"faulty"``.
    """

    setup: dict
    train: plants.Trace
    clean: plants.Trace
    faulty: plants.Trace
    detectors: dict = field(default_factory=dict)
    batches: dict = field(default_factory=dict)
    summary: dict = field(default_factory=dict)


def reproduce(
    *,
    seed: int = DEFAULTS["seed"],
    train: int = DEFAULTS["train"],
    samples: int = DEFAULTS["samples"],
    fault_at: int = DEFAULTS["fault_at"],
    lags: int = DEFAULTS["lags"],
    level: float = DEFAULTS["level"],
) -> Reproduction:
    """Simulate the three records, run the tests, and summarise them.

    Parameters
    ----------
    seed
        Noise seed of the training record; the test records use ``seed + 1``.
    train
        Training samples (``training.samples``).
    samples
        Length of each test record; must exceed the window N = 500.
    fault_at
        First sample of the faulty record that the pole fault acts on, ``1 <= fault_at < samples``.
    lags
        The FIR length L of the undermodelling.
    level
        The level of test (11), two-sided.

    Raises
    ------
    ValueError
        On inconsistent lengths.
    pydantic.ValidationError
        When the settings make an invalid spec (too few training samples for L, say).
    """
    if samples <= WINDOW:
        raise ValueError(f"--samples must exceed the window N = {WINDOW}, got {samples}")
    if not 1 <= fault_at < samples:
        raise ValueError(
            f"--fault-at must be in [1, {samples - 1}] for --samples {samples}, got {fault_at}"
        )
    training = make_loop(seed).run(train)
    clean = make_loop(seed + 1).run(samples)
    loop = make_loop(seed + 1)
    loop.schedule(plants.Fault(FAULT_KIND, at=fault_at))
    faulty = loop.run(samples)

    def spec(**kw):
        return loop_spec(train=train, level=level, **{"lags": lags, **kw})

    both, clean_only = ("clean", "faulty"), ("clean",)
    tests = {  # name: (spec, records it is run on)
        "n1": (spec(window=1), both),
        "n1_noise_only": (spec(lags=0, window=1, noise_variance=NOISE_STD**2), both),
        "n500": (spec(window=WINDOW), both),
        "marginal_n1": (spec(window=1, estimator="marginal"), clean_only),
        "marginal_n500": (spec(window=WINDOW, estimator="marginal"), clean_only),
        "constant_n1": (spec(lags=0, window=1), clean_only),
        "constant_n500": (spec(lags=0, window=WINDOW), both),
    }
    records = {"clean": clean, "faulty": faulty}
    batches, detectors = {}, {}
    for name, (test_spec, labels) in tests.items():
        det, out = fit_and_replay(test_spec, training, *(records[r] for r in labels))
        detectors[name] = det
        for label, batch in zip(labels, out):
            batches[name, label] = batch

    setup = {
        "plant": "plants.dc_motor: process (12) under PI (14), output noise N(0, sigma_w^2)",
        "process": {
            "b": loop.process_b.tolist(),
            "a": loop.process_a.tolist(),
            "note": "b lists the coefficients of u(t-1), u(t-2), ...",
        },
        "controller": list(loop.controller),
        "noise_std": NOISE_STD,
        # the model's is 14 % higher, which gives the residual its mean (see docs/paper.md)
        "dc_gain": {
            "process": loop.dc_gain,
            "model": dc_gain([0.0] * MODEL["nk"] + MODEL["b"], [1.0, *MODEL["a"]]),
        },
        "reference": {"kind": "square_wave", **REFERENCE},
        "model": dict(MODEL),
        "lags": lags,
        "window": WINDOW,
        "level": level,
        "estimator": "diagonal",
        "calibration": "chi2",
        "training": {"seed": seed, "samples": train},
        "test": {
            "seed": seed + 1,
            "samples": samples,
            "note": "the faulty record has the same seed: it equals the fault-free record "
            "before the fault",
        },
        "fault": {
            "kind": FAULT_KIND,
            "at": fault_at,
            "denominator": loop.faulty_denominator().tolist(),
        },
    }
    rep = Reproduction(setup, training, clean, faulty, detectors, batches)
    rep.summary = summarise(rep)
    return rep


def _estimates(det: Detector) -> dict:
    noise = det.noise
    return {
        "estimator": noise.estimator,
        "sigma_w2": noise.sigma_w2,
        "sigma_w": math.sqrt(noise.sigma_w2),
        "alpha": noise.alpha,
        "lambda": noise.lam,
        "on_bound": list(noise.on_bound),
    }


def summarise(rep: Reproduction) -> dict:
    """The numbers of the report (see the module doc); no NaN, missing values are None."""
    b, detectors = rep.batches, rep.detectors
    training = detectors["n500"].training
    fault_at = rep.setup["fault"]["at"]
    n500, n500_f = b["n500", "clean"], b["n500", "faulty"]
    full = full_windows(n500)
    noise_only = b["n1_noise_only", "clean"]
    n1 = {
        "false_alarm_rate_undermodelling": rate(upper_exceedance(b["n1", "clean"])),
        "false_alarm_rate_noise_only": rate(upper_exceedance(noise_only)),
        "two_sided_rejection_rate": rate(b["n1", "clean"].alarm),
        "threshold_factor": float(b["n1", "clean"].upper[0]),
        "noise_only_threshold": float(noise_only.upper[0] * noise_only.variance[0]),
        "note": "the false-alarm rates count only eps^2(k) > c_{1-a/2} sigma2(k), the upper "
        "threshold of Figures 6 and 7, on the fault-free record; two_sided_rejection_rate "
        "is the whole of (11) with N = 1",
        "fault_free_samples": len(noise_only),
    }
    n500_summary = {
        "h0_rejection_rate": rate(n500.alarm[full]),
        "windows": int(full.sum()),
        "lower": float(n500.lower[0]),
        "upper": float(n500.upper[0]),
        "detection_delay_samples": delay_from(n500_f.alarm, fault_at),
        "in_rejection_before_fault": bool(n500_f.alarm[fault_at - 1]),
        "mean_test_rejection_rate": rate(n500.mean_alarm[full]),
        "mean_band": [float(n500.mean_lower[0]), float(n500.mean_upper[0])],
        # the normalised training residuals: their mean is what the mean test sees, and their
        # variance and correlation are why chi2(N) is only an approximation here
        "training_z_mean": training["z_mean"],
        "training_z_var": training["z_var"],
        "training_z_lag1_autocorrelation": training["z_lag1_autocorrelation"],
        "note": "h0_rejection_rate and the detection delay use the variance test (11) only; the "
        "mean test is reported separately",
    }
    diag, marg = detectors["n500"].noise, detectors["marginal_n500"].noise
    marginal = _estimates(detectors["marginal_n500"])
    m500 = b["marginal_n500", "clean"]
    marginal.update(
        {
            "alpha_ratio": marg.alpha / diag.alpha if diag.alpha > 0 else None,
            "n1_false_alarm_rate_undermodelling": rate(upper_exceedance(b["marginal_n1", "clean"])),
            "n1_two_sided_rejection_rate": rate(b["marginal_n1", "clean"].alarm),
            "n500_h0_rejection_rate": rate(m500.alarm[full_windows(m500)]),
        }
    )
    c500 = b["constant_n500", "clean"]
    constant = {
        "sigma2": detectors["constant_n500"].noise.sigma_w2,
        "n1_false_alarm_rate": rate(upper_exceedance(b["constant_n1", "clean"])),
        "n1_two_sided_rejection_rate": rate(b["constant_n1", "clean"].alarm),
        "n500_h0_rejection_rate": rate(c500.alarm[full_windows(c500)]),
        "detection_delay_samples": delay_from(b["constant_n500", "faulty"].alarm, fault_at),
        "in_rejection_before_fault": bool(b["constant_n500", "faulty"].alarm[fault_at - 1]),
        "note": "L = 0 with sigma2 estimated from the training residuals: the threshold that "
        "neither models undermodelling nor assumes the noise variance known",
    }
    return _finite_or_none(
        {
            "setup": rep.setup,
            "n1": n1,
            "n500": n500_summary,
            "estimates": _estimates(detectors["n500"]),
            "marginal": marginal,
            "constant_variance": constant,
        }
    )


# -- output ------------------------------------------------------------------------------------


def _num(x, fmt: str = ".4f") -> str:
    return "n/a" if x is None else format(x, fmt)


def format_table(summary: dict) -> str:
    """The summary as the readable report that ``loopwatch paper`` prints by default."""
    s, n1, n500 = summary["setup"], summary["n1"], summary["n500"]
    est, marg = summary["estimates"], summary["marginal"]
    fault = s["fault"]
    den = " ".join(
        f"{'-' if c < 0 else '+'} {abs(c):.2f} q^-{i}"
        for i, c in enumerate(fault["denominator"][1:], start=1)
    )
    delay = n500["detection_delay_samples"]
    delay_text = "never detected" if delay is None else f"{delay} samples"
    before = (
        "already in rejection just before the fault"
        if n500["in_rejection_before_fault"]
        else "not in rejection just before the fault"
    )
    ref = s["reference"]
    rows = [
        "Section 5 of the paper: DC motor-generator (12) under PI (14), model (13)",
        f"  L = {s['lags']}, level {s['level']:g}, diagonal estimator, chi2 thresholds",
        f"  reference: square wave {ref['low']}/{ref['high']}, period {ref['period']}; "
        f"noise sigma_w = {s['noise_std']:g}",
        f"  training: seed {s['training']['seed']}, {s['training']['samples']} samples; "
        f"test: seed {s['test']['seed']}, {s['test']['samples']} samples, fault-free and with "
        f"the pole fault 1 {den} from sample {fault['at']}",
        "",
        f"N = 1, fault-free record, upper threshold only (eps^2 > c_{{1-a/2}} sigma2, "
        f"c = {n1['threshold_factor']:.4g}), as in Figures 6 and 7",
        f"  false-alarm rate, undermodelling-aware threshold   {_num(n1['false_alarm_rate_undermodelling'])}",
        f"  false-alarm rate, noise-only threshold (0.01^2)    {_num(n1['false_alarm_rate_noise_only'])}",
        f"  two-sided rejection rate of (11), for completeness {_num(n1['two_sided_rejection_rate'])}",
        "",
        f"N = {s['window']}, chi2({s['window']}) band [{n500['lower']:.1f}, {n500['upper']:.1f}]",
        f"  fault-free windows rejecting H0 (11)               {_num(n500['h0_rejection_rate'])}"
        f" of {n500['windows']}",
        f"  detection delay after the fault                    {delay_text} ({before})",
        f"  mean test rejects (not part of (11))               {_num(n500['mean_test_rejection_rate'])}"
        f"  (training mean of z: {_num(n500['training_z_mean'], '.3f')})",
        "",
        "Estimates, diagonal likelihood (the default)",
        f"  sigma_w2 {est['sigma_w2']:.4g} (sigma_w {est['sigma_w']:.4g}), alpha {est['alpha']:.4g},"
        f" lambda {est['lambda']:.6g}",
    ]
    rows += [f"  on bound: {b}" for b in est["on_bound"]]
    rows += [
        "Estimates, marginal likelihood (for comparison)",
        f"  sigma_w2 {marg['sigma_w2']:.4g}, alpha {marg['alpha']:.4g}, lambda {marg['lambda']:.4g};"
        f" alpha / diagonal alpha = {_num(marg['alpha_ratio'], '.3g')}",
        f"  N = 1 false-alarm rate {_num(marg['n1_false_alarm_rate_undermodelling'])}, "
        f"two-sided {_num(marg['n1_two_sided_rejection_rate'])}; "
        f"N = {s['window']} H0 rejection rate {_num(marg['n500_h0_rejection_rate'])}",
    ]
    rows += [f"  on bound: {b}" for b in marg["on_bound"]]
    const = summary["constant_variance"]
    cdelay = const["detection_delay_samples"]
    rows += [
        "Baseline: L = 0, constant variance estimated from the training residuals",
        f"  sigma2 {const['sigma2']:.4g}; N = 1 false-alarm rate {_num(const['n1_false_alarm_rate'])}; "
        f"N = {s['window']} H0 rejection rate {_num(const['n500_h0_rejection_rate'])}, detection "
        f"delay {'never' if cdelay is None else f'{cdelay} samples'}",
    ]
    return "\n".join(rows)


def write_figures(rep: Reproduction, directory: str | Path) -> list[Path]:
    """Write the PNGs of Figures 2 to 9 (names in :data:`FIGURES`) into ``directory``."""
    plt = pyplot()
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    fault_at = rep.setup["fault"]["at"]
    k = np.arange(len(rep.faulty))
    zoom = slice(max(0, fault_at - ZOOM), min(len(k), fault_at + ZOOM))
    n1, noise_only = rep.batches["n1", "faulty"], rep.batches["n1_noise_only", "faulty"]
    n500 = rep.batches["n500", "faulty"]
    paths = []

    def save(fig, name):
        figures.save(fig, out / name)
        paths.append(out / name)

    def fault_line(ax):
        ax.axvline(fault_at, color="grey", lw=0.8, ls=":", label="fault")

    # Figure 2: the frequency responses of process (12) and model (13)
    proc = rep.setup["process"]  # its b lists u(t-1), u(t-2), ...: prepend the q^0 term
    w = np.logspace(-3, np.log10(np.pi), 400)
    process = bode([0.0, *proc["b"]], proc["a"], w)
    model_b = [0.0] * MODEL["nk"] + MODEL["b"]
    model = bode(model_b, [1.0, *MODEL["a"]], w)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    ax1.semilogx(w, process[0], "-", label="process (12)")
    ax1.semilogx(w, model[0], "--", label="model (13)")
    ax1.set_ylabel("magnitude [dB]")
    ax1.legend()
    ax2.semilogx(w, process[1], "-")
    ax2.semilogx(w, model[1], "--")
    ax2.set_ylabel("phase [deg]")
    ax2.set_xlabel("frequency [rad/sample]")
    fig.suptitle("Figure 2: Bode diagram of the process and the model")
    save(fig, FIGURES[0])

    def per_sample(name, title, series, ylabel):
        fig, ax = plt.subplots(figsize=(8, 3.5))
        for values, style in series:
            ax.plot(k[zoom], values[zoom], **style)
        fault_line(ax)
        ax.set_xlabel("sample k")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.legend(loc="upper right", fontsize="small")
        save(fig, name)

    per_sample(
        FIGURES[1],
        "Figure 3: input before and after the fault",
        [(rep.faulty.u, {"lw": 0.8, "label": "u"})],
        "u",
    )
    per_sample(
        FIGURES[2],
        "Figure 4: output before and after the fault",
        [
            (rep.faulty.y, {"lw": 0.8, "label": "y"}),
            (rep.faulty.r, {"lw": 1.0, "ls": "--", "label": "r"}),
        ],
        "y, r",
    )
    per_sample(
        FIGURES[3],
        "Figure 5: residuals of model (13)",
        [(n1.residual, {"lw": 0.6, "label": "eps"})],
        "eps",
    )
    per_sample(
        FIGURES[4],
        "Figure 6: squared residuals and the N = 1 thresholds",
        [
            (n1.residual**2, {"lw": 0.6, "color": "tab:blue", "label": "eps^2"}),
            (
                n1.upper * n1.variance,
                {"lw": 1.2, "color": "k", "label": "c sigma2(k), undermodelling"},
            ),
            (
                noise_only.upper * noise_only.variance,
                {"lw": 1.2, "color": "k", "ls": "--", "label": "c sigma_w^2, noise only"},
            ),
        ],
        "eps^2",
    )
    per_sample(
        FIGURES[5],
        "Figure 7: H0 (0) or H1 (1) for N = 1, upper threshold",
        [
            (
                upper_exceedance(n1).astype(float),
                {"lw": 0.6, "drawstyle": "steps-post", "label": "decision"},
            )
        ],
        "H0 / H1",
    )

    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(k, n500.statistic, lw=0.8, label="S(N)")
    ax.axhline(n500.upper[0], color="k", lw=1.0, label="c_{1-a/2}")
    ax.axhline(n500.lower[0], color="k", lw=1.0, ls="--", label="c_{a/2}")
    if np.nanmax(n500.statistic) > 10 * n500.upper[0]:
        ax.set_yscale("log")  # after the fault S grows by orders of magnitude
    fault_line(ax)
    ax.set_xlabel("sample k")
    ax.set_ylabel("S(N)")
    ax.set_title(f"Figure 8: test statistic S(N) for N = {WINDOW}")
    ax.legend(loc="upper left", fontsize="small")
    save(fig, FIGURES[6])

    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(k, n500.alarm.astype(float), lw=0.8, drawstyle="steps-post", label="decision")
    fault_line(ax)
    ax.set_ylim(-0.1, 1.1)
    ax.set_xlabel("sample k")
    ax.set_ylabel("H0 / H1")
    ax.set_title(f"Figure 9: H0 (0) or H1 (1) for N = {WINDOW}")
    ax.legend(loc="upper left", fontsize="small")
    save(fig, FIGURES[7])
    return paths


# -- command line ------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``loopwatch paper``."""
    parser.formatter_class = HelpFormatter
    parser.epilog = """\
The paper gives neither the reference nor the faulty poles: the reference is a square wave
0.5/1.0 of period 400, and the fault moves the denominator of (12) to 1 - 1.70 q^-1 + 0.75 q^-2.
Training uses SEED, the fault-free and the faulty test record SEED+1 (so they are equal before
the fault). The N = 1 false-alarm rates count only the upper threshold, as Figures 6 and 7 do;
the two-sided rate is reported too. Exit status 2 on inconsistent settings.
"""
    parser.add_argument(
        "--json", action="store_true", help="print one JSON object instead of the table"
    )
    parser.add_argument(
        "--plots",
        metavar="DIR",
        help="write the PNGs of Figures 2 to 9 into DIR (needs matplotlib)",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=DEFAULTS["seed"],
        help="noise seed of the training record; the test records use SEED+1",
    )
    parser.add_argument(
        "--train", type=int_at_least(1), default=DEFAULTS["train"], help="training samples"
    )
    parser.add_argument(
        "--samples",
        type=int_at_least(WINDOW + 1),
        default=DEFAULTS["samples"],
        help="length of the fault-free and of the faulty test record",
    )
    parser.add_argument(
        "--fault-at",
        type=int_at_least(1),
        default=DEFAULTS["fault_at"],
        help="first sample of the faulty record with the pole fault",
    )
    parser.add_argument(
        "--lags",
        type=int_at_least(0),
        default=DEFAULTS["lags"],
        help="FIR length L of the undermodelling",
    )
    parser.add_argument(
        "--level",
        type=test_level,
        default=DEFAULTS["level"],
        help="level of the two-sided test (11)",
    )


def run(args: argparse.Namespace) -> int:
    """Run ``loopwatch paper``; 0 on success, 2 on bad settings."""
    if args.plots:
        try:
            pyplot()  # fail before the simulation, not after it
        except RuntimeError as exc:
            print(f"loopwatch paper: --plots: {exc}", file=sys.stderr)
            return 2
    try:
        rep = reproduce(
            seed=args.seed,
            train=args.train,
            samples=args.samples,
            fault_at=args.fault_at,
            lags=args.lags,
            level=args.level,
        )
    except ValidationError as exc:
        print(f"loopwatch paper: {format_validation(exc)}", file=sys.stderr)
        return 2
    except (ValueError, EstimationError) as exc:  # inconsistent lengths, or a failed fit
        print(f"loopwatch paper: {exc}", file=sys.stderr)
        return 2
    summary = dict(rep.summary)
    if args.plots:
        try:
            paths = write_figures(rep, args.plots)
        except OSError as exc:
            print(f"loopwatch paper: --plots {args.plots}: {exc}", file=sys.stderr)
            return 2
        summary["figures"] = [str(p) for p in paths]
    if args.json:
        print(json.dumps(summary, allow_nan=False))
    else:
        print(format_table(summary))
        if args.plots:
            print(f"\nfigures written to {args.plots}: " + ", ".join(p.name for p in paths))
    return 0
