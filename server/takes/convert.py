"""Conversions between recorded frames, tracking results and export rows (pure functions).

TrackResult -> Frame is the hub's converter (server.hub.convert.result_to_frame), reused here.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from protocol.messages import Frame
from protocol.names import CHANNEL_NAMES, POINT_NAMES
from server.tracking.result import Marker, PointObs, TrackResult

U32_MASK = 0xFFFFFFFF


def result_from_frame(frame: Frame, points: Sequence[str] = POINT_NAMES,
                      channels: Sequence[str] = CHANNEL_NAMES) -> TrackResult:
    """A recorded frame back as a TrackResult (for the preview drawer and the hub's replay path).

    ``server.hub.convert.result_to_frame(result_from_frame(f), conf=f.conf, t=f.t, ...)`` gives
    back ``f``'s points, channels, face, state, mode, size and markers exactly.
    """
    pts: dict[str, PointObs] = {}
    for i, name in enumerate(points):
        p = frame.points[i] if i < len(frame.points) else None
        if p is not None:
            pts[name] = PointObs(p[0], p[1], p[2], p[3])
    chs = {name: (frame.channels[i] if i < len(frame.channels) else None) for i, name in enumerate(channels)}
    return TrackResult(
        t=frame.t, width=frame.size[0], height=frame.size[1], face=frame.face, points=pts, channels=chs,
        markers=[Marker(m[0], m[1], m[2]) for m in frame.markers], state=frame.state, mode=frame.mode,
    )


def restamp(frame: Frame, *, seq: int, t_cap: int, t_send: int | None = None, stream: int | None = None) -> Frame:
    """A replayed frame with fresh ``seq``/``t_cap``/``t_send`` (its ``t``, points, channels, state kept)."""
    update: dict[str, Any] = {"seq": int(seq) & U32_MASK, "t_cap": int(t_cap),
                              "t_send": int(t_cap if t_send is None else t_send)}
    if stream is not None:
        update["stream"] = int(stream)
    return frame.model_copy(update=update)


def remap_frame(frame: Frame, points_from: Sequence[str], channels_from: Sequence[str]) -> Frame:
    """A frame recorded with other point/channel orders, rearranged to this protocol's order.

    Names this protocol does not know are dropped; names the take lacks become nil.
    """
    if tuple(points_from) == POINT_NAMES and tuple(channels_from) == CHANNEL_NAMES:
        return frame
    pidx = {n: i for i, n in enumerate(points_from)}
    cidx = {n: i for i, n in enumerate(channels_from)}
    pts = [frame.points[pidx[n]] if n in pidx and pidx[n] < len(frame.points) else None for n in POINT_NAMES]
    chs = [frame.channels[cidx[n]] if n in cidx and cidx[n] < len(frame.channels) else None
           for n in CHANNEL_NAMES]
    return frame.model_copy(update={"points": pts, "channels": chs})


def f32str(v: float) -> str:
    """The shortest decimal text that reads back as the same float32 (wire floats are float32)."""
    return str(np.float32(v))


def _short(v: float) -> float:
    return float(f32str(v))


def frame_to_track_dict(index: int, frame: Frame, points: Sequence[str] = POINT_NAMES,
                        channels: Sequence[str] = CHANNEL_NAMES) -> dict[str, Any]:
    """A frame in the shape of the ``track`` command's JSON Lines (plus ``seq`` and ``state``).

    ``{"frame", "t", "seq", "state", "face": [x,y,w,h] | null, "points": {name: [x, y] | null},
    "channels": {name: value | null}}``; floats as their shortest float32 text.
    """
    pts: dict[str, list[float] | None] = {}
    for i, name in enumerate(points):
        p = frame.points[i] if i < len(frame.points) else None
        pts[name] = None if p is None else [_short(p[0]), _short(p[1])]
    chs: dict[str, float | None] = {}
    for i, name in enumerate(channels):
        v = frame.channels[i] if i < len(frame.channels) else None
        chs[name] = None if v is None else _short(v)
    return {
        "frame": index,
        "t": _short(frame.t),
        "seq": frame.seq,
        "state": frame.state,
        "face": None if frame.face is None else [_short(v) for v in frame.face],
        "points": pts,
        "channels": chs,
    }


def csv_columns(points: Sequence[str] = POINT_NAMES, channels: Sequence[str] = CHANNEL_NAMES) -> list[str]:
    """CSV header: frame, seq, t, t_cap, state, conf, face box, ``<point>_x``/``_y``, channels."""
    cols = ["frame", "seq", "t", "t_cap", "state", "conf", "face_x", "face_y", "face_w", "face_h"]
    for name in points:
        cols += [f"{name}_x", f"{name}_y"]
    cols += list(channels)
    return cols


def frame_to_csv_row(index: int, frame: Frame, points: Sequence[str] = POINT_NAMES,
                     channels: Sequence[str] = CHANNEL_NAMES) -> list[str]:
    """One CSV row (strings) matching ``csv_columns``; empty cells for nil values."""
    row = [str(index), str(frame.seq), f32str(frame.t), str(frame.t_cap), frame.state, f32str(frame.conf)]
    row += ["", "", "", ""] if frame.face is None else [f32str(v) for v in frame.face]
    for i in range(len(points)):
        p = frame.points[i] if i < len(frame.points) else None
        row += ["", ""] if p is None else [f32str(p[0]), f32str(p[1])]
    for i in range(len(channels)):
        v = frame.channels[i] if i < len(frame.channels) else None
        row.append("" if v is None else f32str(v))
    return row
