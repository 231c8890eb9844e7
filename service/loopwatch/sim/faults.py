"""Faults injected into a simulated loop from a given sample on."""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass

FAULT_KINDS = ("poles", "gain", "bias", "drift", "noise", "stiction", "deadband")


@dataclass(frozen=True)
class Fault:
    """A change injected into a loop from sample ``at`` onwards.

    Parameters
    ----------
    kind : str
        One of :data:`FAULT_KINDS`:

        ``poles``
            Process denominator changes (the DC motor: ``1 - 1.70 q^-1 +
            0.75 q^-2``; other plants: the dominant pole(s) ``p -> p**(1/m)``,
            i.e. their time constant times ``m``).  The numerator is kept, so
            the DC gain changes too, as in the paper.
        ``gain``
            Process numerator times ``m``.
        ``bias``
            Constant sensor offset ``m`` added to y.
        ``drift``
            Sensor offset growing by ``m`` per sample (``m`` at sample ``at``).
        ``noise``
            Measurement noise std times ``m``.
        ``stiction``
            Sticky valve, :class:`StictionValve` with ``S = m``, ``J = jump``.
        ``deadband``
            Backlash of total width ``m``, :class:`Backlash`.
    at : int
        First sample the fault acts on.
    magnitude : float or None
        ``m`` above; ``None`` means the plant's default
        (:meth:`ClosedLoop.default_magnitude`).
    jump : float or None
        Slip jump ``J`` of a stiction fault (default ``S / 2``); must be
        ``None`` for other kinds.

    Repeated faults compose: gains and noise factors multiply, biases and
    drift rates add, actuator faults chain; a second ``poles`` fault replaces
    the first (both are computed from the nominal denominator).
    """

    kind: str
    at: int = 0
    magnitude: float | None = None
    jump: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {self.kind!r}; expected one of {FAULT_KINDS}")
        try:
            at = operator.index(self.at)
        except TypeError:
            raise ValueError(
                f"fault 'at' must be an integer sample index, got {self.at!r}"
            ) from None
        if at < 0:
            raise ValueError(f"fault 'at' must be >= 0, got {at}")
        object.__setattr__(self, "at", at)
        if self.magnitude is not None:
            m = float(self.magnitude)
            if not math.isfinite(m):
                raise ValueError(f"fault magnitude must be finite, got {self.magnitude!r}")
            if self.kind in ("poles", "noise") and m <= 0:
                raise ValueError(f"{self.kind} fault magnitude must be > 0, got {m}")
            if self.kind in ("stiction", "deadband") and m < 0:
                raise ValueError(f"{self.kind} fault magnitude must be >= 0, got {m}")
            object.__setattr__(self, "magnitude", m)
        if self.jump is not None:
            if self.kind != "stiction":
                raise ValueError(f"'jump' only applies to stiction faults, not {self.kind!r}")
            j = float(self.jump)
            if not (math.isfinite(j) and j >= 0):
                raise ValueError(f"stiction jump must be finite and >= 0, got {self.jump!r}")
            if self.magnitude is not None and j > self.magnitude:
                raise ValueError(f"stiction jump J={j} exceeds S={self.magnitude}")
            object.__setattr__(self, "jump", j)

    @classmethod
    def parse(cls, text: str, *, at: int = 0) -> Fault:
        """Parse ``kind[:magnitude[:jump]][@at]``, e.g. ``"gain:1.5@3000"``.

        ``jump`` is accepted for ``stiction`` only.  ``at`` in the text wins
        over the keyword.

        Raises
        ------
        ValueError
            Naming ``text``, on an unknown kind or a malformed number.

        Examples
        --------
        >>> Fault.parse("gain:1.5@3000")
        Fault(kind='gain', at=3000, magnitude=1.5, jump=None)
        >>> Fault.parse("poles").magnitude is None
        True
        """
        if not isinstance(text, str):
            raise ValueError(f"fault spec must be a string, got {text!r}")
        spec = text.strip()
        if "@" in spec:
            spec, _, at_text = spec.partition("@")
            try:
                at = int(at_text.strip())
            except ValueError:
                raise ValueError(
                    f"bad fault spec {text!r}: 'at' {at_text!r} is not an integer"
                ) from None
        parts = [p.strip() for p in spec.split(":")]
        kind = parts[0].lower()
        if kind not in FAULT_KINDS:
            raise ValueError(
                f"bad fault spec {text!r}: unknown kind {parts[0]!r}; expected one of {FAULT_KINDS}"
            )
        max_parts = 3 if kind == "stiction" else 2
        if len(parts) > max_parts:
            raise ValueError(f"bad fault spec {text!r}: too many ':' fields for {kind!r}")
        numbers: list[float | None] = []
        for p in parts[1:]:
            try:
                numbers.append(float(p))
            except ValueError:
                raise ValueError(f"bad fault spec {text!r}: {p!r} is not a number") from None
        numbers += [None] * (2 - len(numbers))
        try:
            return cls(kind, at, numbers[0], numbers[1])
        except ValueError as exc:
            raise ValueError(f"bad fault spec {text!r}: {exc}") from None
