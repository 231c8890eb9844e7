"""The online assessments in the daemon, over real Zenoh sessions on loopback: the verdict
change is an event on the loop's events key, the status map carries them, and the ranking uses
them."""

from __future__ import annotations

import numpy as np
import pytest
import zenoh

from loopwatch import wire
from loopwatch.assess import assess
from loopwatch.daemon.queryables import rank
from loopwatch.sim.assess_cases import simulate_case
from loopwatch.testing import query, wait_for, wait_routed

ENTRY = """
  - id: {id}
    samples: plant/{id}/samples
    model: {{na: 1, nb: 1, nk: 2}}
    undermodelling: {{lags: 10}}
    training: {{samples: 500}}
    test: {{window: 200}}
    assess: {{enabled: {enabled}, horizon: 1200, every: 300}}
"""


def _publish(
    session: zenoh.Session, loop: str, case, batch: int = 100, *, setpoint: bool = False
) -> None:
    """The case's samples at t = 0, 1, ...: batches of ``batch`` (1: single samples), with the
    set point ``r`` when ``setpoint``."""
    pub = session.declare_publisher(
        f"plant/{loop}/samples", congestion_control=zenoh.CongestionControl.BLOCK
    )
    try:
        wait_for(lambda: pub.matching_status.matching, what=f"the daemon's subscriber of {loop}")
        for k in range(0, len(case.u), batch):
            s = slice(k, k + batch)
            msg = {
                "t": [float(v) for v in range(k, min(k + batch, len(case.u)))],
                "u": case.u[s].tolist(),
                "y": case.y[s].tolist(),
            }
            if setpoint:
                msg["r"] = case.r[s].tolist()
            if batch == 1:
                msg = {name: v[0] for name, v in msg.items()}
            pub.put(wire.encode(msg))
    finally:
        pub.undeclare()


def _status(session: zenoh.Session) -> dict[str, dict]:
    return {s["loop"]: s for s in query(session, wire.ALL_STATUS)}


@pytest.mark.zenoh
def test_an_oscillating_loop_is_announced_and_shown_in_its_status(
    make_daemon, port, client_session, collect
):
    d = make_daemon(
        "loops:\n"
        + ENTRY.format(id="a/osc", enabled="true")
        + ENTRY.format(id="a/off", enabled="false"),
        watch_interval=0.1,
    )
    c = client_session(port)
    events = collect(c, "loopwatch/loops/**/events")
    wait_routed(client_session(port), wire.events_key("a/osc"))
    wait_for(lambda: len(d.loops) == 2, what="both loops running")
    case = simulate_case("external_60", 0)
    _publish(c, "a/osc", case)
    _publish(c, "a/off", case)
    found = wait_for(
        lambda: events.messages(loop="a/osc", event="oscillating"),
        timeout=30.0,
        what="the oscillating event",
    )
    wire.LoopEvent.model_validate(found[0])
    assert found[0]["reason"].startswith("period ")
    wait_for(
        lambda: all(s["counters"]["samples"] == 3600 for s in _status(c).values()),
        what="every sample taken",
    )
    status = _status(c)
    for s in status.values():
        wire.LoopStatus.model_validate(s)
    a = status["a/osc"]["assessments"]
    assert a["oscillating"] is True and 54.0 <= a["period_s"] <= 66.0
    assert a["stiction"] is False and a["score"] >= 1.0
    assert status["a/off"]["assessments"] is None
    assert not events.messages(loop="a/off", event="oscillating")
    assert not events.messages(event="stiction_suspected")


def test_the_daemon_process_runs_blas_on_one_thread():
    # README, "Dependencies": OpenBLAS's workers, spinning after an assessment, took the other
    # core from the sample path; loopwatch serve limits numpy's and scipy's BLAS to one thread
    from threadpoolctl import threadpool_info

    from loopwatch.commands.serve import one_blas_thread

    limiter = one_blas_thread()
    try:
        blas = [i for i in threadpool_info() if i["user_api"] == "blas"]
        assert blas  # numpy's and scipy's (each wheel has its own OpenBLAS)
        assert all(i["num_threads"] == 1 for i in blas), blas
    finally:
        limiter.restore_original_limits()


def test_the_ranking_puts_an_alarm_first_then_the_assessments():
    def s(loop, severity, score=None):
        return {
            "loop": loop,
            "severity": severity,
            "assessments": None if score is None else {"score": score},
        }

    ranked = rank(
        [
            s("quiet", -0.5),
            s("sticky", -0.4, 1.667),
            s("alarm", 0.2, 0.0),
            s("new", None),
            s("edge", -0.1, 0.0),
            s("osc", -0.9, 1.0),
        ]
    )
    assert [r["loop"] for r in ranked] == ["alarm", "sticky", "osc", "edge", "quiet", "new"]
    assert [r["rank"] for r in ranked] == [1, 2, 3, 4, 5, 6]


def test_the_status_client_shows_the_findings_in_one_cell():
    from clients.status import assessed

    assert assessed(None) == "-"
    assert assessed({"oscillating": False, "stiction": False, "harris_index": None}) == "ok"
    assert (
        assessed(
            {
                "oscillating": True,
                "period_s": 59.7,
                "stiction": True,
                "stiction_index": 0.667,
                "harris_index": 0.05,
            }
        )
        == "osc:60s,stiction:0.67,harris:0.05"
    )


@pytest.mark.zenoh
@pytest.mark.slow
def test_the_online_variability_is_that_of_the_samples_set_point(make_daemon, port, client_session):
    # the set point's steps of healthy_steps, sent in the samples' optional r (in batches and in
    # single samples, which then go the general decode path), make the error r - y; a loop
    # sent the same samples without r has no variability
    loops = {"a/batch": (100, True), "a/single": (1, True), "a/none": (100, False)}
    make_daemon("loops:\n" + "".join(ENTRY.format(id=loop, enabled="true") for loop in loops))
    c = client_session(port)
    case = simulate_case("healthy_steps", 0)
    for loop, (batch, setpoint) in loops.items():
        _publish(c, loop, case, batch, setpoint=setpoint)
    wait_for(
        lambda: (
            all(
                s["counters"]["samples"] == 3600 and s["assessments"] is not None
                for s in _status(c).values()
            )
            and len(_status(c)) == 3
        ),
        timeout=60.0,
        what="every sample taken and assessed",
    )
    status = _status(c)
    assert status["a/none"]["assessments"]["variability"] is None
    assert status["a/none"]["assessments"]["setpoint_changes"] is None
    for loop in ("a/batch", "a/single"):
        a = status[loop]["assessments"]
        # the horizon (1,200 samples, as float32 in the ring) ending at the refresh's last t
        end = int(a["t"]) + 1
        h = slice(end - 1200, end)
        u, y, r = (x[h].astype(np.float32).astype(float) for x in (case.u, case.y, case.r))
        offline = assess(u, y, r, sample_time=1.0, dead_time=2)
        assert offline["setpoint_changes"] > 0, "the horizon should hold a set-point step"
        assert a["variability"] == pytest.approx(offline["variability"], rel=1e-9), loop
        assert a["setpoint_changes"] == offline["setpoint_changes"]
        assert a["harris_index"] == pytest.approx(offline["harris_index"], rel=1e-9)
