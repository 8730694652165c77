"""TrackResult (tracking core) -> protocol Frame (wire), in protocol/names.py order.

Values the wire cannot carry are made safe instead of failing the frame: NaN/inf
coordinates and channels become nil, confidences are clamped to 0..1, a face box is
dropped unless the state is "tracking", and lists are cut at the protocol's 64 entries.
"""

from __future__ import annotations

import math

from protocol.messages import Frame
from protocol.names import CHANNEL_NAMES, MODES, POINT_NAMES, STATES

from server.tracking.result import TrackResult

try:  # the tracking core's definition of the frame confidence, when installed
    from server.tracking.processing.confidence import overall_confidence as _overall_confidence
except ImportError:  # pragma: no cover
    _overall_confidence = None

MAX_ENTRIES = 64


def _finite(x: float | None) -> bool:
    return x is not None and isinstance(x, (int, float)) and math.isfinite(x)


def _unit(x: float) -> float:
    if not _finite(x):
        return 0.0
    return 0.0 if x < 0.0 else 1.0 if x > 1.0 else float(x)


def result_to_frame(result: TrackResult, *, seq: int, t_cap: int, t_send: int, t: float,
                    stream: int = 0, conf: float | None = None) -> Frame:
    """The wire frame for ``result`` (``t`` is the capture's source time)."""
    state = result.state if result.state in STATES else "face_lost"
    mode = result.mode if result.mode in MODES else "markerless"
    face = None
    if state == "tracking" and result.face is not None and all(_finite(v) for v in result.face):
        face = tuple(float(v) for v in result.face)
    points = []
    for name in POINT_NAMES:
        p = result.points.get(name)
        if p is None or not (_finite(p.x) and _finite(p.y)):
            points.append(None)
        else:
            points.append((float(p.x), float(p.y), _unit(p.conf), bool(p.valid)))
    channels = []
    for name in CHANNEL_NAMES:
        v = result.channels.get(name)
        channels.append(float(v) if _finite(v) else None)
    markers = [
        (m.id & 0xFF, float(m.x), float(m.y))
        for m in result.markers[:MAX_ENTRIES]
        if _finite(m.x) and _finite(m.y)
    ]
    if conf is None and face is not None and _overall_confidence is not None:
        try:
            conf = float(_overall_confidence(result))
        except Exception:
            conf = None
    if conf is None:
        known = [p[2] for p in points if p is not None]
        conf = (sum(known) / len(known)) if (known and face is not None) else 0.0
    return Frame(
        stream=stream,
        seq=seq & 0xFFFFFFFF,
        t_cap=t_cap,
        t_send=t_send,
        t=max(0.0, float(t)) if _finite(t) else 0.0,
        state=state,
        mode=mode,
        size=(max(0, min(65535, int(result.width))), max(0, min(65535, int(result.height)))),
        face=face,
        conf=_unit(conf),
        points=points,
        channels=channels,
        markers=markers,
    )
