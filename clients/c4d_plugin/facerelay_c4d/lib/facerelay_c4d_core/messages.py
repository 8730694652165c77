"""Protocol v1 messages on the client side: validation of decoded maps, and client -> server messages.

``parse_message(data)`` turns wire bytes into one of the dataclasses below or raises
:class:`~facerelay_c4d_core.msgpack_lite.DecodeError` (``IncompatibleVersion`` for another major).
Unknown keys are ignored and arrays may be longer than this version defines (PROTOCOL.md section 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

from .msgpack_lite import MAX_DATAGRAM, DecodeError, packb, unpackb

PROTOCOL_MAJOR = 1
PROTOCOL_MINOR = 1
PROTOCOL_VERSION = (PROTOCOL_MAJOR, PROTOCOL_MINOR)

U8 = 0xFF
U16 = 0xFFFF
U32 = 0xFFFFFFFF
U64 = 0xFFFFFFFFFFFFFFFF
MAX_NAME = 64
MAX_TEXT = 512
MAX_ENTRIES = 64

#: Control operations this client knows (v1.0); others are answered ``unknown_op`` by the server.
#: Must equal protocol.messages.CONTROL_OPS (tests/test_c4d_core_wire.py checks it).
CONTROL_OPS = ("set_option", "calibrate_neutral", "record_start", "record_stop", "set_markers", "set_mode",
               "get_status", "preview", "sample_marker")


class IncompatibleVersion(DecodeError):
    """The peer speaks another major protocol version than this client (1)."""

    def __init__(self, version: Any) -> None:
        if isinstance(version, list) and len(version) == 2:
            shown = "%s.%s" % (version[0], version[1])
        else:
            shown = repr(version)[:32]
        super().__init__("version_mismatch", "server speaks protocol %s, this plugin speaks %d.x"
                         % (shown, PROTOCOL_MAJOR))
        self.version = version


# ------------------------------------------------------------------------------------ message classes


@dataclass(frozen=True)
class Hello:
    version: Tuple[int, int]
    server: str
    server_version: str
    session: str
    streams: List[Dict[str, Any]]
    points: List[str]
    channels: List[str]
    arkit: List[Tuple[str, int, float]]
    heartbeat: float
    udp_ttl: float
    control_token_required: bool
    type: str = "hello"


@dataclass(frozen=True)
class Frame:
    version: Tuple[int, int]
    stream: int
    seq: int
    t_cap: int
    t_send: int
    t: float
    state: str
    mode: str
    size: Tuple[int, int]
    face: Optional[Tuple[float, float, float, float]]
    conf: float
    points: List[Optional[Tuple[float, float, float, bool]]]
    channels: List[Optional[float]]
    markers: List[Tuple[int, float, float]]
    type: str = "frame"


@dataclass(frozen=True)
class State:
    version: Tuple[int, int]
    stream: int
    seq: int
    t_send: int
    state: str
    source: str
    fps: float
    track_ms: float
    dropped: int
    recording: bool
    text: str
    type: str = "state"


@dataclass(frozen=True)
class Ack:
    version: Tuple[int, int]
    id: int
    op: str
    result: Dict[str, Any]
    type: str = "ack"


@dataclass(frozen=True)
class Error:
    version: Tuple[int, int]
    code: str
    message: str
    id: Optional[int]
    fatal: bool
    type: str = "error"
    #: made by this client, not sent by the server (a control request that timed out or lost its connection)
    local: bool = False


@dataclass(frozen=True)
class Other:
    """A valid message this client does not act on (preview, or a client -> server message)."""

    version: Tuple[int, int]
    type: str
    fields: Dict[str, Any] = field(default_factory=dict)


# ------------------------------------------------------------------------------------------- helpers


def _bad(kind: str, key: str, why: str) -> DecodeError:
    return DecodeError("bad_message", "%s: %s: %s" % (kind, key, why))


def _int(m: Dict[str, Any], kind: str, key: str, hi: int, default: Optional[int] = None) -> int:
    v = m.get(key, default)
    if v is None:
        raise _bad(kind, key, "missing")
    if type(v) is not int or not 0 <= v <= hi:
        raise _bad(kind, key, "expected an integer 0..%d" % hi)
    return v


def _num(v: Any, kind: str, key: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    if type(v) not in (float, int):
        raise _bad(kind, key, "expected a number")
    x = float(v)
    if not math.isfinite(x) or not lo <= x <= hi:
        raise _bad(kind, key, "expected a finite number in %g..%g" % (lo, hi))
    return x


def _float(m: Dict[str, Any], kind: str, key: str, default: Optional[float] = None,
           lo: float = -math.inf, hi: float = math.inf) -> float:
    v = m.get(key, default)
    if v is None:
        raise _bad(kind, key, "missing")
    return _num(v, kind, key, lo, hi)


def _str(m: Dict[str, Any], kind: str, key: str, default: Optional[str] = None, max_len: int = MAX_TEXT) -> str:
    v = m.get(key, default)
    if v is None:
        raise _bad(kind, key, "missing")
    if type(v) is not str:
        raise _bad(kind, key, "expected a string")
    if len(v.encode("utf-8")) > max_len:
        raise _bad(kind, key, "longer than %d bytes" % max_len)
    return v


def _bool(m: Dict[str, Any], kind: str, key: str, default: Optional[bool] = None) -> bool:
    v = m.get(key, default)
    if type(v) is not bool:
        raise _bad(kind, key, "expected a bool" if key in m else "missing")
    return v


def _list(m: Dict[str, Any], kind: str, key: str, max_len: int = MAX_ENTRIES,
          default: Optional[list] = None, nullable: bool = False) -> Optional[list]:
    v = m.get(key, default)
    if v is None and nullable:
        return None
    if type(v) is not list:
        raise _bad(kind, key, "expected an array")
    if len(v) > max_len:
        raise _bad(kind, key, "more than %d entries" % max_len)
    return v


def _tuple(v: Any, n: int, kind: str, key: str) -> list:
    if type(v) is not list or len(v) < n:
        raise _bad(kind, key, "expected an array of at least %d entries" % n)
    return v


# ------------------------------------------------------------------------------------------ parsers


def _hello(m: Dict[str, Any], ver: Tuple[int, int]) -> Hello:
    k = "hello"
    streams = []
    for s in _list(m, k, "streams", 16, default=[]) or []:
        if type(s) is not dict:
            raise _bad(k, "streams", "expected maps")
        streams.append(s)
    points = [_name(p, k, "points") for p in _list(m, k, "points", default=[]) or []]
    channels = [_name(c, k, "channels") for c in _list(m, k, "channels", default=[]) or []]
    arkit = []
    for a in _list(m, k, "arkit", default=[]) or []:
        a = _tuple(a, 3, k, "arkit")
        idx = a[1]
        if type(idx) is not int or not 0 <= idx < max(1, len(channels)):
            raise _bad(k, "arkit", "channel index out of range")
        arkit.append((_name(a[0], k, "arkit"), idx, _num(a[2], k, "arkit")))
    return Hello(
        version=ver,
        server=_str(m, k, "server", "facerelay", MAX_NAME),
        server_version=_str(m, k, "server_version", "", MAX_NAME),
        session=_str(m, k, "session", "", MAX_NAME),
        streams=streams, points=points, channels=channels, arkit=arkit,
        heartbeat=_float(m, k, "heartbeat", 1.0, 1e-3, 60.0),
        udp_ttl=_float(m, k, "udp_ttl", 5.0, 1e-3, 600.0),
        control_token_required=_bool(m, k, "control_token_required", False),
    )


def _name(v: Any, kind: str, key: str) -> str:
    if type(v) is not str or len(v.encode("utf-8")) > MAX_NAME:
        raise _bad(kind, key, "names are strings of at most %d bytes" % MAX_NAME)
    return v


def _frame(m: Dict[str, Any], ver: Tuple[int, int]) -> Frame:
    k = "frame"
    size = _tuple(m.get("size"), 2, k, "size")
    for s in size[:2]:
        if type(s) is not int or not 0 <= s <= U16:
            raise _bad(k, "size", "expected [u16, u16]")
    # positions are source pixels: a point or box a frame's size or more off the frame is garbage
    # (it would throw the points' nulls that far), not an off-frame feature
    lim = 2.0 * float(max(size[0], size[1]) or U16)
    face_raw = m.get("face")
    face = None
    if face_raw is not None:
        f = _tuple(face_raw, 4, k, "face")
        face = (_num(f[0], k, "face", -lim, lim), _num(f[1], k, "face", -lim, lim),
                _num(f[2], k, "face", 0.0, lim), _num(f[3], k, "face", 0.0, lim))
    points: List[Optional[Tuple[float, float, float, bool]]] = []
    for p in _list(m, k, "points", default=[]) or []:
        if p is None:
            points.append(None)
            continue
        p = _tuple(p, 4, k, "points")
        if type(p[3]) is not bool:
            raise _bad(k, "points", "valid flag must be a bool")
        points.append((_num(p[0], k, "points", -lim, lim), _num(p[1], k, "points", -lim, lim),
                       _num(p[2], k, "points", 0.0, 1.0), p[3]))
    channels: List[Optional[float]] = []
    for c in _list(m, k, "channels", default=[]) or []:
        channels.append(None if c is None else _num(c, k, "channels"))
    markers: List[Tuple[int, float, float]] = []
    for mk in _list(m, k, "markers", default=[]) or []:
        mk = _tuple(mk, 3, k, "markers")
        if type(mk[0]) is not int or not 0 <= mk[0] <= U8:
            raise _bad(k, "markers", "marker id must be u8")
        markers.append((mk[0], _num(mk[1], k, "markers"), _num(mk[2], k, "markers")))
    return Frame(
        version=ver,
        stream=_int(m, k, "stream", U8, 0),
        seq=_int(m, k, "seq", U32),
        t_cap=_int(m, k, "t_cap", U64),
        t_send=_int(m, k, "t_send", U64),
        t=_float(m, k, "t", 0.0, 0.0),
        state=_str(m, k, "state", "tracking", MAX_NAME),
        mode=_str(m, k, "mode", "markerless", MAX_NAME),
        size=(size[0], size[1]),
        face=face,
        conf=_float(m, k, "conf", 0.0, 0.0, 1.0),
        points=points, channels=channels, markers=markers,
    )


def _state(m: Dict[str, Any], ver: Tuple[int, int]) -> State:
    k = "state"
    return State(
        version=ver,
        stream=_int(m, k, "stream", U8, 0),
        seq=_int(m, k, "seq", U32, 0),
        t_send=_int(m, k, "t_send", U64),
        state=_str(m, k, "state", None, MAX_NAME),
        source=_str(m, k, "source", ""),
        fps=_float(m, k, "fps", 0.0, 0.0, 1000.0),
        track_ms=_float(m, k, "track_ms", 0.0, 0.0, 1e6),
        dropped=_int(m, k, "dropped", U64, 0),
        recording=_bool(m, k, "recording", False),
        text=_str(m, k, "text", ""),
    )


def _ack(m: Dict[str, Any], ver: Tuple[int, int]) -> Ack:
    k = "ack"
    result = m.get("result", {})
    if type(result) is not dict:
        raise _bad(k, "result", "expected a map")
    return Ack(version=ver, id=_int(m, k, "id", U32), op=_str(m, k, "op", None, MAX_NAME), result=result)


def _error(m: Dict[str, Any], ver: Tuple[int, int]) -> Error:
    k = "error"
    rid = m.get("id")
    if rid is not None:
        rid = _int(m, k, "id", U32)
    return Error(version=ver, code=_str(m, k, "code", None, MAX_NAME), message=_str(m, k, "message", ""),
                 id=rid, fatal=_bool(m, k, "fatal", False))


def _control(m: Dict[str, Any], ver: Tuple[int, int]) -> Other:
    k = "control"
    rid = _int(m, k, "id", U32)
    op = _str(m, k, "op", None, MAX_NAME)
    args = m.get("args", {})
    if type(args) is not dict:
        raise _bad(k, "args", "expected a map")
    if op not in CONTROL_OPS:
        raise DecodeError("unknown_op", "unknown control operation %r" % op[:32])
    return Other(version=ver, type=k, fields={"id": rid, "op": op, "args": args})


def _subscribe(m: Dict[str, Any], ver: Tuple[int, int]) -> Other:
    k = "subscribe"
    streams = _list(m, k, "streams", 16, nullable=True)
    for s in streams or []:
        if type(s) is not int or not 0 <= s <= U8:
            raise _bad(k, "streams", "expected u8 stream ids")
    return Other(version=ver, type=k, fields={"client": _str(m, k, "client", "", MAX_NAME), "streams": streams,
                                              "preview": _bool(m, k, "preview", False)})


def _preview(m: Dict[str, Any], ver: Tuple[int, int]) -> Other:
    k = "preview"
    jpeg = m.get("jpeg")
    if type(jpeg) is not bytes:
        raise _bad(k, "jpeg", "expected bin")
    return Other(version=ver, type=k, fields={"seq": _int(m, k, "seq", U32), "bytes": len(jpeg)})


_PARSERS = {
    "hello": _hello,
    "frame": _frame,
    "state": _state,
    "ack": _ack,
    "error": _error,
    "control": _control,
    "subscribe": _subscribe,
    "unsubscribe": lambda m, ver: Other(version=ver, type="unsubscribe"),
    "preview": _preview,
}


def check_version(obj: Any) -> Tuple[int, int]:
    """The message's ``v`` as (major, minor); raises DecodeError / IncompatibleVersion."""
    if type(obj) is not dict:
        raise DecodeError("malformed", "a message is a map, got %s" % type(obj).__name__)
    v = obj.get("v")
    # a longer array is accepted, its extra trailing elements ignored (PROTOCOL.md section 1)
    if not (type(v) is list and len(v) >= 2 and all(type(x) is int and 0 <= x <= 255 for x in v[:2])):
        raise DecodeError("bad_message", "missing or invalid 'v' (expected [major, minor])")
    if v[0] != PROTOCOL_MAJOR:
        raise IncompatibleVersion(v)
    return (v[0], v[1])


def parse_obj(obj: Any) -> Any:
    """A decoded map -> a message dataclass; raises DecodeError (or IncompatibleVersion), with what the
    rejected map said it was noted on the error (``message_type``, a frame's ``stream``/``seq``)."""
    try:
        ver = check_version(obj)
        kind = obj.get("type")
        if type(kind) is not str:
            raise DecodeError("bad_message", "missing or invalid 'type'")
        parser = _PARSERS.get(kind)
        if parser is None:
            raise DecodeError("unknown_type", "unknown message type %r" % kind[:32])
        return parser(obj, ver)
    except DecodeError as exc:
        _note_origin(exc, obj)
        raise


def _note_origin(exc: DecodeError, obj: Any) -> None:
    if type(obj) is not dict:
        return
    kind = obj.get("type")
    if type(kind) is not str:
        return
    exc.message_type = kind[:MAX_NAME]
    if kind == "frame":
        stream, seq = obj.get("stream", 0), obj.get("seq")
        if type(stream) is int and 0 <= stream <= U8 and type(seq) is int and 0 <= seq <= U32:
            exc.stream, exc.seq = stream, seq
    elif kind == "error":
        code = obj.get("code")
        if type(code) is str:
            exc.error_code = code[:MAX_NAME]


def parse_message(data: Any, max_size: int = MAX_DATAGRAM) -> Any:
    """Wire bytes -> a message dataclass; raises DecodeError only."""
    return parse_obj(unpackb(data, max_size=max_size))


# ----------------------------------------------------------------------------- client -> server


def encode_subscribe(client: str = "", streams: Optional[Sequence[int]] = None, preview: bool = False,
                     token: Optional[str] = None) -> bytes:
    """A ``subscribe`` message (key order as the reference encoder writes it)."""
    return packb({"v": list(PROTOCOL_VERSION), "type": "subscribe", "client": client[:MAX_NAME],
                  "streams": None if streams is None else [int(s) for s in streams],
                  "preview": bool(preview), "token": token})


def encode_unsubscribe() -> bytes:
    return packb({"v": list(PROTOCOL_VERSION), "type": "unsubscribe"})


def encode_control(request_id: int, op: str, args: Optional[Dict[str, Any]] = None,
                   token: Optional[str] = None) -> bytes:
    """A ``control`` request; ``request_id`` is u32 (the answer echoes it)."""
    if not 0 <= request_id <= U32:
        raise ValueError("request id must be u32")
    return packb({"v": list(PROTOCOL_VERSION), "type": "control", "id": int(request_id), "op": op,
                  "args": dict(args or {}), "token": token})
