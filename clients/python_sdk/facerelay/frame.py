"""Typed frames: named points, named channels (attribute access), ARKit blendshape values.

A :class:`Layout` is built once per ``hello`` (point and channel order, ARKit map); every
:class:`Frame` refers to the layout it was decoded with.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from .protocol import messages

_US = 1e-6


class Point(NamedTuple):
    """A tracked 2D point in source-image pixels (origin top-left, x right, y down).

    ``valid`` is True when measured in this frame, False when held from an earlier frame.
    """

    x: float
    y: float
    conf: float
    valid: bool


class Marker(NamedTuple):
    """A raw colour marker (marker mode), pixel position.  ``id``: a marker named onto a layout point has
    that point's index in the layout (stable while it is tracked); unassigned ones follow, from the
    layout's size up in order of x (per frame)."""

    id: int
    x: float
    y: float


@dataclass(frozen=True)
class StreamInfo:
    """One stream the server offers (``hello.streams``)."""

    id: int
    kind: str
    source: str
    mode: str
    width: int
    height: int
    fps: float


@dataclass(frozen=True, eq=False)
class Layout:
    """What a frame's arrays mean, from one ``hello``: names, ARKit map, server identity and timing."""

    points: tuple[str, ...]
    channels: tuple[str, ...]
    #: (arkit name, channel index, gain) as sent in ``hello.arkit``
    arkit: tuple[tuple[str, int, float], ...]
    session: str = ""
    server: str = "facerelay"
    server_version: str = ""
    protocol_version: tuple[int, int] = (1, 0)
    streams: tuple[StreamInfo, ...] = ()
    heartbeat: float = 1.0
    udp_ttl: float = 5.0
    control_token_required: bool = False
    #: the encoded ``hello`` message this layout came from (written first by recorders)
    raw: bytes | None = field(default=None, repr=False)
    channel_index: dict[str, int] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "channel_index", {n: i for i, n in enumerate(self.channels)})

    @classmethod
    def from_hello(cls, hello: messages.Hello, raw: bytes | None = None) -> Layout:
        """Build the layout of a decoded ``hello``."""
        return cls(
            points=tuple(hello.points),
            channels=tuple(hello.channels),
            arkit=tuple((str(n), int(i), float(g)) for n, i, g in hello.arkit),
            session=hello.session,
            server=hello.server,
            server_version=hello.server_version,
            protocol_version=(int(hello.v[0]), int(hello.v[1])),
            streams=tuple(
                StreamInfo(s.id, s.kind, s.source, s.mode, s.width, s.height, s.fps) for s in hello.streams
            ),
            heartbeat=hello.heartbeat,
            udp_ttl=hello.udp_ttl,
            control_token_required=hello.control_token_required,
            raw=raw,
        )

    def arkit_values(self, channels: Mapping[str, float | None]) -> dict[str, float]:
        """ARKit values 0..1 (PROTOCOL.md 5.3) from channel values; names whose channel is nil are absent."""
        out: dict[str, float] = {}
        names = self.channels
        n = len(names)
        for name, index, gain in self.arkit:
            if name == "browInnerUp":
                left, right = channels.get("brow_l_raise"), channels.get("brow_r_raise")
                if left is None or right is None:
                    continue
                value = gain * (left + right)  # gain 0.5 in v1.0: 0.5 * (brow_l_raise + brow_r_raise)
            else:
                if not 0 <= index < n:
                    continue
                raw = channels.get(names[index])
                if raw is None:
                    continue
                value = gain * raw
            out[name] = 1.0 if value > 1.0 else (0.0 if value <= 0.0 else value)  # <=: no -0.0
        return out


class Channels(Mapping[str, "float | None"]):
    """Channel values by name: ``channels["mouth_open"]`` or ``channels.mouth_open``.

    A value is None when the server could not compute it for this frame.  Names the server
    sent in ``hello`` are keys; attribute access to a v1.0 channel the server does not send
    returns None, to any other unknown name raises AttributeError.
    """

    __slots__ = ("_values",)

    def __init__(self, values: dict[str, float | None]) -> None:
        self._values = values

    @classmethod
    def from_arrays(cls, names: Sequence[str], values: Sequence[float | None]) -> Channels:
        return cls(dict(zip(names, values)))

    def __getitem__(self, name: str) -> float | None:
        return self._values[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def __getattr__(self, name: str) -> float | None:
        if name.startswith("_"):
            raise AttributeError(name)
        try:
            return self._values[name]
        except KeyError:
            raise AttributeError(f"no channel {name!r} (server sends: {', '.join(self._values)})") from None

    def __repr__(self) -> str:
        inner = ", ".join(f"{k}={'None' if v is None else f'{v:.3f}'}" for k, v in self._values.items())
        return f"Channels({inner})"

    def as_dict(self) -> dict[str, float | None]:
        """A plain dict copy."""
        return dict(self._values)

    # v1.0 channels, typed (PROTOCOL.md 5.2); None when absent or not computable.
    @property
    def mouth_open(self) -> float | None:
        """Outer-lip gap beyond neutral, 0..1."""
        return self._values.get("mouth_open")

    @property
    def mouth_wide(self) -> float | None:
        """Mouth width change, -1..1 (+ wider, - pucker)."""
        return self._values.get("mouth_wide")

    @property
    def brow_l_raise(self) -> float | None:
        """Actor's left brow raise, -1..1."""
        return self._values.get("brow_l_raise")

    @property
    def brow_r_raise(self) -> float | None:
        """Actor's right brow raise, -1..1."""
        return self._values.get("brow_r_raise")

    @property
    def gaze_x(self) -> float | None:
        """Horizontal gaze of both eyes, -1..1 (+ towards the actor's left)."""
        return self._values.get("gaze_x")

    @property
    def gaze_x_l(self) -> float | None:
        """Horizontal gaze of the actor's left eye, -1..1."""
        return self._values.get("gaze_x_l")

    @property
    def gaze_x_r(self) -> float | None:
        """Horizontal gaze of the actor's right eye, -1..1."""
        return self._values.get("gaze_x_r")

    @property
    def head_roll(self) -> float | None:
        """Head roll in degrees, -90..90 (+ = actor's left pupil lower in the image)."""
        return self._values.get("head_roll")

    @property
    def head_x(self) -> float | None:
        """Face centre offset from neutral in image half-widths, -1..1 (+ = image right)."""
        return self._values.get("head_x")

    @property
    def head_y(self) -> float | None:
        """Face centre offset from neutral in image half-heights, -1..1 (+ = image down)."""
        return self._values.get("head_y")

    @property
    def head_scale(self) -> float | None:
        """Face size relative to neutral, 0.25..4 (> 1 = closer)."""
        return self._values.get("head_scale")

    @property
    def eye_blink_l(self) -> float | None:
        """Actor's left eye closing, 0..1 (0 = open, 1 = closed; protocol v1.1, None from a v1.0 server)."""
        return self._values.get("eye_blink_l")

    @property
    def eye_blink_r(self) -> float | None:
        """Actor's right eye closing, 0..1 (protocol v1.1, None from a v1.0 server)."""
        return self._values.get("eye_blink_r")

    @property
    def mouth_smile_l(self) -> float | None:
        """Actor's left mouth corner raise, -1..1 (+ = smile, - = frown; protocol v1.1, None from v1.0)."""
        return self._values.get("mouth_smile_l")

    @property
    def mouth_smile_r(self) -> float | None:
        """Actor's right mouth corner raise, -1..1 (protocol v1.1, None from a v1.0 server)."""
        return self._values.get("mouth_smile_r")


class Frame:
    """One tracked frame.

    Times are in seconds: ``t_cap`` (capture) and ``t_send`` (encoded) on the server's wall clock
    (Unix epoch), ``received`` on this host's wall clock, ``t`` source time.  ``latency`` is
    ``received - t_cap`` (meaningful when server and client share a clock, e.g. the same host).
    ``points`` maps each point name from ``hello`` to a :class:`Point` or None (unknown this frame);
    ``channels`` is a :class:`Channels`; ``arkit`` maps ARKit blendshape names to 0..1.
    """

    __slots__ = (
        "stream", "seq", "t_cap_us", "t_send_us", "t", "state", "mode", "size", "face", "conf",
        "points", "channels", "markers", "received", "layout", "raw", "_arkit",
    )

    def __init__(
        self,
        *,
        seq: int,
        t_cap_us: int,
        points: dict[str, Point | None],
        channels: Channels,
        layout: Layout,
        stream: int = 0,
        t_send_us: int = 0,
        t: float = 0.0,
        state: str = "tracking",
        mode: str = "markerless",
        size: tuple[int, int] = (0, 0),
        face: tuple[float, float, float, float] | None = None,
        conf: float = 0.0,
        markers: tuple[Marker, ...] = (),
        received: float = 0.0,
        raw: bytes | None = None,
    ) -> None:
        self.stream = stream
        self.seq = seq
        self.t_cap_us = t_cap_us
        self.t_send_us = t_send_us
        self.t = t
        self.state = state
        self.mode = mode
        self.size = size
        self.face = face
        self.conf = conf
        self.points = points
        self.channels = channels
        self.markers = markers
        self.received = received
        self.layout = layout
        #: the encoded message this frame was decoded from (None for interpolated frames)
        self.raw = raw
        self._arkit: dict[str, float] | None = None

    @classmethod
    def from_message(
        cls, msg: messages.Frame, layout: Layout, received: float, raw: bytes | None = None
    ) -> Frame:
        """Build a frame from a decoded ``frame`` message and the ``hello`` layout."""
        points: dict[str, Point | None] = {}
        for name, p in zip(layout.points, msg.points):
            points[name] = None if p is None else Point(p[0], p[1], p[2], p[3])
        return cls(
            stream=msg.stream,
            seq=msg.seq,
            t_cap_us=msg.t_cap,
            t_send_us=msg.t_send,
            t=msg.t,
            state=msg.state,
            mode=msg.mode,
            size=(msg.size[0], msg.size[1]),
            face=msg.face,
            conf=msg.conf,
            points=points,
            channels=Channels.from_arrays(layout.channels, msg.channels),
            markers=tuple(Marker(m[0], m[1], m[2]) for m in msg.markers),
            received=received,
            layout=layout,
            raw=raw,
        )

    @property
    def t_cap(self) -> float:
        """Capture time, seconds since the Unix epoch (server wall clock)."""
        return self.t_cap_us * _US

    @property
    def t_send(self) -> float:
        """Time the server encoded the message, seconds since the Unix epoch."""
        return self.t_send_us * _US

    @property
    def latency(self) -> float:
        """Seconds from capture to receipt (same-host clock; across hosts includes the clock offset)."""
        return self.received - self.t_cap_us * _US

    @property
    def tracking(self) -> bool:
        """True when a face is tracked in this frame."""
        return self.state == "tracking"

    @property
    def session(self) -> str:
        """The server run this frame came from (``hello.session``)."""
        return self.layout.session

    @property
    def arkit(self) -> dict[str, float]:
        """ARKit blendshape values 0..1 (PROTOCOL.md 5.3); shapes whose channel is nil are absent."""
        if self._arkit is None:
            self._arkit = self.layout.arkit_values(self.channels)
        return self._arkit

    def as_dict(self) -> dict[str, Any]:
        """A plain JSON-friendly dict of this frame."""
        return {
            "stream": self.stream,
            "seq": self.seq,
            "t_cap": self.t_cap,
            "t_send": self.t_send,
            "t": self.t,
            "state": self.state,
            "mode": self.mode,
            "size": list(self.size),
            "face": None if self.face is None else list(self.face),
            "conf": self.conf,
            "points": {k: None if v is None else list(v) for k, v in self.points.items()},
            "channels": self.channels.as_dict(),
            "markers": [list(m) for m in self.markers],
            "received": self.received,
        }

    def __repr__(self) -> str:
        return (
            f"Frame(seq={self.seq}, state={self.state!r}, t_cap={self.t_cap:.6f}, "
            f"latency={self.latency * 1000:.1f} ms, channels={self.channels!r})"
        )


@dataclass(frozen=True)
class ServerState:
    """A ``state`` message: the server's tracking state and heartbeat."""

    stream: int
    seq: int
    t_send: float
    state: str
    source: str
    fps: float
    track_ms: float
    #: frames the server skipped for this subscriber (slow client / latest-frame slot)
    dropped: int
    recording: bool
    text: str
    received: float

    @classmethod
    def from_message(cls, msg: messages.StateMsg, received: float) -> ServerState:
        return cls(
            stream=msg.stream, seq=msg.seq, t_send=msg.t_send * _US, state=msg.state, source=msg.source,
            fps=msg.fps, track_ms=msg.track_ms, dropped=msg.dropped, recording=msg.recording, text=msg.text,
            received=received,
        )
