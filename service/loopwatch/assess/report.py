"""All assessments of one loop over one record: the JSON object of ``loopwatch assess``.

Every assessment that the data cannot support is ``null`` and its reason is in ``reasons``
(keyed like the assessment); nothing here raises on a short, constant or manual record.

>>> from loopwatch.assess import assess
>>> rng = np.random.default_rng(4)
>>> n = 3600
>>> y = np.sin(2 * np.pi * np.arange(n) / 120.0) + 0.2 * rng.standard_normal(n)
>>> out = assess(-0.5 * y, y, np.zeros(n), sample_time=2.0, dead_time=1)
>>> out["oscillation"]["detected"], round(out["oscillation"]["period_s"])
(True, 240)
>>> out["stiction"]["detected"], out["harris_index"] is not None
(False, True)
>>> flat = assess(np.ones(50), np.ones(50), sample_time=1.0)
>>> flat["oscillation"], flat["reasons"]["oscillation"]
(None, '50 samples of the control error, at least 100 needed')
"""

from __future__ import annotations

import numpy as np

from . import basic, harris, oscillation, stiction
from .signals import Detrended, Unassessable, detrend, longest_run

#: fewest automatic samples for the stiction methods
MIN_STICTION_SAMPLES = 256


def assess(
    u: np.ndarray,
    y: np.ndarray,
    r: np.ndarray | None = None,
    manual: np.ndarray | None = None,
    *,
    sample_time: float,
    dead_time: int | None = None,
    u_limits: tuple[float, float] | None = None,
) -> dict:
    """Assess one loop from its controller output ``u``, measurement ``y`` and reference ``r``.

    Parameters
    ----------
    u, y : array
        Controller output and process measurement, one value a sample.
    r : array, optional
        Set point; without it the error is ``y`` less its trend, and variability and set-point
        changes are ``null``.
    manual : array of bool, optional
        True where the loop was in manual; absent means automatic throughout. Oscillation,
        stiction and the Harris index use the longest automatic stretch.
    sample_time : float
        Seconds between samples (for periods and the IAE).
    dead_time : int, optional
        Loop dead time in samples, including the hold's one (an ARX model's ``nk``); without
        it the Harris index is ``null``.
    u_limits : (low, high), optional
        Actuator limits; without them the saturation is ``null``.
    """
    u, y = np.asarray(u, dtype=np.float64), np.asarray(y, dtype=np.float64)
    n = len(u)
    if len(y) != n or (r is not None and len(r) != n) or (manual is not None and len(manual) != n):
        lengths = [
            n,
            len(y),
            None if r is None else len(r),
            None if manual is None else len(manual),
        ]
        raise ValueError(f"u, y, r and manual must have one length; got {lengths}")
    if not sample_time > 0:
        raise ValueError(f"sample_time must be > 0, got {sample_time}")
    auto = np.ones(n, bool) if manual is None else ~np.asarray(manual, dtype=bool)
    reasons: dict[str, str] = {}
    out: dict = {"samples": n, "sample_time": float(sample_time)}
    out["service_factor"] = basic.service_factor(auto) if n else None
    if not n:
        reasons["service_factor"] = "no samples"
    if u_limits is None:
        out["saturation"] = None
        reasons["saturation"] = "the actuator limits are unknown: give quality.u_min and u_max"
    elif not auto.any():
        out["saturation"] = None
        reasons["saturation"] = "no sample in automatic"
    else:
        out["saturation"] = basic.saturation(u[auto], u_limits)
    if r is None:
        out["variability"] = out["setpoint_changes"] = None
        reasons["variability"] = reasons["setpoint_changes"] = "no set point (r) given"
    else:
        r = np.asarray(r, dtype=np.float64)
        out["setpoint_changes"] = basic.setpoint_changes(r[auto]) if auto.any() else None
        out["variability"] = basic.variability((r - y)[auto], sample_time) if auto.any() else None
        if not auto.any():
            reasons["variability"] = reasons["setpoint_changes"] = "no sample in automatic"

    run = longest_run(auto)
    ur, yr = u[run], y[run]
    e = (r[run] - yr) if r is not None else -yr
    error = Detrended(e, "the control error")  # shared by the oscillation, stiction and Harris
    try:
        osc = oscillation.oscillation(error, sample_time)
    except Unassessable as exc:
        osc = None
        reasons["oscillation"] = _reason(exc, run, n)
    out["oscillation"] = osc
    out["stiction"] = _stiction(ur, yr, error, osc, sample_time, reasons, run, n)
    if dead_time is None:
        out["harris_index"] = None
        reasons["harris_index"] = "the dead time is unknown: give it, or a spec with model.nk"
    else:
        try:
            error.at_least(1)
            out["harris_index"] = harris.harris_index(e, int(dead_time))
        except Unassessable as exc:
            out["harris_index"] = None
            reasons["harris_index"] = _reason(exc, run, n)
    out["reasons"] = reasons
    return out


def score(a: dict) -> float:
    """A loop's bad-actor score from its assessments, in ``[0, 4]``; larger is worse.

    ``stiction.index + oscillating + (1 - service_factor) + saturation``, each term in
    ``[0, 1]`` and a ``null`` one counting 0.

    >>> score({"stiction": {"index": 0.667}, "oscillation": {"detected": True},
    ...        "service_factor": 0.9, "saturation": None})
    1.767
    """
    stiction = a["stiction"]["index"] if a["stiction"] else 0.0
    oscillating = 1.0 if a["oscillation"] and a["oscillation"]["detected"] else 0.0
    manual = 1.0 - a["service_factor"] if a["service_factor"] is not None else 0.0
    return round(float(stiction + oscillating + manual + (a["saturation"] or 0.0)), 6)


def _reason(exc: Exception, run: slice, n: int) -> str:
    if run.stop == run.start:
        return "no sample in automatic"
    if run.stop - run.start < n:
        return f"the longest automatic stretch (samples {run.start + 1}-{run.stop}): {exc}"
    return str(exc)


def _stiction(u, y, error, osc, sample_time, reasons, run, n) -> dict | None:
    try:
        x = error.at_least(MIN_STICTION_SAMPLES)
        du = detrend(u, "u", MIN_STICTION_SAMPLES)
        dy = detrend(y, "y", MIN_STICTION_SAMPLES)
    except Unassessable as exc:
        reasons["stiction"] = _reason(exc, run, n)
        return None
    methods: dict[str, dict] = {}
    try:
        methods["bicoherence"] = stiction.bicoherence_test(x)
    except Unassessable as exc:
        methods["bicoherence"] = {"verdict": None, "figure": None, "reason": str(exc)}
    if osc is not None and osc["detected"]:
        period = osc["period_s"] / sample_time
        methods["cross_correlation"] = stiction.cross_correlation_test(du, dy, period)
        methods["curve_fit"] = stiction.curve_fit_test(du, period)
    else:
        absent = {
            "verdict": None,
            "figure": None,
            "reason": "needs an oscillation and none was detected",
        }
        methods["cross_correlation"] = dict(absent)
        methods["curve_fit"] = dict(absent)
    methods["qualitative_shape"] = stiction.qualitative_shape_test(du, dy)
    return stiction.combine(methods, oscillating=bool(osc is not None and osc["detected"]))
