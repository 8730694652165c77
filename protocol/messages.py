"""Protocol v1 messages as pydantic models (the wire boundary).

Every message is a msgpack map with at least ``v`` ([major, minor]) and ``type``.
Unknown fields are ignored (a minor version may add optional fields); see PROTOCOL.md.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, Union

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, SerializerFunctionWrapHandler, model_serializer

from .names import PROTOCOL_MAJOR, PROTOCOL_MINOR



def _first(n: int) -> BeforeValidator:
    """Accept arrays longer than ``n`` and keep their first ``n`` elements (PROTOCOL.md section 1:
    a later minor version may append elements; receivers ignore them)."""

    def cut(value: Any) -> Any:
        if isinstance(value, (list, tuple)) and len(value) > n:
            return value[:n]
        return value

    return BeforeValidator(cut)


U32 = Annotated[int, Field(ge=0, le=0xFFFFFFFF)]
U64 = Annotated[int, Field(ge=0, le=0xFFFFFFFFFFFFFFFF)]
U16 = Annotated[int, Field(ge=0, le=65535)]
StreamId = Annotated[int, Field(ge=0, le=255)]
ShortStr = Annotated[str, Field(max_length=64)]
Text = Annotated[str, Field(max_length=512)]
Coord = Annotated[float, Field(allow_inf_nan=False)]
Unit = Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)]
Version = Annotated[tuple[Annotated[int, Field(ge=0, le=255)], Annotated[int, Field(ge=0, le=255)]], _first(2)]

#: A point on the wire: [x, y, conf, valid], or None when the point is unknown.
WirePoint = Union[Annotated[tuple[Coord, Coord, Unit, bool], _first(4)], None]
#: A raw marker on the wire: [id, x, y].
WireMarker = Annotated[tuple[Annotated[int, Field(ge=0, le=255)], Coord, Coord], _first(3)]
Box = Annotated[tuple[Coord, Coord, Coord, Coord], _first(4)]
Size = Annotated[tuple[Annotated[int, Field(ge=0, le=65535)], Annotated[int, Field(ge=0, le=65535)]], _first(2)]
ArkitEntry = Annotated[tuple[ShortStr, Annotated[int, Field(ge=0, le=63)], float], _first(3)]

State = Literal["tracking", "face_lost", "searching", "source_lost", "source_ended", "error", "closing"]
Mode = Literal["markerless", "markers"]

CURRENT_VERSION: Version = (PROTOCOL_MAJOR, PROTOCOL_MINOR)


class Message(BaseModel):
    """Fields every message has."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    v: Version = CURRENT_VERSION
    type: str


class StreamInfo(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)

    id: StreamId = 0
    kind: Literal["face"] = "face"
    source: Text = ""
    mode: Mode = "markerless"
    width: Annotated[int, Field(ge=0, le=65535)] = 0
    height: Annotated[int, Field(ge=0, le=65535)] = 0
    fps: Annotated[float, Field(ge=0.0, le=1000.0)] = 0.0


class Hello(Message):
    """Server -> client, first message: who the server is and what a frame's arrays mean."""

    type: Literal["hello"] = "hello"
    server: ShortStr = "facerelay"
    server_version: ShortStr = ""
    session: ShortStr = ""
    streams: Annotated[list[StreamInfo], Field(max_length=16)] = []
    points: Annotated[list[ShortStr], Field(max_length=64)] = []
    channels: Annotated[list[ShortStr], Field(max_length=64)] = []
    #: [arkit_name, channel_index, gain]: arkit = clamp(gain * channels[channel_index], 0, 1)
    arkit: Annotated[list[ArkitEntry], Field(max_length=64)] = []
    heartbeat: Annotated[float, Field(gt=0.0, le=60.0)] = 1.0
    udp_ttl: Annotated[float, Field(gt=0.0, le=600.0)] = 5.0
    control_token_required: bool = False


class Frame(Message):
    """Server -> client: one tracked camera frame."""

    type: Literal["frame"] = "frame"
    stream: StreamId = 0
    seq: U32
    t_cap: U64
    t_send: U64
    t: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] = 0.0
    state: State = "tracking"
    mode: Mode = "markerless"
    size: Size
    face: Box | None = None
    conf: Unit = 0.0
    points: Annotated[list[WirePoint], Field(max_length=64)] = []
    channels: Annotated[list[Annotated[float, Field(allow_inf_nan=False)] | None], Field(max_length=64)] = []
    markers: Annotated[list[WireMarker], Field(max_length=64)] = []


class StateMsg(Message):
    """Server -> client: tracking state and heartbeat, at least once per ``hello.heartbeat``."""

    type: Literal["state"] = "state"
    stream: StreamId = 0
    seq: U32 = 0
    t_send: U64
    state: State
    source: Text = ""
    fps: Annotated[float, Field(ge=0.0, le=1000.0)] = 0.0
    track_ms: Annotated[float, Field(ge=0.0, le=1e6)] = 0.0
    dropped: U64 = 0
    recording: bool = False
    text: Text = ""


class Subscribe(Message):
    """Client -> server (WebSocket and UDP): start or renew a subscription."""

    type: Literal["subscribe"] = "subscribe"
    client: ShortStr = ""
    streams: Annotated[list[StreamId], Field(max_length=16)] | None = None
    preview: bool = False
    token: ShortStr | None = None


class Unsubscribe(Message):
    """Client -> server (UDP): end the subscription now instead of waiting for expiry."""

    type: Literal["unsubscribe"] = "unsubscribe"


#: Control operations defined by v1.0.  ``Control.op`` is any short string so that an older
#: server can answer a newer client's operation with error ``unknown_op`` (not ``bad_message``).
CONTROL_OPS: tuple[str, ...] = (
    "set_option",
    "calibrate_neutral",
    "record_start",
    "record_stop",
    "set_markers",
    "set_mode",
    "get_status",
    "preview",
    "sample_marker",
)


class Control(Message):
    """Client -> server: a request; answered by an Ack or an Error with the same ``id``."""

    type: Literal["control"] = "control"
    id: U32
    op: ShortStr
    args: Annotated[dict[ShortStr, Any], Field(max_length=32)] = {}
    token: ShortStr | None = None


class Ack(Message):
    """Server -> client: a control request succeeded."""

    type: Literal["ack"] = "ack"
    id: U32
    op: ShortStr
    result: Annotated[dict[ShortStr, Any], Field(max_length=64)] = {}


ErrorCode = Literal[
    "malformed",
    "too_large",
    "version_mismatch",
    "unknown_type",
    "bad_message",
    "unauthorized",
    "unknown_op",
    "bad_request",
    "failed",
    "rate_limited",
    "too_slow",
    "shutting_down",
]


class Error(Message):
    """Either direction: something went wrong. ``id`` is the control request it answers, if any."""

    type: Literal["error"] = "error"
    code: ErrorCode
    message: Text = ""
    id: U32 | None = None
    fatal: bool = False


class Preview(Message):
    """Server -> WebSocket client that asked for preview: a reduced, annotated JPEG."""

    type: Literal["preview"] = "preview"
    stream: StreamId = 0
    seq: U32
    t_cap: U64
    width: Annotated[int, Field(ge=0, le=65535)]
    height: Annotated[int, Field(ge=0, le=65535)]
    jpeg: Annotated[bytes, Field(max_length=1 << 20)]
    #: optional (the subscriber asked with ``preview {mask: true}``, marker mode only): the
    #: tracker's cleaned marker mask as a PNG of exactly ``width`` x ``height`` (white = marker),
    #: and the source-pixel ROI [x, y, w, h] it was computed on.  Absent keys when not sent.
    mask: Annotated[bytes, Field(max_length=1 << 20)] | None = None
    mask_roi: Annotated[tuple[U16, U16, U16, U16], _first(4)] | None = None

    @model_serializer(mode="wrap")
    def _omit_absent(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        out: dict[str, Any] = handler(self)
        for key in ("mask", "mask_roi"):
            if out.get(key) is None:
                out.pop(key, None)
        return out


MESSAGE_TYPES: dict[str, type[Message]] = {
    m.model_fields["type"].default: m
    for m in (Hello, Frame, StateMsg, Subscribe, Unsubscribe, Control, Ack, Error, Preview)
}
