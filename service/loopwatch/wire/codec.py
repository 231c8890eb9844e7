"""The msgpack codec: messages to bytes and back, with the daemon's hot paths hand-written.

The sample decoder is tested to accept exactly what :class:`~loopwatch.wire.messages.Sample` and
:class:`~loopwatch.wire.messages.SampleBatch` accept, and the stats encoder to give exactly the
bytes of :func:`encode`.
"""

from __future__ import annotations

import functools
import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import msgpack
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel


class WireError(ValueError):
    """A message that does not fit its schema; ``reason`` is a short code for counting."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass
class SampleBlock:
    """Decoded samples of one message: ``t``, ``u`` and ``y`` are float64 numpy arrays for a
    batch and lists of one float for a single sample; ``seq``, ``mode`` and ``quality`` are lists
    or None (``quality`` None: every sample is good); ``r``, the set point, is like ``t`` or
    None when the message has none."""

    t: list | np.ndarray
    u: list | np.ndarray
    y: list | np.ndarray
    seq: list | None
    mode: list | None
    batch: bool
    quality: list | None = None
    r: list | np.ndarray | None = None

    def after(self, t0: float | None) -> SampleBlock | None:
        """The samples later than ``t0`` (all when it is None), or None when there are none."""
        if t0 is None or self.t[0] > t0:
            return self
        return self._pick(np.flatnonzero(np.asarray(self.t) > t0))

    def before(self, t1: float | None) -> SampleBlock | None:
        """The samples earlier than ``t1`` (all when it is None), or None when there are none."""
        if t1 is None or self.t[-1] < t1:
            return self
        return self._pick(np.flatnonzero(np.asarray(self.t) < t1))

    def _pick(self, keep: np.ndarray) -> SampleBlock | None:
        if not len(keep):
            return None

        def pick(xs):
            return (
                None
                if xs is None
                else xs[keep]
                if type(xs) is np.ndarray
                else [xs[i] for i in keep]
            )

        return SampleBlock(
            pick(self.t),
            pick(self.u),
            pick(self.y),
            pick(self.seq),
            pick(self.mode),
            self.batch,
            pick(self.quality),
            pick(self.r),
        )


_packb = msgpack.Packer(use_bin_type=True).pack


def encode(message: dict | BaseModel) -> bytes:
    """msgpack bytes of a message (models are dumped first). Numpy arrays (the stats of a
    batch) go as msgpack arrays, with NaN as nil: the bytes that their lists would give."""
    if isinstance(message, BaseModel):
        message = message.model_dump()
    if any(type(v) is np.ndarray for v in message.values()):
        return _pack_map(message)
    return _packb(message)


def _pack_map(message: dict) -> bytes:
    n = len(message)
    parts = [bytes([0x80 | n]) if n < 16 else b"\xde" + n.to_bytes(2, "big")]
    for key, value in message.items():
        parts.append(_packb(key))
        parts.append(_pack_array(value) if type(value) is np.ndarray else _packb(value))
    return b"".join(parts)


# a float64 in msgpack: the tag 0xcb, then the big-endian double
_F64 = np.dtype([("tag", "u1"), ("v", ">f8")])


def _array_head(n: int) -> bytes:
    return (
        bytes([0x90 | n])
        if n < 16
        else b"\xdc" + n.to_bytes(2, "big")
        if n < 65536
        else b"\xdd" + n.to_bytes(4, "big")
    )


def _pack_array(a: np.ndarray) -> bytes:
    """The msgpack bytes of a 1-D array of booleans or floats, packed by numpy (element by
    element, msgpack would be a batch's largest cost)."""
    if a.dtype == bool:
        return _array_head(len(a)) + np.where(a, 0xC3, 0xC2).astype(np.uint8).tobytes()
    if not np.isfinite(a).all():  # NaN (not decided) goes as nil: elements of two sizes
        return _packb([finite_or_none(v) for v in a.tolist()])
    out = np.empty(len(a), _F64)
    out["tag"] = 0xCB
    out["v"] = a
    return _array_head(len(a)) + out.tobytes()


def _float_arrays(payload: bytes) -> dict | None:
    """The common batch read by numpy: a map of at most 15 short keys whose values are all
    arrays of float64 (which is what msgpack makes of Python floats). None for anything else,
    which then takes the general way (and gets its precise error there)."""
    if not payload or payload[0] & 0xF0 != 0x80:
        return None
    pos, end, out = 1, len(payload), {}
    try:
        for _ in range(payload[0] & 0x0F):
            k = payload[pos]
            if k & 0xE0 != 0xA0:  # a fixstr key
                return None
            key = payload[pos + 1 : pos + 1 + (k & 0x1F)].decode()
            pos += 1 + (k & 0x1F)
            h = payload[pos]
            if h & 0xF0 == 0x90:
                n, pos = h & 0x0F, pos + 1
            elif h == 0xDC:
                n, pos = int.from_bytes(payload[pos + 1 : pos + 3], "big"), pos + 3
            elif h == 0xDD:
                n, pos = int.from_bytes(payload[pos + 1 : pos + 5], "big"), pos + 5
            else:
                return None
            if n == 0 or pos + 9 * n > end:
                return None
            rec = np.frombuffer(payload, _F64, n, pos)
            if not (rec["tag"] == 0xCB).all():
                return None
            out[key] = rec["v"].astype(float)
            pos += 9 * n
    except (IndexError, UnicodeDecodeError):
        return None
    return out if pos == end else None


def decode(payload: bytes) -> dict:
    """A msgpack map, or :class:`WireError`."""
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several unrelated types for bad bytes
        raise WireError("undecodable", f"not msgpack ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict):
        raise WireError("wrong_type", f"expected a map, got {type(obj).__name__}")
    return obj


_NUMBER = (float, int)


def _number(v, name: str) -> float:
    # bool is an int in Python, but a boolean on the wire is not a number
    if type(v) is float:
        if v - v != 0.0:
            raise WireError("non_finite", f"{name} is {v}")
        return v
    if isinstance(v, _NUMBER) and not isinstance(v, bool):
        return float(v)
    raise WireError("wrong_type", f"{name} must be a number, got {type(v).__name__}")


_FLOAT_TYPES = {float}
_NUMBER_TYPES = {float, int}


def _numbers(values: list, name: str) -> list:
    """A batch array as a list of finite floats, checked as a whole (a Python call per element
    would cost more than the whole detector step)."""
    kinds = set(map(type, values))
    if not kinds <= _FLOAT_TYPES:
        if not kinds <= _NUMBER_TYPES:
            for i, v in enumerate(values):  # the slow way, only to name the culprit
                _number(v, f"{name}[{i}]")
        values = [float(v) for v in values]
    if not math.isfinite(sum(values)):
        # NaN or an infinity somewhere (or a sum that overflows, which only huge values do)
        for i, v in enumerate(values):
            _number(v, f"{name}[{i}]")
    return values


def decode_samples(payload: bytes) -> SampleBlock:
    """Decode one sample or a batch; any defect raises :class:`WireError` naming the field."""
    arrays = _float_arrays(payload)
    if arrays is not None and len(arrays) == 3:
        t, u, y = arrays.get("t"), arrays.get("u"), arrays.get("y")
        if (
            t is not None
            and u is not None
            and y is not None
            and len(t) == len(u) == len(y)
            and np.isfinite(t.sum() + u.sum() + y.sum())
        ):
            return SampleBlock(t, u, y, None, None, True)
    d = decode(payload)
    try:
        t, u, y = d["t"], d["u"], d["y"]
    except KeyError as exc:
        raise WireError("missing_field", f"field {exc.args[0]!r} is missing") from None
    seq, mode, quality = d.get("seq"), d.get("mode"), d.get("quality")
    if type(t) is list:
        if not (type(u) is list and type(y) is list):
            raise WireError("wrong_type", "batch: t, u and y must all be arrays")
        n = len(t)
        if (
            len(u) != n
            or len(y) != n
            or (seq is not None and (type(seq) is not list or len(seq) != n))
        ):
            lengths = f"t {n}, u {len(u)}, y {len(y)}" + (
                f", seq {len(seq) if type(seq) is list else type(seq).__name__}"
                if seq is not None
                else ""
            )
            raise WireError("unequal_length", f"batch arrays differ in length ({lengths})")
        if n == 0:
            raise WireError("empty_batch", "batch has no samples")
        t, u, y = _numbers(t, "t"), _numbers(u, "u"), _numbers(y, "y")
        if seq is not None:
            for i, v in enumerate(seq):
                if type(v) is not int:
                    raise WireError("wrong_type", f"seq[{i}] must be an integer")
        r = d.get("r")
        if r is not None:
            if type(r) is not list or len(r) != n:
                raise WireError(
                    "unequal_length" if type(r) is list else "wrong_type",
                    f"batch: r must be an array of length {n}",
                )
            r = np.array(_numbers(r, "r"), float)
        if mode is not None:
            if type(mode) is str:
                mode = [mode] * n
            elif type(mode) is not list or len(mode) != n:
                raise WireError(
                    "unequal_length", "batch: mode must be a string or an array of length n"
                )
            for i, v in enumerate(mode):
                if v not in ("auto", "manual"):
                    raise WireError(
                        "wrong_type", f"mode[{i}] must be 'auto' or 'manual', got {v!r}"
                    )
        if quality is not None:
            quality = _qualities(quality, n)
        return SampleBlock(
            np.array(t, float), np.array(u, float), np.array(y, float), seq, mode, True, quality, r
        )
    t, u, y = _number(t, "t"), _number(u, "u"), _number(y, "y")
    r = d.get("r")
    if r is not None:
        r = [_number(r, "r")]
    if seq is not None and type(seq) is not int:
        raise WireError("wrong_type", f"seq must be an integer, got {type(seq).__name__}")
    if mode is not None and mode not in ("auto", "manual"):
        raise WireError("wrong_type", f"mode must be 'auto' or 'manual', got {mode!r}")
    if quality is not None:
        quality = _qualities(quality, None)
    return SampleBlock(
        [t],
        [u],
        [y],
        None if seq is None else [seq],
        None if mode is None else [mode],
        False,
        quality,
        r,
    )


QUALITIES = ("good", "uncertain", "bad")


def _qualities(quality, n: int | None) -> list | None:
    """A message's ``quality`` as a list of one entry per sample, or None when all are good
    (``n`` None: a single sample, whose quality is a string)."""
    if n is None or type(quality) is str:
        if quality not in QUALITIES:
            raise WireError(
                "wrong_type", f"quality must be one of {', '.join(QUALITIES)}, got {quality!r}"
            )
        return None if quality == "good" else [quality] * (n or 1)
    if type(quality) is not list or len(quality) != n:
        raise WireError("unequal_length", "batch: quality must be a string or an array of length n")
    for i, v in enumerate(quality):
        if v not in QUALITIES:
            raise WireError(
                "wrong_type", f"quality[{i}] must be one of {', '.join(QUALITIES)}, got {v!r}"
            )
    return None if all(v == "good" for v in quality) else quality


_RESIDUAL, _VARIANCE, _STATISTIC, _MEAN_STATISTIC = (
    _packb(k) + b"\xcb" for k in ("residual", "variance", "statistic", "mean_statistic")
)


class StatsEncoder:
    """The bytes of single-sample :class:`Stats` messages, fast.

    A stats map is mostly constant for a loop (its id, the daemon, the bands) or of fixed
    layout (floats, booleans). This packs the constant
    parts once and the changing numbers with one :mod:`struct` call, giving bytes that decode to
    exactly what ``encode(stats_dict)`` gives (``tests/test_protocol.py`` checks it).
    """

    # one per loop: only the heads (they hold the loop id) are the loop's own; the band's parts
    # and the packers are shared by the loops with equal bands and ids as long
    __slots__ = ("_monitoring", "_alarm", "_parts")
    _monitoring: tuple[Callable[..., bytes], bytes]  # (pack, head) for each state
    _alarm: tuple[Callable[..., bytes], bytes]

    def __init__(
        self,
        loop: str,
        daemon: str,
        lower: float | None,
        upper: float,
        mean_lower: float | None,
        mean_upper: float,
    ):
        # a bound of None (a CUSUM's band has no lower end) goes on the wire as nil
        self._parts = parts = _band_parts(
            None if lower is None else float(lower),
            float(upper),
            None if mean_lower is None else float(mean_lower),
            float(mean_upper),
        )
        for state in ("monitoring", "alarm"):
            head = (
                b"\x8e"
                + _packb("loop")
                + _packb(loop)
                + _packb("daemon")
                + _packb(daemon)
                + _packb("state")
                + _packb(state)
                + _packb("t")
                + b"\xcb"
            )
            pack = _packer(
                f">{len(head)}sd{len(parts[0])}sd{len(parts[1])}sd{len(parts[2])}sd"
                f"{len(parts[3])}sB{len(parts[4])}sd{len(parts[5])}sB"
            )
            setattr(self, "_" + state, (pack, head))

    def single(
        self,
        state: str,
        t: float,
        residual: float,
        variance: float,
        statistic: float,
        alarm: bool,
        mean_statistic: float,
        mean_alarm: bool,
    ) -> bytes:
        """Finite numbers only (the caller encodes a not-yet-full window the slow way)."""
        pack, head = self._alarm if state == "alarm" else self._monitoring
        p = self._parts
        return pack(
            head,
            t,
            p[0],
            residual,
            p[1],
            variance,
            p[2],
            statistic,
            p[3],
            0xC3 if alarm else 0xC2,
            p[4],
            mean_statistic,
            p[5],
            0xC3 if mean_alarm else 0xC2,
        )


@functools.lru_cache(maxsize=1024)
def _packer(fmt: str):
    """Shared by the encoders of loops whose ids are as long (a Struct per loop would add up)."""
    return struct.Struct(fmt).pack


@functools.lru_cache(maxsize=4096)
def _band_parts(
    lower: float | None, upper: float, mean_lower: float | None, mean_upper: float
) -> tuple[bytes, ...]:
    """The constant stretches between a stats message's numbers, for one band."""
    return (
        _RESIDUAL,
        _VARIANCE,
        _STATISTIC,
        _packb("lower") + _packb(lower) + _packb("upper") + _packb(upper) + _packb("alarm"),
        _MEAN_STATISTIC,
        _packb("mean_lower")
        + _packb(mean_lower)
        + _packb("mean_upper")
        + _packb(mean_upper)
        + _packb("mean_alarm"),
    )


def finite_or_none(v: float) -> float | None:
    """NaN (a window not yet full) goes on the wire as nil."""
    return None if v != v or math.isinf(v) else v


# -- the single sample, both halves of the hot path ---------------------------------------------

#: a single sample as msgpack packs ``{"t": float, "u": float, "y": float}``: each key, then 0xcb
#: and the big-endian double (34 bytes); :func:`read_single` and the daemon's hot path read it so
SINGLE = struct.Struct(">4sd3sd3sd")
SINGLE_HEADS = (b"\x83\xa1t\xcb", b"\xa1u\xcb", b"\xa1y\xcb")


def read_single(payload: bytes) -> tuple[float, float, float] | None:
    """``(t, u, y)`` of a payload in exactly the form :data:`SINGLE` with finite numbers, or
    None for anything else (which :func:`decode_samples` then reads, or refuses with its reason).

    >>> read_single(encode({"t": 1.0, "u": 0.5, "y": 0.25}))
    (1.0, 0.5, 0.25)
    >>> read_single(encode({"u": 0.5, "t": 1.0, "y": 0.25})) is None
    True
    """
    if len(payload) != SINGLE.size:
        return None
    h1, t, h2, u, h3, y = SINGLE.unpack(payload)
    if (h1, h2, h3) != SINGLE_HEADS or (t + u + y) * 0.0 != 0.0:
        return None
    return t, u, y


#: the numbers of :data:`SINGLE` as a numpy record, for many payloads at once
SINGLE_RECORD = np.dtype(
    {
        "names": ["t", "u", "y"],
        "formats": [">f8", ">f8", ">f8"],
        "offsets": [4, 15, 26],
        "itemsize": SINGLE.size,
    }
)


def read_singles(payloads: Sequence[bytes]) -> npt.NDArray[np.void]:
    """The ``t``, ``u`` and ``y`` fields of payloads already read as :data:`SINGLE` (by
    :func:`read_single` or the hot path): one join and one numpy view instead of three floats
    kept alive per sample.

    >>> rec = read_singles([encode({"t": 1.0, "u": 0.5, "y": 0.25})] * 2)
    >>> rec["u"].tolist(), rec["t"].tolist()
    ([0.5, 0.5], [1.0, 1.0])
    """
    return np.frombuffer(b"".join(payloads), SINGLE_RECORD)
