"""docs/protocol.md and loopwatch.wire stay in step: the fields each section of the page lists
are the fields of the schema it documents, and what the daemon sends validates against them."""

from __future__ import annotations

import math
import re
from pathlib import Path

import msgpack
import numpy as np
import pytest

from loopwatch import wire

DOC = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()


def section(title: str) -> str:
    start = DOC.index(title)
    end = DOC.find("\n#", start + len(title))
    return DOC[start : end if end != -1 else None]


def documented_fields(title: str) -> set[str]:
    """The backticked names in the first column of the section's first table."""
    names, in_table = set(), False
    for line in section(title).splitlines():
        if line.startswith("|"):
            in_table = True
            if line.startswith("| `"):
                names.update(re.findall(r"`([a-z_]+)`", line.split("|")[1]))
        elif in_table:
            break
    return names


@pytest.mark.parametrize(
    "title, model",
    [
        ("## Samples in", wire.Sample),
        ("## Statistics out", wire.Stats),
        ("## Alarms out", wire.Alarm),
        ("### Health", wire.Health),
        ("## Registry", wire.LoopEvent),
        ("## Status", wire.LoopStatus),
        ("### Replicated state", wire.StateMeta),
        ("## Bridges", wire.BridgeStatus),
    ],
)
def test_each_documented_message_lists_the_fields_of_its_schema(title, model):
    doc = documented_fields(title)
    fields = set(model.model_fields)
    assert doc == fields, (
        f"{title}: only in the doc {sorted(doc - fields)}, only in wire.py {sorted(fields - doc)}"
    )


def test_the_key_expressions_of_the_page_are_those_of_wire():
    keys = {
        "loopwatch/loops/<loop>/stats": wire.stats_key,
        "loopwatch/loops/<loop>/alarms": wire.alarms_key,
        "loopwatch/loops/<loop>/events": wire.events_key,
        "loopwatch/loops/<loop>/health": wire.health_key,
        "loopwatch/registry/<loop>": wire.registry_key,
        "loopwatch/status/<loop>": wire.status_key,
        "loopwatch/daemons/<daemon>": wire.daemon_key,
        "loopwatch/state/<loop>": wire.state_key,
        "loopwatch/bridges/<bridge>/status": wire.bridge_status_key,
    }
    for documented, make in keys.items():
        assert f"`{documented}`" in DOC
        name = next(n for n in ("<loop>", "<daemon>", "<bridge>") if n in documented)
        assert make(name) == documented
    assert wire.command_key("<loop>", "<command>") == "loopwatch/command/<loop>/<command>"
    assert "`loopwatch/command/<loop>/<command>`" in DOC
    assert f"`{wire.cache_key('<samples key>')}`" in DOC


def test_the_fast_stats_encoder_sends_what_the_page_documents():
    enc = wire.StatsEncoder("a/b", "d", 1.0, 2.0, -3.0, 3.0)
    stats = msgpack.unpackb(enc.single("monitoring", 1.0, 0.1, 0.2, 1.5, False, 0.5, False))
    assert set(stats) == documented_fields("## Statistics out")
    wire.Stats.model_validate(stats)


@pytest.mark.parametrize("n", [1, 15, 16, 1000, 70_000])
def test_numpy_batches_go_on_the_wire_as_their_lists_would(n):
    # the batch codec packs and reads float arrays with numpy: the bytes must be msgpack's own
    rng = np.random.default_rng(n)
    stat = rng.normal(size=n)
    stat[::7] = np.nan  # not decided: nil
    message = {
        "loop": "a/b",
        "t": np.arange(n) * 0.01,
        "statistic": stat,
        "alarm": stat > 0.5,
        "residual": rng.normal(size=n),
        "lower": 1.0,
    }
    as_lists = {
        k: ([None if x != x else x for x in v.tolist()] if type(v) is np.ndarray else v)
        for k, v in message.items()
    }
    assert wire.encode(message) == msgpack.packb(as_lists)
    payload = msgpack.packb(
        {
            "t": message["t"].tolist(),
            "u": message["residual"].tolist(),
            "y": (message["residual"] * 2).tolist(),
        }
    )
    block = wire.decode_samples(payload)
    assert type(block.t) is np.ndarray and block.batch
    assert (
        block.t.tolist() == message["t"].tolist()
        and block.y.tolist() == (message["residual"] * 2).tolist()
    )


@pytest.mark.parametrize(
    "payload, reason",
    [
        ({"t": [1, 2], "u": [0.5, 0.5], "y": [1.0, 2.0]}, None),  # integers: the general way
        ({"t": [1.0, 2.0], "u": [0.5], "y": [1.0, 2.0]}, "unequal_length"),
        ({"t": [1.0, 2.0], "u": [0.5, math.nan], "y": [1.0, 2.0]}, "non_finite"),
        ({"t": [1.0, 2.0], "u": [0.5, 0.5], "y": [1.0, "x"]}, "wrong_type"),
        ({"t": [1.0, 2.0], "u": [0.5, 0.5]}, "missing_field"),
        ({"t": [1.0, 2.0], "u": [0.5, 0.5], "y": [1.0, 2.0], "seq": [1, 2]}, None),
    ],
)
def test_batches_off_the_fast_path_are_decoded_or_refused_as_before(payload, reason):
    data = msgpack.packb(payload)
    if reason is None:
        block = wire.decode_samples(data)
        assert block.t.tolist() == [1.0, 2.0] and block.t.dtype == float
    else:
        with pytest.raises(wire.WireError) as err:
            wire.decode_samples(data)
        assert err.value.reason == reason
    for cut in (1, len(data) // 2, len(data) - 1):  # truncated: never a crash, always a WireError
        with pytest.raises(wire.WireError):
            wire.decode_samples(data[:cut])


def test_the_daemons_single_sample_layout_is_what_msgpack_writes():
    # the daemon reads {"t", "u", "y"} with one struct call: if msgpack ever wrote these bytes
    # differently, every sample would take the slow way (correct, but at half the rate)
    payload = msgpack.packb({"t": 12.5, "u": -0.25, "y": 1e-3})
    h1, t, h2, u, h3, y = wire.SINGLE.unpack(payload)
    assert (h1, h2, h3) == wire.SINGLE_HEADS and (t, u, y) == (12.5, -0.25, 1e-3)
    assert wire.read_single(payload) == (12.5, -0.25, 1e-3)


def test_the_set_point_is_read_in_both_forms_off_the_single_sample_layout():
    one = {"t": 1.0, "u": 0.5, "y": 0.4, "r": 0.45}
    payload = wire.encode(one)
    assert len(payload) != wire.SINGLE.size and wire.read_single(payload) is None
    assert wire.decode_samples(payload).r == [0.45]
    assert wire.decode_samples(wire.encode({"t": 1.0, "u": 0.5, "y": 0.4})).r is None
    batch = wire.decode_samples(
        wire.encode({"t": [1.0, 2.0], "u": [0.5, 0.5], "y": [0.4, 0.4], "r": [0.45, 1]})
    )
    assert type(batch.r) is np.ndarray and batch.r.tolist() == [0.45, 1.0]
    assert batch.after(1.0).r.tolist() == [1.0]  # the replay's cut keeps r with its samples
    for bad, reason in (
        ({"t": 1.0, "u": 0.5, "y": 0.4, "r": math.inf}, "non_finite"),
        ({"t": 1.0, "u": 0.5, "y": 0.4, "r": "0.45"}, "wrong_type"),
        ({"t": [1.0, 2.0], "u": [0.5, 0.5], "y": [0.4, 0.4], "r": [0.45]}, "unequal_length"),
        ({"t": [1.0, 2.0], "u": [0.5, 0.5], "y": [0.4, 0.4], "r": 0.45}, "wrong_type"),
    ):
        with pytest.raises(wire.WireError) as exc:
            wire.decode_samples(wire.encode(bad))
        assert exc.value.reason == reason, bad
    wire.Sample.model_validate(one)


def test_quality_is_read_in_both_forms_and_refused_when_unknown():
    one = wire.decode_samples(wire.encode({"t": 1.0, "u": 0.5, "y": 0.4, "quality": "bad"}))
    assert one.quality == ["bad"]
    assert (
        wire.decode_samples(wire.encode({"t": 1.0, "u": 0.5, "y": 0.4, "quality": "good"})).quality
        is None
    )
    batch = wire.decode_samples(
        wire.encode(
            {"t": [1.0, 2.0], "u": [0.5, 0.5], "y": [0.4, 0.4], "quality": ["good", "uncertain"]}
        )
    )
    assert batch.quality == ["good", "uncertain"]
    assert wire.decode_samples(
        wire.encode({"t": [1.0, 2.0], "u": [0.5, 0.5], "y": [0.4, 0.4], "quality": "bad"})
    ).quality == ["bad", "bad"]
    for bad, reason in (
        ({"t": 1.0, "u": 0.5, "y": 0.4, "quality": "Bad"}, "wrong_type"),
        (
            {"t": [1.0, 2.0], "u": [0.5, 0.5], "y": [0.4, 0.4], "quality": ["good"]},
            "unequal_length",
        ),
    ):
        with pytest.raises(wire.WireError) as exc:
            wire.decode_samples(wire.encode(bad))
        assert exc.value.reason == reason
    wire.Sample.model_validate({"t": 1.0, "u": 0.5, "y": 0.4, "quality": "uncertain"})


def test_bad_samples_are_not_tested_and_uncertain_ones_are_tested_and_counted():
    # what the page's quality-gate table says of `quality`, through the gate itself
    from loopwatch.monitor.quality import QualityGate
    from loopwatch.spec import QualitySpec

    gate = QualityGate(QualitySpec(gap=5.0, frozen=0), warmup=2)
    n = 10
    quality = [
        "good",
        "bad",
        "bad",
        "good",
        "good",
        "good",
        "uncertain",
        "uncertain",
        "good",
        "good",
    ]
    a = gate.admit(
        [float(k) for k in range(n)], [0.5] * n, [0.1 * k for k in range(n)], quality=quality
    )
    assert a.tested == [True, False, False, False, False, True, True, True, True, True]
    assert a.untested == {"bad_quality": 2, "warmup": 2} and a.flagged == {"uncertain": 2}
    assert [e["event"] for e in a.events] == [
        "bad_quality",
        "bad_quality_end",
        "uncertain",
        "uncertain_end",
    ]
    assert a.resets == [5]


def test_the_alarm_tests_of_the_page_are_those_of_the_schema_and_the_runner():
    from typing import get_args

    from loopwatch.monitor.alarms import SEQUENTIAL_TESTS, TESTS

    row = next(x for x in section("## Alarms out").splitlines() if x.startswith("| `test`"))
    documented = set(re.findall(r"`([a-z_]+)`", row.split("|")[2]))
    schema = set(get_args(wire.Alarm.model_fields["test"].annotation))
    assert documented == schema == set(TESTS) | set(SEQUENTIAL_TESTS)


def test_the_cusum_stats_table_documents_what_a_cusum_runner_sends():
    from loopwatch.monitor.runner import LoopRunner
    from loopwatch.sim import plants
    from loopwatch.spec.registry import parse_entry

    text = section("## Statistics out")
    table = text[text.index("| field | with `test.method: cusum` |") :].split("\n\n")[0]
    names = {
        n for line in table.splitlines()[2:] for n in re.findall(r"`([a-z_]+)`", line.split("|")[1])
    }
    sent = set(wire.Stats.model_fields) - {"loop", "daemon", "state", "t"}
    assert names == sent
    spec = parse_entry(
        {
            "id": "p/c",
            "samples": "plant/p/c",
            "model": {"na": "auto", "nb": "auto", "nk": "auto"},
            "test": {"method": "cusum"},
            # 3,000 samples hold too few of this seed's variance_up excursions
            "training": {"samples": 5000},
        },
        "t",
    )
    tr = plants.dc_motor(seed=5).run(5100)
    r = LoopRunner(spec, "d")
    r.feed(wire.SampleBlock(tr.t[:5000], tr.u[:5000], tr.y[:5000], None, None, True))
    r.commission(r.train())
    one = r.feed(
        wire.SampleBlock([5000.0], [float(tr.u[5000])], [float(tr.y[5000])], None, None, False)
    )
    stats = msgpack.unpackb(wire.encode(one.stats))
    wire.Stats.model_validate(stats)
    assert stats["lower"] is None and stats["upper"] == 1.0 and 0.0 <= stats["statistic"] < 1.0
    batch = r.feed(wire.SampleBlock(tr.t[5001:], tr.u[5001:], tr.y[5001:], None, None, True))
    wire.Stats.model_validate(msgpack.unpackb(wire.encode(batch.stats)))
