"""The alarm list in ISA-18.2 terms and the alarm rate against the EEMUA 191 figures.

ISA-18.2 (ANSI/ISA-18.2-2016, and IEC 62682) names the states an operator sees: an alarm is
*unacknowledged* while active and not yet acknowledged, *acknowledged* while active after the
operator acknowledged it, and *shelved* while its annunciation is suppressed by the operator
for a time. The daemon keeps these per loop and test (``alarm_detail`` of the status map).

EEMUA 191 (3rd edition, 2013, table 3) rates the long-term average alarm rate per operator:
at most 1 alarm per 10 minutes is *very likely to be acceptable*, up to 2 per 10 minutes is
*likely to be manageable*; more is *likely to be over-demanding*. ISA-18.2 calls more than 10
alarms in 10 minutes an *alarm flood*.

>>> isa_state({"active": True, "acknowledged": False, "shelved_until": None}, now=0.0)
'unacknowledged'
>>> isa_state({"active": True, "acknowledged": True, "shelved_until": None}, now=0.0)
'acknowledged'
>>> isa_state({"active": True, "acknowledged": False, "shelved_until": 60.0}, now=0.0)
'shelved'
>>> isa_state({"active": False, "acknowledged": False, "shelved_until": None}, now=0.0) is None
True
>>> eemua_rating(0.5), eemua_rating(2), eemua_rating(5), eemua_rating(11)
('acceptable', 'manageable', 'over-demanding', 'flood')
>>> rate_per_10_minutes([0.0, 30.0, 590.0, 700.0], now=1200.0, buckets=2)
[3, 1]
"""

from __future__ import annotations

#: alarms per 10 minutes, the upper bound of each EEMUA 191 rating (and ISA-18.2's flood)
EEMUA_ACCEPTABLE = 1.0
EEMUA_MANAGEABLE = 2.0
ISA_FLOOD = 10.0
#: the ISA-18.2 states an alarm of the list can be in, in the order the list shows them
STATES = ("unacknowledged", "acknowledged", "shelved")
WINDOW_S = 600.0


def isa_state(detail: dict, now: float) -> str | None:
    """The ISA-18.2 state of one test's alarm, from the status map's ``alarm_detail[test]``;
    None for an alarm that is neither active nor shelved (normal: not on the list)."""
    until = detail.get("shelved_until")
    if until is not None and until > now:
        return "shelved"
    if not detail.get("active"):
        return None
    return "acknowledged" if detail.get("acknowledged") else "unacknowledged"


def eemua_rating(per_10_minutes: float) -> str:
    """The EEMUA 191 rating of an alarm rate (alarms per 10 minutes); ``flood`` above ISA-18.2's
    10 in 10 minutes."""
    if per_10_minutes <= EEMUA_ACCEPTABLE:
        return "acceptable"
    if per_10_minutes <= EEMUA_MANAGEABLE:
        return "manageable"
    if per_10_minutes <= ISA_FLOOD:
        return "over-demanding"
    return "flood"


def rate_per_10_minutes(times: list[float], now: float, buckets: int = 6) -> list[int]:
    """Counts of the alarms raised at ``times`` (wall-clock seconds) in each of the last
    ``buckets`` 10-minute intervals before ``now``, oldest first."""
    counts = [0] * buckets
    start = now - buckets * WINDOW_S
    for t in times:
        if start <= t < now:
            counts[min(int((t - start) // WINDOW_S), buckets - 1)] += 1
    return counts
