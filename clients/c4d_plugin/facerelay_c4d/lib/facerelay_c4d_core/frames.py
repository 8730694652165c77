"""Frames with names: a wire ``frame`` read through the ``hello`` that says what its arrays mean.

Point and channel order come from ``hello`` (PROTOCOL.md 4.1), never from a hard-coded list; names
this client does not know are simply carried along.  ARKit values follow PROTOCOL.md 5.3.

Channel values are checked against their documented ranges (PROTOCOL.md 5.2, ``CHANNEL_SPECS``): a
value within ``RANGE_SLACK`` of the range (float rounding of another implementation) is clamped into
it, one further out rejects the whole frame (:class:`DecodeError`, counted as a bad message), so a
corrupt ``1e30`` never reaches a position or rotation target.  Channels without a documented range (a
newer protocol's) are rejected beyond ``UNKNOWN_CHANNEL_LIMIT``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

from .calibration import CHANNEL_SPECS
from .messages import Frame, Hello
from .msgpack_lite import DecodeError

Point = Tuple[float, float, float, bool]

#: how far (a fraction of the range's span) a channel may lie outside its documented range and still be
#: read (clamped into the range); the reference server clamps every channel exactly
RANGE_SLACK = 0.01
#: the largest magnitude accepted for a channel this client has no documented range for
UNKNOWN_CHANNEL_LIMIT = 1e4


def clamp01(x: float) -> float:
    return 0.0 if x <= 0.0 else 1.0 if x > 1.0 else x


def channel_value(name: str, value: float) -> float:
    """``value`` of channel ``name`` clamped into its documented range; DecodeError when far outside."""
    spec = CHANNEL_SPECS.get(name)
    if spec is None:
        if not -UNKNOWN_CHANNEL_LIMIT <= value <= UNKNOWN_CHANNEL_LIMIT:
            raise DecodeError("bad_message", "frame: channels: %s = %g is implausibly large" % (name, value))
        return value
    lo, hi, _neutral = spec
    slack = RANGE_SLACK * (hi - lo)
    if not lo - slack <= value <= hi + slack:
        raise DecodeError("bad_message", "frame: channels: %s = %g is outside its range %g..%g" % (name, value, lo, hi))
    return lo if value < lo else hi if value > hi else value


@dataclass(frozen=True)
class ArkitSpec:
    """How ARKit-named values derive from channels: (arkit name, channel name, gain) rows."""

    rows: Tuple[Tuple[str, str, float], ...]

    def values(self, channels: Dict[str, float]) -> Dict[str, float]:
        """ARKit values (0..1) from channel values; missing channels give no value.

        ``clamp(gain * channel, 0, 1)``, except ``browInnerUp``: ``clamp(gain * (brow_l_raise +
        brow_r_raise), 0, 1)`` with the gain the server sent, and no value unless both brows have one
        (PROTOCOL.md 5.3; the same as the Python SDK's ``Layout.arkit_values``).
        """
        out: Dict[str, float] = {}
        for name, channel, gain in self.rows:
            if name == "browInnerUp":
                left, right = channels.get("brow_l_raise"), channels.get("brow_r_raise")
                if left is None or right is None:
                    continue
                out[name] = clamp01(gain * (left + right))
                continue
            v = channels.get(channel)
            if v is not None:
                out[name] = clamp01(gain * v)
        return out

    @property
    def names(self) -> Tuple[str, ...]:
        return tuple(r[0] for r in self.rows)


@dataclass(frozen=True)
class FaceFrame:
    """One decoded frame with named points and channels (None entries dropped)."""

    stream: int
    seq: int
    t_cap: int  # µs since the Unix epoch, server clock
    t: float  # source time, seconds
    state: str
    mode: str
    size: Tuple[int, int]
    conf: float
    face: Optional[Tuple[float, float, float, float]]
    points: Dict[str, Point]
    channels: Dict[str, float]
    arkit_spec: ArkitSpec
    received: float = 0.0  # local monotonic time of arrival
    #: every channel and ARKit name the server's hello has (a mapping source not among them is a
    #: typo or another server's name, not a value missing this frame); empty = unknown
    source_names: Tuple[str, ...] = ()

    @property
    def tracking(self) -> bool:
        return self.state == "tracking"

    def arkit(self, channels: Optional[Dict[str, float]] = None) -> Dict[str, float]:
        """ARKit values from this frame's channels, or from ``channels`` (e.g. calibrated ones)."""
        return self.arkit_spec.values(self.channels if channels is None else channels)


class Schema:
    """Names of a server's points and channels, from its ``hello``."""

    def __init__(self, hello: Hello) -> None:
        self.hello = hello
        self.points: List[str] = list(hello.points)
        self.channels: List[str] = list(hello.channels)
        rows = []
        for name, idx, gain in hello.arkit:
            if 0 <= idx < len(self.channels):
                rows.append((name, self.channels[idx], float(gain)))
        self.arkit = ArkitSpec(tuple(rows))
        self.session = hello.session
        self.source_names: Tuple[str, ...] = tuple(self.channels) + self.arkit.names

    def named(self, frame: Frame, received: float = 0.0) -> FaceFrame:
        """``frame`` with names; DecodeError when a channel is far outside its range (see above)."""
        points: Dict[str, Point] = {}
        for name, p in zip(self.points, frame.points):
            if p is not None:
                points[name] = p
        channels: Dict[str, float] = {}
        for name, c in zip(self.channels, frame.channels):
            if c is not None:
                channels[name] = channel_value(name, c)
        return FaceFrame(stream=frame.stream, seq=frame.seq, t_cap=frame.t_cap, t=frame.t, state=frame.state,
                         mode=frame.mode, size=frame.size, conf=frame.conf, face=frame.face, points=points,
                         channels=channels, arkit_spec=self.arkit, received=received,
                         source_names=self.source_names)
