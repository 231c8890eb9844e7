"""The loop specification: one entry of the registry, and what ``loopwatch analyze`` reads.

Every section forbids unknown keys, so that a typo (``lamda:``) is an error naming the field
rather than a silently ignored setting.

>>> spec = LoopSpec.model_validate({"model": {"a": [-0.893], "b": [0.1067], "nk": 1}})
>>> spec.model.na, spec.model.nb, spec.undermodelling.lags, spec.test.window
(1, 1, 20, 500)
>>> LoopSpec.model_validate({"model": {"na": 1}})
Traceback (most recent call last):
...
pydantic_core._pydantic_core.ValidationError: 1 validation error for LoopSpec
model
  Value error, give either the coefficients 'a' and 'b', or the orders 'na' and 'nb' to identify them [type=value_error, input_value={'na': 1}, input_type=dict]
...
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

#: A loop id: one or more ``/``-separated chunks of ``[A-Za-z0-9_-]``, so that plant hierarchy
#: (``site1/area2/fic101``) maps onto Zenoh key expressions.
LOOP_ID_PATTERN = r"^[A-Za-z0-9_-]+(/[A-Za-z0-9_-]+)*$"
_LOOP_ID = re.compile(LOOP_ID_PATTERN)
#: the bound of the dead-time search of a model whose ``nk`` is ``auto``, in samples
MAX_DELAY = 60
#: how many times ``training.samples`` a loop's training may extend to by default (doubling:
#: three more fits); 8 x 3,000 samples is under 7 hours at 1 s
EXTEND = 8
#: the largest ``test.arl0`` (samples): the calibration's bootstrap simulates 0.6 x 4 x ARL0
#: samples, so a larger target would cost gigabytes at the fit
MAX_ARL0 = 1e7
#: the default ARL0 is one false alarm per loop per week at the loop's sample period
WEEK_S = 7 * 24 * 3600.0


def is_loop_id(text: str) -> bool:
    """Whether ``text`` is a valid loop id."""
    return bool(_LOOP_ID.match(text))


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ModelSpec(_Section):
    """The nominal reduced-order ARX model ``A(q) y(t) = B(q) u(t)``.

    ``A = 1 + a1 q^-1 + ... + a_na q^-na`` and ``B = q^-nk (b1 + b2 q^-1 + ...)``. Give the
    coefficients ``a`` and ``b``, or only the orders ``na``, ``nb`` (and ``nk``) to identify them
    by least squares from the training samples. An order given as ``auto`` is chosen on the
    training data (:mod:`loopwatch.core.structure`: ``na`` and ``nb`` up to 3, the dead time
    ``nk`` up to :data:`MAX_DELAY` samples, by a validation criterion); the choice and its criterion
    values are in the detector's ``params``, and a dead time at the bound fails the training.
    ``u0``, ``y0`` is the operating point that is
    subtracted from the signals; when the model is identified and no operating point is given,
    the training means are used, because an ARX model without an intercept fitted to raw
    signals far from zero would otherwise be biased.
    """

    a: list[float] | None = None
    b: list[float] | None = None
    na: Annotated[int, Field(ge=0, le=20)] | Literal["auto"] | None = None
    nb: Annotated[int, Field(ge=1, le=20)] | Literal["auto"] | None = None
    nk: Annotated[int, Field(ge=0, le=200)] | Literal["auto"] = 1
    u0: float | None = None
    y0: float | None = None

    @model_validator(mode="after")
    def _coefficients_or_orders(self) -> ModelSpec:
        if self.a is not None and self.b is not None:
            if self.selected:
                raise ValueError(
                    "'auto' orders are for an identified model: give them without "
                    "the coefficients 'a' and 'b'"
                )
            if not self.b:
                raise ValueError("'b' needs at least one coefficient")
            for name, order, coef in (("na", self.na, self.a), ("nb", self.nb, self.b)):
                if order is not None and order != len(coef):
                    raise ValueError(f"'{name}' is {order} but {len(coef)} coefficients were given")
            object.__setattr__(self, "na", len(self.a))
            object.__setattr__(self, "nb", len(self.b))
        elif self.a is None and self.b is None:
            if self.na is None or self.nb is None:
                raise ValueError(
                    "give either the coefficients 'a' and 'b', or the orders 'na' and 'nb' "
                    "to identify them"
                )
        else:
            raise ValueError("'a' and 'b' go together: give both coefficient lists or neither")
        return self

    @property
    def identified(self) -> bool:
        """True when the coefficients must be identified from training data."""
        return self.a is None

    @property
    def selected(self) -> bool:
        """True when some order is ``auto``, to be chosen on the training data."""
        return "auto" in (self.na, self.nb, self.nk)

    def largest_orders(self) -> tuple[int, int, int]:
        """``(na, nb, nk)``, an ``auto`` order at its search's largest value: what the history
        and the training set must allow for before the orders are chosen."""
        na, nb, nk = self.na, self.nb, self.nk  # the validator has set na and nb
        return (
            na if isinstance(na, int) else 3,
            nb if isinstance(nb, int) else 3,
            nk if isinstance(nk, int) else MAX_DELAY,
        )


class UndermodellingSpec(_Section):
    """The stochastic-embedding description of the unmodelled dynamics.

    ``lags`` is the FIR length L; ``lags: 0`` disregards undermodelling
    (``sigma2(k) = sigma_w2``). ``estimator`` chooses the likelihood that estimates
    ``sigma_w2, alpha, lambda``: ``diagonal`` (the default) or ``marginal``; see
    :mod:`loopwatch.core.estimation` for what each assumes. ``input`` is what the term's
    lagged energy is of: ``level``, the input deviation itself (the paper's law, and the only
    form of ``test.method: window``), or ``change``, its change from one sample to the next
    (an undermodelling with no static-gain error; docs/method.md, "Excitation, and the
    input's change").
    """

    lags: int = Field(20, ge=0, le=1000)
    estimator: Literal["diagonal", "marginal"] = "diagonal"
    input: Literal["level", "change"] = "level"


class TrainingSpec(_Section):
    """How many good samples commission the loop (identification, estimation, calibration).

    ``max_samples``: a ``cusum`` loop whose training record cannot support its ARL0 or does not
    identify the process gain trains on: its record doubles, up to this many samples (by default
    :data:`EXTEND` times ``samples``), before it settles for not alarming. Equal to ``samples``,
    it never extends.
    """

    samples: int = Field(3000, ge=100, le=10_000_000)
    max_samples: int | None = Field(None, ge=100, le=10_000_000)

    @model_validator(mode="after")
    def _at_least_samples(self) -> TrainingSpec:
        if self.max_samples is not None and self.max_samples < self.samples:
            raise ValueError(
                f"max_samples ({self.max_samples}) must be at least samples ({self.samples})"
            )
        return self

    def most(self) -> int:
        """The longest training record: ``max_samples``, or its default."""
        if self.max_samples is not None:
            return self.max_samples
        return max(self.samples, min(EXTEND * self.samples, 10_000_000))

    def extended(self, n: int) -> int | None:
        """The next record's length after one of ``n`` samples that could not support the
        loop: twice as long, at most :meth:`most`; None where it is that long already."""
        most = self.most()
        return min(2 * n, most) if n < most else None


class TestSpec(_Section):
    """Which test decides, and its settings.

    ``method`` is ``window`` (the paper's window test (8) and decision (11)) or ``cusum`` (four
    CUSUMs on the whitened innovations of an ARARX model: mean up and down, variance up and
    down; :mod:`loopwatch.core.innovation`, docs/method.md). Left out, it is chosen by the
    entry (:func:`default_method`): ``cusum`` for a model identified from data, ``window``
    where the entry gives the coefficients or a setting only the window test reads.

    For ``window``: ``window`` is N, ``level`` the two-sided level of both the variance and the
    mean test, and ``calibration`` where the thresholds come from: ``chi2`` (the paper's
    chi2(N) quantiles) or ``scaled`` (a ``g * chi2(h)`` law matched to the window sum's mean and
    variance estimated on the training data; see :mod:`loopwatch.core.window`).

    For ``cusum``: ``arl0`` is the designed mean run length between false alarms of the four
    tests together, in samples; by default one week at the sample period measured in training
    (:func:`default_arl0`: 604,800 samples at 1 s), at most :data:`MAX_ARL0`.
    ``outside_training`` is what the CUSUMs do where the input takes the variance law beyond
    the largest value it gave in training (the law extrapolates), or changes by more over L
    samples than it did in training (the model's dynamics untested): ``hold`` (the default:
    not tested, the CUSUMs left where they are) or ``test`` (tested all the same); the status
    reports it either way (docs/method.md, "Coverage", "The input's change against its
    training").
    """

    __test__ = False  # not a pytest class, despite its name

    method: Literal["window", "cusum"] | None = None  # None: by the spec (LoopSpec)
    window: int = Field(500, ge=1, le=100_000)
    level: float = Field(1e-4, gt=0.0, lt=1.0)
    calibration: Literal["chi2", "scaled"] = "chi2"
    arl0: float | None = Field(None, ge=1.0, le=MAX_ARL0)
    outside_training: Literal["hold", "test"] = "hold"


def default_arl0(period: float | None) -> float:
    """One week of samples at ``period`` seconds (1 s when unknown), at most :data:`MAX_ARL0`.

    >>> default_arl0(1.0), default_arl0(180.0), default_arl0(None)
    (604800.0, 3360.0, 604800.0)
    """
    if period is None or not period > 0 or period != period:
        period = 1.0
    return min(WEEK_S / period, MAX_ARL0)


#: the settings only the window test reads: a spec that gives one, and no method, means it
WINDOW_SETTINGS = {"test": ("window", "level", "calibration"), "alarm": ("mean",)}


def default_method(spec: LoopSpec) -> Literal["window", "cusum"]:
    """``test.method`` where the spec leaves it out: ``cusum`` for a model identified from
    data, ``window`` (the paper's) where the spec gives the coefficients, the noise variance,
    an on-delay other than 1 or another setting of the window test only."""
    window = (
        not spec.model.identified
        or spec.noise_variance is not None
        or spec.alarm.on_delay not in (None, 1)
        or any(
            name in getattr(spec, section).model_fields_set
            for section, names in WINDOW_SETTINGS.items()
            for name in names
        )
    )
    return "window" if window else "cusum"


#: the window test's default on-delay, in samples (docs/method.md)
DEFAULT_ON_DELAY = 100


class AlarmSpec(_Section):
    """How test decisions become alarm events (see :mod:`loopwatch.monitor.alarms`).

    ``on_delay`` consecutive rejecting samples raise an alarm and ``off_delay`` consecutive
    accepting ones clear it. The default on-delay of the window test, 100 samples, with the
    default level 1e-4, brings fault-free alarm episodes to about one per loop per 10^5 samples
    on identified first-order models, for about 100 samples more detection delay
    (docs/method.md). With ``test.method: cusum`` the on-delay is 1 (the default there, and
    the only value accepted): a CUSUM's threshold already sets its false-alarm rate (ARL0), and
    it restarts at 0 when it crosses, so there are no consecutive rejections to count.

    ``off_delay`` defaults to the test window N: consecutive window statistics share all but
    one sample, so a statistic that has just re-entered its band would otherwise clear and
    raise again as it hovers at the threshold. For ``cusum`` the same default means that a
    crossing within N samples of the last one raises nothing new.

    ``mean`` makes the mean test raise alarms too; it is off by default
    because with ``chi2`` calibration a reduced model whose gain differs from the process's
    leaves a residual mean that the mean test rejects in every window (the paper's own model
    (13) does: see docs/paper.md). Its statistic is always reported. (``window`` only: the
    ``cusum`` mean tests alarm as the others do.)
    """

    on_delay: int | None = Field(None, ge=1, le=1_000_000)  # None: by method (LoopSpec)
    off_delay: int | None = Field(None, ge=1, le=1_000_000)
    mean: bool = False


class QualitySpec(_Section):
    """Data-quality rules (see :mod:`loopwatch.monitor.quality`); the defaults suit a steady sampler.

    ``gap``: seconds between samples beyond which the window restarts; by default five times
    the training records' median sample period. ``frozen``: consecutive samples with exactly the
    same ``y`` that mark the sensor frozen (0: never). ``stale``: wall-clock seconds without a
    sample before the loop is reported stale. ``liveliness``: the key expression of the
    publisher's Zenoh liveliness token, whose loss marks the loop stale at once. ``u_min`` and
    ``u_max``: the actuator's limits; a sample with ``u`` at or beyond one is saturated and not
    tested. ``reorder``: how many samples out of order are put back in order (by ``t``); 0
    means samples must arrive in order, and one that does not is refused.
    """

    gap: float | None = Field(None, gt=0.0)
    frozen: int = Field(50, ge=0, le=1_000_000)
    stale: float = Field(30.0, gt=0.0)
    liveliness: str | None = None
    u_min: float | None = None
    u_max: float | None = None
    reorder: int = Field(0, ge=0, le=10_000)

    @model_validator(mode="after")
    def _limits(self) -> QualitySpec:
        if self.u_min is not None and self.u_max is not None and not self.u_min < self.u_max:
            raise ValueError(f"u_min ({self.u_min}) must be below u_max ({self.u_max})")
        return self


class AssessSpec(_Section):
    """The loop assessments run online (see :mod:`loopwatch.monitor.assessor`, docs/assessments.md).

    ``enabled``: off by default, because the horizon's ring costs 9 bytes a sample (32 KB at the
    default 3,600; 13 once the samples carry ``r``), more than the rest of a loop; ``horizon``:
    the last samples assessed;
    ``every``: new samples between two refreshes; ``dead_time``: samples, for the Harris index
    (default the model's ``nk``).
    """

    enabled: bool = False
    horizon: int = Field(3600, ge=256, le=1_000_000)
    every: int = Field(300, ge=1, le=1_000_000)
    dead_time: int | None = Field(None, ge=1, le=10_000)


class ColumnsSpec(_Section):
    """Where a loop's tags are in a historian's wide export (``loopwatch analyze --registry``,
    ``loopwatch assess --registry``):
    the column names of ``u``, ``y`` and, optionally, ``r`` and ``mode``."""

    u: str = Field(min_length=1)
    y: str = Field(min_length=1)
    r: str | None = Field(None, min_length=1)
    mode: str | None = Field(None, min_length=1)


class LoopSpec(_Section):
    """One control loop: its model, undermodelling, training and test settings.

    ``id`` and ``samples`` (the key expression that the daemon subscribes to) are optional here,
    since ``loopwatch analyze`` needs neither; the daemon's registry requires both.
    ``noise_variance`` fixes ``sigma_w2`` at a known value instead of estimating it, as the
    paper assumes.
    """

    id: str | None = None
    samples: str | None = None
    model: ModelSpec
    undermodelling: UndermodellingSpec = UndermodellingSpec()
    noise_variance: float | None = Field(None, gt=0.0)
    training: TrainingSpec = TrainingSpec()
    test: TestSpec = TestSpec()
    alarm: AlarmSpec = AlarmSpec()
    quality: QualitySpec = QualitySpec()
    assess: AssessSpec = AssessSpec()
    columns: ColumnsSpec | None = None

    @field_validator("id")
    @classmethod
    def _check_id(cls, value: str | None) -> str | None:
        if value is not None and not is_loop_id(value):
            raise ValueError(
                f"loop id {value!r} must be '/'-separated chunks of [A-Za-z0-9_-], "
                "for example 'site1/area2/fic101'"
            )
        return value

    @field_validator("samples")
    @classmethod
    def _check_samples(cls, value: str | None) -> str | None:
        if value is not None and (
            not value
            or value.startswith("/")
            or value.endswith("/")
            or "//" in value
            or " " in value
        ):
            raise ValueError(f"samples key expression {value!r} is not a valid key expression")
        return value

    @model_validator(mode="after")
    def _enough_training(self) -> LoopSpec:
        m = self.model
        na, nb, nk = m.largest_orders()
        needed = max(na, nk + nb - 1, self.undermodelling.lags) + 10 * (na + nb + 3)
        if self.training.samples < needed:
            raise ValueError(
                f"training.samples is {self.training.samples}, but this model and "
                f"undermodelling need at least {needed}"
            )
        return self

    @model_validator(mode="after")
    def _method(self) -> LoopSpec:
        if self.test.method is None:
            self.__dict__["test"] = self.test.model_copy(update={"method": default_method(self)})
        cusum = self.test.method == "cusum"
        if cusum and not self.model.identified:
            raise ValueError(
                "test.method: cusum identifies its own model (ARARX, with a noise model): "
                "give the orders 'na', 'nb' (or 'auto'), not the coefficients 'a' and 'b'"
            )
        if cusum and self.noise_variance is not None:
            raise ValueError(
                "noise_variance: the window test's sigma_w2; test.method cusum estimates the "
                "innovation variance and takes none"
            )
        if cusum and self.alarm.on_delay not in (None, 1):
            raise ValueError(
                f"alarm.on_delay is {self.alarm.on_delay}, but test.method cusum alarms at its "
                "threshold's first crossing (its arl0 sets the false-alarm rate): leave "
                "on_delay out, or give 1"
            )
        if not cusum and self.undermodelling.input == "change":
            raise ValueError(
                "undermodelling.input: change is a form of test.method cusum; the window "
                "test's variance law is the paper's (level): leave input out, or give level"
            )
        if self.alarm.on_delay is None:
            # the default by method: the window's 100 (docs/method.md), the cusum's 1
            self.__dict__["alarm"] = self.alarm.model_copy(
                update={"on_delay": 1 if cusum else DEFAULT_ON_DELAY}
            )
        return self

    @model_validator(mode="after")
    def _share_sections(self) -> LoopSpec:
        # A plant's loops mostly share their settings, and a daemon holds thousands of specs:
        # equal sections become one (frozen, so sharing is safe) object, and so do their dumps.
        for name in SECTIONS:
            self.__dict__[name] = _shared(getattr(self, name))[0]
        # so does the set of the fields given (safe: pydantic copies it before a change)
        given = self.__pydantic_fields_set__
        object.__setattr__(
            self, "__pydantic_fields_set__", _FIELDS_SETS.setdefault(frozenset(given), given)
        )
        return self

    def describes(self, dumped: Mapping[str, Any] | None) -> bool:
        """Whether ``dumped`` (a saved :meth:`dump`) is this spec: the same dump, or one made
        before a section was added that, filled with the new section's defaults, is this spec
        (so that a state saved by an older version is not thrown away on an upgrade)."""
        if dumped is None:
            return False
        if dumped == self.dump():
            return True
        try:
            return LoopSpec.model_validate(dumped).dump() == self.dump()
        except ValueError:  # pydantic's ValidationError is one
            return False

    def dump(self) -> dict[str, Any]:
        """``model_dump(mode="json")``, with the sections' dicts shared between specs: read-only."""
        out: dict[str, Any] = {
            "id": self.id,
            "samples": self.samples,
            "noise_variance": self.noise_variance,
        }
        for name in SECTIONS:
            section = getattr(self, name)
            known = _DUMPS.get(id(section))
            out[name] = (
                known[1]
                if known is not None and known[0] is section
                else section.model_dump(mode="json")
            )
        # no columns: they are where an offline export keeps the tags, and adding them to a
        # running plant's registry must not retrain its loops
        return out


SECTIONS = ("model", "undermodelling", "training", "test", "alarm", "quality", "assess")
_SHARED: dict[tuple[str, str], tuple[_Section, dict]] = {}
_DUMPS: dict[
    int, tuple[_Section, dict]
] = {}  # by id of a shared section, which _SHARED keeps alive
_FIELDS_SETS: dict[frozenset, set] = {}


def _shared(section: _Section) -> tuple[_Section, dict]:
    key = (type(section).__name__, section.model_dump_json())
    found = _SHARED.get(key)
    if found is None:
        found = _SHARED[key] = (section, section.model_dump(mode="json"))
        _DUMPS[id(section)] = found
    return found
