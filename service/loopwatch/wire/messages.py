"""The message schemas: every message is a msgpack map described by one of these models
(``docs/protocol.md`` describes the same, and ``tests/test_protocol.py`` checks that it does).

The pydantic models validate what comes in; the TypedDicts at the end type the plain dicts that
the runner builds and the daemon packs (their keys are the models' fields: a test checks it)."""

from __future__ import annotations

from typing import Any, Literal, TypedDict

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field


class _Message(BaseModel):
    model_config = ConfigDict(extra="allow")


class Sample(_Message):
    """One sample of one loop, on the loop's ``samples:`` key."""

    model_config = ConfigDict(extra="allow", strict=True)
    t: float = Field(allow_inf_nan=False, description="sample time, seconds")
    u: float = Field(allow_inf_nan=False, description="controller output (valve demand)")
    y: float = Field(allow_inf_nan=False, description="measured process value")
    seq: int | None = Field(None, description="publisher's sequence number")
    r: float | None = Field(None, allow_inf_nan=False, description="setpoint")
    mode: Literal["auto", "manual"] | None = None
    quality: Literal["good", "uncertain", "bad"] | None = Field(
        None,
        description="the source's quality (OPC UA status): bad is not tested, uncertain is counted",
    )


class SampleBatch(_Message):
    """Several samples of one loop: the map of :class:`Sample` with equal-length arrays."""

    model_config = ConfigDict(extra="allow", strict=True)
    t: list[float]
    u: list[float]
    y: list[float]
    seq: list[int] | None = None
    r: list[float] | None = None
    mode: list[Literal["auto", "manual"]] | Literal["auto", "manual"] | None = None
    quality: (
        list[Literal["good", "uncertain", "bad"]] | Literal["good", "uncertain", "bad"] | None
    ) = None


class Stats(_Message):
    """``loopwatch/loops/<loop>/stats``: one per input message.

    For a batch input, ``t``, ``residual``, ``variance``, ``statistic``, ``mean_statistic``,
    ``alarm`` and ``mean_alarm`` are arrays with one entry per sample; the bands are the loop's
    and stay scalars. Numbers that do not exist yet (no model while training, a window not yet
    full) are nil.
    """

    loop: str
    daemon: str
    state: str
    t: float | list[float]
    residual: float | None | list[float | None]
    variance: float | None | list[float | None]
    statistic: float | None | list[float | None]
    lower: float | None
    upper: float | None
    alarm: bool | list[bool]
    mean_statistic: float | None | list[float | None]
    mean_lower: float | None
    mean_upper: float | None
    mean_alarm: bool | list[bool]


class Alarm(_Message):
    """``loopwatch/loops/<loop>/alarms``: sent only on transitions."""

    loop: str
    event_id: str = Field(description="stable and unique: '<loop>#<n>' with n counting per loop")
    kind: Literal["raised", "cleared"]
    test: Literal["variance", "mean", "mean_up", "mean_down", "variance_up", "variance_down"] = (
        Field(description="the window method's variance or mean test, or one of the cusum's four")
    )
    t: float
    statistic: float | None
    lower: float | None
    upper: float | None
    daemon: str


class LoopEvent(_Message):
    """``loopwatch/loops/<loop>/events``: registry outcomes and state changes."""

    loop: str
    daemon: str
    event: (
        str  # registered, replaced, unchanged, rejected, unregistered, trained, training_extended,
    )
    #             training_failed, retraining,
    #             oscillating, oscillation_ended, stiction_suspected, stiction_cleared (assessments)
    reason: str | None = None


class Health(_Message):
    """``loopwatch/loops/<loop>/health``: refused input and data-quality changes.

    At most one message a second for each (event, reason) of a loop; ``suppressed`` counts the
    messages of that kind left out since the last one sent.
    """

    loop: str
    daemon: str
    event: str  # rejected, gap, frozen, frozen_end, manual, manual_end, saturated, saturated_end,
    #             stale, stale_end, sample_loss, seq_reset
    reason: str | None = Field(None, description="for 'rejected': why, as counted in the status")
    t: float | None = Field(None, description="sample time concerned, when there is one")
    detail: str
    suppressed: int = 0


class LoopStatus(_Message):
    """The reply of ``loopwatch/status/<loop>``."""

    loop: str
    daemon: str
    state: str
    rank: int = 0
    severity: float | None = None
    statistic: float | None = None
    t: float | None = None
    params: dict[str, Any] = {}
    alarms: dict[str, bool] = {}
    alarm_detail: dict[str, dict[str, Any]] = {}
    quality: dict[str, Any] = {}
    counters: dict[str, Any] = {}
    reason: str | None = None
    assessments: dict[str, Any] | None = Field(
        None,
        description="the latest loop assessments "
        "(docs/assessments.md); null until the first refresh",
    )


class StateMeta(_Message):
    """The attachment of a ``loopwatch/state/<loop>`` message, whose payload is the loop's whole
    state (msgpack; the daemon's own format, versioned). Readers order copies by
    ``(generation, seq)`` and need not decode the payload to do so."""

    loop: str
    daemon: str = Field(description="the daemon that published this copy")
    generation: int = Field(description="one more than the copy its holder started from")
    seq: int = Field(description="counts this holder's copies within the generation")
    held: bool = Field(
        description="true while the daemon processes the loop; false once it released it"
    )
    done_until: float | None = Field(
        None,
        description="the time of the latest sample the state has taken (null: none yet); a "
        "standby daemon drops the samples it kept up to it",
    )


# -- what the runner builds: the same messages as plain dicts, before msgpack -----------------

_Floats = npt.NDArray[np.float64]  # a batch's numbers, one per sample (NaN packs as nil)
_Flags = npt.NDArray[np.bool_]


class Head(TypedDict):
    """The keys that every message of a loop starts with."""

    loop: str
    daemon: str


class StatsMessage(Head):
    """:class:`Stats` as the runner returns it: numbers, or numpy arrays for a batch."""

    state: str
    t: float | _Floats
    residual: float | _Floats | None
    variance: float | _Floats | None
    statistic: float | _Floats | None
    lower: float | None
    upper: float | None
    alarm: bool | _Flags
    mean_statistic: float | _Floats | None
    mean_lower: float | None
    mean_upper: float | None
    mean_alarm: bool | _Flags


class AlarmTransition(TypedDict):
    """An alarm transition as the tracker makes it: :class:`Alarm` before its ``daemon``."""

    loop: str
    event_id: str
    kind: str  # raised, cleared
    test: (
        str  # variance, mean; with test.method cusum mean_up, mean_down, variance_up, variance_down
    )
    t: float | None
    statistic: float | None
    lower: float | None
    upper: float | None


class AlarmMessage(AlarmTransition):
    """:class:`Alarm`: a transition annunciated, with the daemon that saw it."""

    daemon: str


class LoopEventMessage(Head):
    """:class:`LoopEvent`."""

    event: str
    reason: str | None


class _HealthEvent(Head):
    event: str
    reason: str | None
    t: float | None
    detail: str


class HealthMessage(_HealthEvent, total=False):
    """:class:`Health`: ``suppressed`` is added by the daemon's rate limit."""

    suppressed: int


class _LoopStatusFields(Head):
    state: str
    severity: float | None
    statistic: float | None
    t: float | None
    params: dict[str, Any]
    alarms: dict[str, bool]
    alarm_detail: dict[str, dict[str, Any]]
    quality: dict[str, Any]
    counters: dict[str, Any]
    reason: str | None
    assessments: dict[str, Any] | None


class LoopStatusMessage(_LoopStatusFields, total=False):
    """:class:`LoopStatus`: ``rank`` is added by the daemon's status query."""

    rank: int


class BridgeStatus(_Message):
    """``loopwatch/bridges/<bridge>/status``: a bridge's own health, put at every change and
    periodically, and the reply to a query on the same key."""

    bridge: str
    endpoint: str = Field(description="the OPC UA server it reads")
    state: Literal["starting", "connecting", "connected", "reconnecting", "stopped"]
    loops: int
    connects: int = Field(description="successful connections, the first included")
    disconnects: int = Field(description="connections lost")
    connected_since: float | None = Field(description="epoch seconds, nil while not connected")
    last_error: str | None
    gaps: int = Field(description="stretches without data that a reconnection ended")
    last_gap: dict[str, float] | None = Field(description="{start, end, seconds} of the latest")
    published: int = Field(description="samples published")
    bad: int = Field(description="of them with quality bad")
    uncertain: int = Field(description="of them with quality uncertain")
    writes: int = Field(description="write-back values written")
    write_errors: int
    started: float
    t: float = Field(description="when this status was made, epoch seconds")
