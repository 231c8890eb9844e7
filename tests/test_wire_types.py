"""The TypedDicts that type the runner's messages have exactly the keys of the pydantic models
that validate them (and that tests/test_protocol.py checks against docs/protocol.md)."""

import pytest

from loopwatch.wire import messages

PAIRS = [
    (messages.StatsMessage, messages.Stats),
    (messages.AlarmMessage, messages.Alarm),
    (messages.LoopEventMessage, messages.LoopEvent),
    (messages.HealthMessage, messages.Health),
    (messages.LoopStatusMessage, messages.LoopStatus),
]


@pytest.mark.parametrize("typed, model", PAIRS, ids=[m.__name__ for _, m in PAIRS])
def test_typed_dict_keys_are_the_model_fields(typed, model):
    keys = typed.__required_keys__ | typed.__optional_keys__
    assert keys == set(model.model_fields)


@pytest.mark.parametrize("typed, model", PAIRS, ids=[m.__name__ for _, m in PAIRS])
def test_optional_keys_have_defaults_in_the_model(typed, model):
    # a key the runner may leave out must be one the schema does not require
    required = {name for name, f in model.model_fields.items() if f.is_required()}
    assert not typed.__optional_keys__ & required


def test_a_runner_message_validates_against_its_model():
    from loopwatch import LoopSpec
    from loopwatch.monitor.runner import LoopRunner
    from loopwatch.wire import SampleBlock

    spec = LoopSpec.model_validate(
        {"id": "a/b", "model": {"a": [-0.9], "b": [0.1], "nk": 1}, "training": {"samples": 100}}
    )
    out = LoopRunner(spec, "d1").feed(SampleBlock([1.0], [0.5], [0.4], None, None, False))
    assert out.stats is not None
    assert set(out.stats) == set(messages.StatsMessage.__required_keys__)
    messages.Stats.model_validate(out.stats)
