"""Property-based tests (hypothesis), in memory: the sample decoder against the schema, and the
quality gate's reordering and duplicate refusal against a clean stream. No Zenoh here."""

from __future__ import annotations

import copy
import functools
import math
import random

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from loopwatch import wire
from loopwatch.monitor.runner import LoopRunner
from loopwatch.sim import plants
from loopwatch.spec import LoopSpec
from loopwatch.wire import SampleBlock

# -- the wire decoder against the pydantic schema ----------------------------------------------------

INT64 = st.integers(min_value=-(2**63), max_value=2**64 - 1)  # what msgpack can carry
SCALARS = st.one_of(
    st.floats(),  # includes NaN, +-inf, -0.0, subnormals
    INT64,
    st.booleans(),
    st.none(),
    st.text(max_size=6),
    st.sampled_from(["auto", "manual", "AUTO", ""]),
    st.binary(max_size=4),
)
VALUES = st.one_of(
    SCALARS,
    st.lists(SCALARS, max_size=4),
    st.dictionaries(st.text(max_size=3), SCALARS, max_size=2),
)
FIELDS = ("t", "u", "y", "seq", "r", "mode")


@st.composite
def sample_maps(draw, fields=FIELDS):
    """Maps shaped like samples or batches, and nearly so: each field missing, a scalar of any
    type, or an array (often of a shared length n, sometimes not), plus extra keys."""
    n = draw(st.integers(min_value=0, max_value=4))
    batch = draw(st.booleans())
    numbers = st.one_of(st.floats(), INT64, st.booleans())
    d = {}
    for name in fields:
        choice = draw(st.integers(min_value=0, max_value=9))
        if choice == 0:
            continue  # missing
        if name == "mode":
            good = st.sampled_from(["auto", "manual"])
        elif name == "seq":
            good = st.one_of(INT64, st.booleans())
        else:
            good = numbers
        if batch and choice <= 6:
            length = n if choice <= 5 else draw(st.integers(min_value=0, max_value=5))
            d[name] = draw(
                st.lists(
                    st.one_of(good, SCALARS) if choice == 5 else good,
                    min_size=length,
                    max_size=length,
                )
            )
        elif choice <= 7:
            d[name] = draw(good)
        else:
            d[name] = draw(VALUES)
    extra = draw(
        st.dictionaries(st.text(max_size=5).filter(lambda k: k not in FIELDS), SCALARS, max_size=2)
    )
    d.update(extra)
    return d


def _finite(v) -> bool:
    return not isinstance(v, float) or math.isfinite(v)


def schema_accepts(d: dict) -> bool:
    """The oracle: ``wire.Sample`` or ``wire.SampleBatch`` validates the map, and, for a batch,
    the rules of docs/protocol.md that the models do not state: equal-length arrays for ``t``,
    ``u``, ``y`` (and ``seq``, ``r``; ``mode`` when an array), no empty batch, and ``t``, ``u``,
    ``y`` finite (NaN and +-inf are refused; the single-sample model says so itself)."""
    try:
        wire.Sample.model_validate(d)
        return True
    except ValidationError:
        pass
    try:
        wire.SampleBatch.model_validate(d)
    except ValidationError:
        return False
    n = len(d["t"])
    if n == 0 or len(d["u"]) != n or len(d["y"]) != n:
        return False
    for name in ("seq", "r", "mode"):
        v = d.get(name)
        if isinstance(v, list) and len(v) != n:
            return False
    return all(_finite(v) for name in ("t", "u", "y") for v in d[name])


def decoder_accepts(d: dict) -> bool:
    try:
        wire.decode_samples(wire.encode(d))
    except wire.WireError:
        return False
    return True  # anything else propagates and fails the test


@settings(max_examples=400, deadline=None)
@given(sample_maps(fields=("t", "u", "y", "seq", "mode")))
def test_the_decoder_accepts_exactly_what_the_schema_accepts_without_r(d):
    assert decoder_accepts(d) == schema_accepts(d), d


@settings(max_examples=200, deadline=None)
@given(sample_maps())
@example({"t": 1.0, "u": 0.5, "y": 0.4, "r": "x"})
@example({"t": [1.0, 2.0], "u": [0.5, 0.5], "y": [0.4, 0.4], "r": [1.0]})
def test_the_decoder_accepts_exactly_what_the_schema_accepts(d):
    assert decoder_accepts(d) == schema_accepts(d), d


@settings(max_examples=200, deadline=None)
@given(sample_maps())
@example({"t": [0.0], "u": [0.0], "y": [0.0], "r": [0.0]})  # a batch: r comes as an array
def test_the_decoded_set_point_is_the_messages_own(d):
    try:
        block = wire.decode_samples(wire.encode(d))
    except wire.WireError:
        return
    r = d.get("r")
    if r is None:
        assert block.r is None
    else:
        expected = r if isinstance(r, list) else [r]
        assert list(block.r) == [float(v) for v in expected]
        # a batch's set point is a float array, a single sample's a list of one float
        assert len(block.r) == len(block.t) and all(isinstance(v, float) for v in list(block.r))


MSGPACK_OBJECTS = st.recursive(
    st.one_of(SCALARS, st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=4))),
    lambda children: st.one_of(
        st.lists(children, max_size=4),
        st.dictionaries(
            st.one_of(st.text(max_size=3), INT64, st.sampled_from(FIELDS)), children, max_size=5
        ),
    ),
    max_leaves=12,
)


@settings(max_examples=300, deadline=None)
@given(
    st.one_of(
        st.binary(max_size=64),
        MSGPACK_OBJECTS.map(lambda o: msgpack.packb(o, use_bin_type=True)),
        # valid sample messages cut short or with a byte changed
        st.tuples(sample_maps(), st.integers(0, 200), st.integers(0, 255)).map(
            lambda x: bytearray(wire.encode(x[0]))[: x[1]] + bytes([x[2]])
        ),
    )
)
def test_the_decoder_raises_only_wire_errors_on_any_bytes(payload):
    try:
        block = wire.decode_samples(bytes(payload))
    except wire.WireError as exc:
        assert exc.reason in {
            "undecodable",
            "wrong_type",
            "missing_field",
            "non_finite",
            "unequal_length",
            "empty_batch",
        }
    else:
        assert len(block.t) == len(block.u) == len(block.y) >= 1
        assert all(type(v) is float and math.isfinite(v) for v in block.t + block.u + block.y)


# -- reordering and duplicates -------------------------------------------------------------------------

TRAIN, WINDOW, FAULT_AT, AFTER = 1000, 200, 400, 1000


def _spec(reorder: int) -> LoopSpec:
    return LoopSpec.model_validate(
        {
            "id": "prop/m1",
            "samples": "plant/prop/m1/samples",
            "model": {"a": [-0.8930], "b": [0.1067], "nk": 1},
            "undermodelling": {"lags": 20},
            "training": {"samples": TRAIN},
            "test": {"window": WINDOW, "level": 0.001},
            "quality": {"reorder": reorder},
        }
    )


@functools.cache
def _trained(reorder: int):
    """A commissioned runner's state and the rest of its trace (poles fault FAULT_AT samples after
    the training), trained on one sample per message, so that the message completing the
    training set carries no extra sample (that case is test_samples_beyond_the_training_set_are_tested)."""
    spec = _spec(reorder)
    loop = plants.dc_motor(seed=21)
    loop.schedule(plants.Fault("poles", at=TRAIN + reorder + FAULT_AT))
    trace = loop.run(TRAIN + reorder + AFTER)
    runner = LoopRunner(spec, "prop")
    k = 0
    while runner.state == "training":
        runner.feed(
            SampleBlock(
                [float(trace.t[k])], [float(trace.u[k])], [float(trace.y[k])], [k], None, False
            )
        )
        k += 1
    out = runner.commission(runner.train())
    assert runner.state == "monitoring" and not out.alarms and not runner.counters["rejected"]
    rows = [
        (float(trace.t[i]), float(trace.u[i]), float(trace.y[i]), i) for i in range(k, len(trace))
    ]
    return runner.to_state(), rows


def _run(reorder: int, rows, sizes):
    """Feed ``rows`` to a fresh copy of the trained runner in messages of the given sizes, then
    say the publisher is gone (which releases what the reorder buffer still holds). Returns the
    alarm events and the runner."""
    state, _ = _trained(reorder)
    runner = LoopRunner(
        _spec(reorder), "prop", copy.deepcopy(state)
    )  # the runner keeps nested dicts
    alarms, i, s = [], 0, 0
    while i < len(rows):
        n = sizes[s % len(sizes)]
        s += 1
        part = rows[i : i + n]
        i += n
        out = runner.feed(
            SampleBlock(
                [r[0] for r in part],
                [r[1] for r in part],
                [r[2] for r in part],
                [r[3] for r in part],
                None,
                n > 1,
            )
        )
        alarms += out.alarms
    alarms += runner.publisher_gone().alarms
    return alarms, runner


def _displace(rows, reorder: int, rnd: random.Random):
    """A permutation in which every sample moves at most ``reorder`` places: sort by index plus a
    random offset in [0, reorder]."""
    keys = [i + rnd.uniform(0, reorder) for i in range(len(rows))]
    return [rows[i] for i in sorted(range(len(rows)), key=keys.__getitem__)]


@functools.cache
def _clean(reorder: int):
    _, rows = _trained(reorder)
    alarms, runner = _run(reorder, rows, [1])
    return alarms, runner.counters


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    reorder=st.sampled_from([0, 1, 3, 8]),
    seed=st.integers(0, 2**32 - 1),
    sizes=st.lists(st.integers(1, 40), min_size=1, max_size=8),
    duplicates=st.integers(0, 30),
)
def test_bounded_reordering_and_duplicates_give_the_alarms_of_the_clean_stream(
    reorder, seed, sizes, duplicates
):
    """Each sample moved at most R = quality.reorder places, plus re-sent copies of random samples
    (each after its original), in messages of random sizes, give the alarm events of the clean
    stream fed one sample per message: the same kinds, tests, times and ids, statistics to
    rounding. Every copy is refused, as ``duplicate_t`` (its original is still in the reorder
    buffer or was the last released) or ``late``/``t_backwards`` (its original was released
    before), nothing else is refused, no sample is lost, and every original is tested."""
    rnd = random.Random(seed)
    _, rows = _trained(reorder)
    stream = _displace(rows, reorder, rnd)
    for _ in range(duplicates):
        j = rnd.randrange(len(stream))
        stream.insert(rnd.randint(j + 1, len(stream)), stream[j])
    expected, clean_counters = _clean(reorder)
    alarms, runner = _run(reorder, stream, sizes)
    assert expected, "the fault raises an alarm in the clean stream"
    assert [(a["event_id"], a["kind"], a["test"], a["t"]) for a in alarms] == [
        (a["event_id"], a["kind"], a["test"], a["t"]) for a in expected
    ]
    for got, want in zip(alarms, expected):
        assert got["statistic"] == pytest.approx(want["statistic"], rel=1e-9)
    rejected = runner.counters["rejected"]
    assert sum(rejected.values()) == duplicates
    assert set(rejected) <= {"duplicate_t", "late", "t_backwards"}
    assert (
        runner.counters["lost"] == 0
        and runner.counters["tested"] == clean_counters["tested"] == len(rows) + reorder
    )
    assert (
        runner.counters["samples"] == TRAIN + reorder + len(rows) + duplicates
    )  # the training's count too


@pytest.mark.parametrize("reorder,batch", [(0, 70), (5, 100)])
def test_samples_beyond_the_training_set_are_tested(reorder, batch):
    """The message that completes the training set may carry more samples (a batch not aligned
    with training.samples, or, with reorder R, the R samples the buffer held back): they must be
    tested once the fit is in ("commissioning loses none"), not refused. (At commit 610ce6a
    they went through the gate a second time at commissioning and were refused as
    t_backwards/duplicate_t/late.)"""
    spec = _spec(reorder)
    loop = plants.dc_motor(seed=22)
    trace = loop.run(TRAIN + 1000)
    runner = LoopRunner(spec, "prop")
    for k in range(0, len(trace), batch):
        e = min(k + batch, len(trace))
        out = runner.feed(
            SampleBlock(
                trace.t[k:e].tolist(),
                trace.u[k:e].tolist(),
                trace.y[k:e].tolist(),
                list(range(k, e)),
                None,
                True,
            )
        )
        if out.fit:
            runner.commission(runner.train())
    runner.publisher_gone()  # release what a reorder buffer holds
    assert runner.counters["rejected"] == {}
    assert runner.counters["tested"] == len(trace) - TRAIN
    assert not any(runner.alarms.active.values()) and runner.alarms.events == 0, (
        "no fault, no alarm"
    )


def test_the_reorder_fixture_is_sound():
    """The clean streams raise the fault's alarm after the fault and nothing before."""
    for reorder in (0, 1, 3, 8):
        alarms, counters = _clean(reorder)
        _, rows = _trained(reorder)
        fault_t = rows[0][0] + FAULT_AT
        assert [(a["kind"], a["test"]) for a in alarms] == [("raised", "variance")]
        assert fault_t <= alarms[0]["t"] < fault_t + WINDOW
        # the R samples that the reorder buffer held at the end of the training are tested too
        assert counters["rejected"] == {} and counters["tested"] == len(rows) + reorder
        assert np.all(np.diff([r[0] for r in rows]) > 0)
