"""A loop whose orders are 'auto' (chosen at the fit) runs in a runner: before the fit the
quality gate's warm-up allows for the largest orders the search may choose (mypy found that
the runner added 'auto' to a number)."""

from loopwatch import LoopSpec
from loopwatch.monitor.runner import LoopRunner
from loopwatch.sim import plants
from loopwatch.spec.loop import MAX_DELAY
from loopwatch.wire import SampleBlock


def test_a_runner_with_auto_orders_commissions():
    spec = LoopSpec.model_validate(
        {
            "id": "a/auto",
            "samples": "a/auto/samples",
            "model": {"na": "auto", "nb": "auto", "nk": "auto"},
            "undermodelling": {"lags": 10},
            "training": {"samples": 3000},
            "test": {"window": 200, "level": 1e-3},
        }
    )
    runner = LoopRunner(spec, "d1")
    assert runner.gate.warmup == max(3, MAX_DELAY + 3 - 1, 10) + 1
    trace = plants.dc_motor(seed=3).run(3000)
    out = runner.feed(
        SampleBlock(
            [float(k) for k in range(3000)], trace.u.tolist(), trace.y.tolist(), None, None, True
        )
    )
    assert out.fit and runner.state == "fitting"
    runner.commission(runner.train())
    assert runner.state == "monitoring", runner.reason
    model = runner.detector.model
    assert model is not None
    assert runner.gate.warmup == max(model.lag, 10) + 1


def test_online_assessments_of_a_loop_with_an_auto_dead_time_take_none():
    # the model's nk is 'auto' until the fit: no dead time for the Harris index (it was 'auto')
    spec = LoopSpec.model_validate(
        {
            "id": "a/auto",
            "samples": "a/auto/samples",
            "model": {"na": 1, "nb": 1, "nk": "auto"},
            "training": {"samples": 3000},
            "assess": {"enabled": True},
        }
    )
    runner = LoopRunner(spec, "d1")
    assert runner.assessor is not None and runner.assessor.dead_time is None
    fixed = spec.model_copy(update={"model": spec.model.model_copy(update={"nk": 2})})
    assert LoopRunner(fixed, "d1").assessor.dead_time == 2
