"""The bake plan: recorded frames -> keys (document frame, value) per target, as plain data.

Frames are placed on a timeline by their capture times (``t_cap``, µs; or the source time ``t``)
relative to the first recorded frame.  The mapping runs over the frames in order with a fresh
:class:`~facerelay_c4d_core.mapping.Mapper` (so smoothing matches what was seen live), then each
target's samples are resampled by linear interpolation at every document frame from the first to
the last sample.  Optional key reduction (Ramer-Douglas-Peucker within ``tolerance``) drops keys that
linear interpolation between the kept ones reproduces; baked keys are meant to be linear.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

from .calibration import Calibration
from .frames import FaceFrame
from .mapping import Mapper, MappingRow, PointsConfig, Target
from .seqnum import seq_diff

Key = Tuple[int, float]
FRAME_SLACK = 0.01


@dataclass(frozen=True)
class BakePlan:
    fps: int  # the rate the keys are placed at (document fps, or the matched one)
    set_document_fps: Optional[int]  # set the document to this rate first (match fps), or None
    first_frame: int
    last_frame: int
    tracks: Dict[Target, List[Key]]
    keys_before_reduction: int
    frames_used: int

    @property
    def key_count(self) -> int:
        return sum(len(k) for k in self.tracks.values())


def measured_fps(frames: Sequence[FaceFrame], time_source: str = "t_cap") -> float:
    """The recording's source frame rate.

    Frames carry ``seq`` (+1 per server frame), so ``seq`` span / time span counts the frames the
    server produced even where some were lost or arrived with jitter; the median interval is the
    fallback when the sequence numbers do not increase (e.g. mixed sessions).
    """
    times = [_time(f, time_source) for f in frames]
    if len(frames) >= 2 and times[-1] > times[0]:
        seqs = [f.seq for f in frames]
        steps = [seq_diff(b, a) for a, b in zip(seqs, seqs[1:])]
        if all(s > 0 for s in steps):
            return sum(steps) / (times[-1] - times[0])
    deltas = sorted(b - a for a, b in zip(times, times[1:]) if b > a)
    if not deltas:
        return 0.0
    return 1.0 / deltas[len(deltas) // 2]


def _time(frame: FaceFrame, time_source: str) -> float:
    return frame.t if time_source == "t" else frame.t_cap * 1e-6


def _interp(samples: List[Tuple[float, float]], t: float, start: int) -> Tuple[float, int]:
    """Value at time ``t`` (samples sorted by time, t within their span); ``start`` is a search hint."""
    i = start
    while i + 1 < len(samples) and samples[i + 1][0] <= t:
        i += 1
    t0, v0 = samples[i]
    if i + 1 >= len(samples) or t <= t0:
        return v0, i
    t1, v1 = samples[i + 1]
    return v0 + (v1 - v0) * (t - t0) / (t1 - t0), i


def reduce_keys(keys: List[Key], tolerance: float) -> List[Key]:
    """Keys that linear interpolation between reproduces all dropped keys within ``tolerance``."""
    n = len(keys)
    if tolerance <= 0.0 or n <= 2:
        return list(keys)
    keep = [False] * n
    keep[0] = keep[-1] = True
    stack = [(0, n - 1)]
    while stack:
        a, b = stack.pop()
        fa, va = keys[a]
        fb, vb = keys[b]
        worst, worst_i = -1.0, -1
        for i in range(a + 1, b):
            f, v = keys[i]
            line = va + (vb - va) * (f - fa) / (fb - fa)
            err = abs(v - line)
            if err > worst:
                worst, worst_i = err, i
        if worst > tolerance:
            keep[worst_i] = True
            stack.append((a, worst_i))
            stack.append((worst_i, b))
    return [k for k, flag in zip(keys, keep) if flag]


def plan_bake(frames: Sequence[FaceFrame], rows: Sequence[MappingRow], doc_fps: int,
              calibration: Optional[Calibration] = None, points: Optional[PointsConfig] = None,
              start_frame: int = 0, time_source: str = "t_cap", tolerance: float = 0.0,
              match_fps: bool = False) -> BakePlan:
    """Plan the keys for ``frames`` (a recording, in arrival order)."""
    if doc_fps <= 0:
        raise ValueError("document fps must be positive")
    if time_source not in ("t_cap", "t"):
        raise ValueError("time_source is 't_cap' or 't'")
    ordered = [f for f in frames]
    ordered.sort(key=lambda f: _time(f, time_source))
    fps = int(doc_fps)
    set_fps: Optional[int] = None
    if match_fps and len(ordered) >= 2:
        rate = int(round(measured_fps(ordered, time_source)))
        if rate > 0:
            fps = rate
            set_fps = rate
    if not ordered:
        return BakePlan(fps, set_fps, start_frame, start_frame, {}, 0, 0)
    t0 = _time(ordered[0], time_source)
    mapper = Mapper(rows, calibration, points)
    samples: Dict[Target, List[Tuple[float, float]]] = {}
    used = 0
    for f in ordered:
        if not f.tracking:
            continue
        used += 1
        t = _time(f, time_source) - t0
        values = mapper.evaluate(f)
        present = _present_targets(mapper, f)
        for target, v in values.items():
            if target in present:
                samples.setdefault(target, []).append((t, v))
    tracks: Dict[Target, List[Key]] = {}
    before_reduction = 0
    last_frame = start_frame
    for target, s in samples.items():
        t_first, t_last = s[0][0], s[-1][0]
        # frames within 1/100 frame of a sample count as covered (capture times in whole µs
        # make 30 frames at 33333 µs end a hair before 1 s)
        k0 = int(math.ceil(t_first * fps - FRAME_SLACK))
        k1 = int(math.floor(t_last * fps + FRAME_SLACK))
        keys: List[Key] = []
        hint = 0
        for k in range(k0, k1 + 1):
            v, hint = _interp(s, k / fps, hint)
            keys.append((start_frame + k, v))
        before_reduction += len(keys)
        if tolerance > 0.0:
            keys = reduce_keys(keys, tolerance)
        if keys:
            tracks[target] = keys
            last_frame = max(last_frame, keys[-1][0])
    return BakePlan(fps, set_fps, start_frame, last_frame, tracks, before_reduction, used)


def _present_targets(mapper: Mapper, frame: FaceFrame) -> set:
    """Targets this frame really produced (not values held from earlier frames)."""
    values = mapper.sources(frame)
    present = {row.target for row in mapper.rows if row.source in values}
    present.update(mapper.points.targets(frame).keys())
    return present
