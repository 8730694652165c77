"""The bake plan: recorded frames -> keys (document frame, value) per target, as plain data.

Frames are placed on a timeline by their capture times (``t_cap``, µs; or the source time ``t``)
relative to the first recorded frame.  Capture times are the server's wall clock, which loops and
source restarts do not reset, so frames are ordered by them.  Source time follows the recording
order instead: where ``t`` goes backwards (a looping replay, ``serve --loop`` / ``replay --loop``,
or a source or server restart), the later frames continue the timeline after the earlier ones --
each such segment is shifted to start one source frame interval (the median step of ``t``) after the
previous segment's end -- and ``BakePlan.discontinuities`` counts the jumps joined that way.  A
recording whose ``t`` never goes backwards is placed exactly as before.

The mapping runs over the frames in order with a fresh
:class:`~facerelay_c4d_core.mapping.Mapper` (so smoothing matches what was seen live), then each
target's samples are resampled by linear interpolation at every document frame from the first to
the last sample (the nearest document frames: ``FRAME_SLACK``), except across a gap in them (the
face lost, frames lost, a server outage: ``HOLD_GAP``), which holds the value before it, as live
playback does, and steps to the next over one source frame interval.  Optional key reduction
(Ramer-Douglas-Peucker within ``tolerance``) drops keys that linear interpolation between the kept
ones reproduces; baked keys are meant to be linear.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

from .calibration import Calibration
from .frames import FaceFrame
from .mapping import Mapper, MappingRow, PointsConfig, Target
from .seqnum import seq_diff

log = logging.getLogger("facerelay_c4d")

Key = Tuple[int, float]
#: the first / last document frame of a track is the one nearest its first / last sample (half a
#: frame either way): with 0.01, a last capture time a millisecond early lost the recording's final
#: pose (QA: 121 frames baked to 120 keys, over both transports)
FRAME_SLACK = 0.5
#: a gap between a target's samples longer than this many source frame intervals (the face lost,
#: frames lost, a server outage) holds the value before it until one interval before its end, as live
#: playback holds; interpolated across, it drew motion that never happened (QA: a 2 s face loss
#: between mouth_open 0 and 1 baked as a ramp through 0.5, a 10 s outage as a 10 s ramp)
HOLD_GAP = 1.5


@dataclass(frozen=True)
class BakePlan:
    fps: int  # the rate the keys are placed at (document fps, or the matched one)
    set_document_fps: Optional[int]  # set the document to this rate first (match fps), or None
    first_frame: int
    last_frame: int
    tracks: Dict[Target, List[Key]]
    keys_before_reduction: int
    frames_used: int
    #: times source time ``t`` went backwards in the recording (loops, restarts), joined end to end
    discontinuities: int = 0
    #: gaps in the tracked frames (face lost, frames lost, outages) held at the value before them
    held_gaps: int = 0

    @property
    def key_count(self) -> int:
        return sum(len(k) for k in self.tracks.values())


def measured_fps(frames: Sequence[FaceFrame], time_source: str = "t_cap") -> float:
    """The recording's source frame rate.

    Frames carry ``seq`` (+1 per server frame), so ``seq`` span / time span counts the frames the
    server produced even where some were lost or arrived with jitter; the median interval is the
    fallback when the sequence numbers do not increase (e.g. mixed sessions).
    """
    return _rate([f.seq for f in frames], [_time(f, time_source) for f in frames])


def _rate(seqs: Sequence[int], times: Sequence[float]) -> float:
    if len(times) >= 2 and times[-1] > times[0]:
        steps = [seq_diff(b, a) for a, b in zip(seqs, seqs[1:])]
        if all(s > 0 for s in steps):
            return sum(steps) / (times[-1] - times[0])
    step = _median_step(times)
    return 0.0 if step is None else 1.0 / step


def _median_step(times: Sequence[float]) -> Optional[float]:
    """The median positive step between consecutive ``times`` (the source's frame interval), or None."""
    steps = sorted(b - a for a, b in zip(times, times[1:]) if b > a)
    return steps[len(steps) // 2] if steps else None


def _time(frame: FaceFrame, time_source: str) -> float:
    return frame.t if time_source == "t" else frame.t_cap * 1e-6


def _timeline(frames: Sequence[FaceFrame], time_source: str,
              fallback_interval: float) -> Tuple[List[FaceFrame], List[float], int]:
    """(frames in timeline order, their times in s, discontinuities joined); see the module doc."""
    if time_source != "t":
        ordered = sorted(frames, key=lambda f: _time(f, time_source))
        return ordered, [_time(f, time_source) for f in ordered], 0
    ordered = list(frames)  # the recording's order (the receiver records frames as it accepts them)
    raw = [f.t for f in ordered]
    step = _median_step(raw)
    interval = fallback_interval if step is None else step
    times: List[float] = []
    offset = 0.0
    jumps = 0
    for i, t in enumerate(raw):
        if i and t < raw[i - 1]:  # source time went backwards: continue after the previous segment
            jumps += 1
            offset = times[-1] + interval - t
        times.append(t + offset if jumps else t)
    if jumps:
        log.info("facerelay: bake: source time went backwards %d time(s); segments joined end to end", jumps)
    return ordered, times, jumps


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
    """Plan the keys for ``frames`` (a recording, in the order it was recorded)."""
    if doc_fps <= 0:
        raise ValueError("document fps must be positive")
    if time_source not in ("t_cap", "t"):
        raise ValueError("time_source is 't_cap' or 't'")
    ordered, times, jumps = _timeline(frames, time_source, 1.0 / doc_fps)
    fps = int(doc_fps)
    set_fps: Optional[int] = None
    if match_fps and len(ordered) >= 2:
        rate = int(round(_rate([f.seq for f in ordered], times)))
        if rate > 0:
            fps = rate
            set_fps = rate
    if not ordered:
        return BakePlan(fps, set_fps, start_frame, start_frame, {}, 0, 0)
    t0 = times[0]
    step = _median_step(times)
    interval = 1.0 / doc_fps if step is None else step  # the source's frame interval
    mapper = Mapper(rows, calibration, points)
    samples: Dict[Target, List[Tuple[float, float]]] = {}
    used = 0
    held_gaps = 0
    last_tracked: Optional[float] = None
    for f, tf in zip(ordered, times):
        if not f.tracking:
            continue
        used += 1
        if last_tracked is not None and tf - last_tracked > HOLD_GAP * interval:
            held_gaps += 1
        last_tracked = tf
        t = tf - t0
        values = mapper.evaluate(f)
        present = _present_targets(mapper, f)
        for target, v in values.items():
            if target in present:
                samples.setdefault(target, []).append((t, v))
    tracks: Dict[Target, List[Key]] = {}
    before_reduction = 0
    last_frame = start_frame
    for target, s in samples.items():
        s = _hold_gaps(s, interval)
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
    return BakePlan(fps, set_fps, start_frame, last_frame, tracks, before_reduction, used, jumps, held_gaps)


def _hold_gaps(samples: List[Tuple[float, float]], interval: float) -> List[Tuple[float, float]]:
    """``samples`` with each gap longer than HOLD_GAP intervals held: a sample with the value
    before the gap one interval before its end (live playback holds the last values meanwhile)."""
    out = samples[:1]
    for (ta, va), (tb, vb) in zip(samples, samples[1:]):
        if tb - ta > HOLD_GAP * interval:
            out.append((tb - interval, va))
        out.append((tb, vb))
    return out


def _present_targets(mapper: Mapper, frame: FaceFrame) -> set:
    """Targets this frame really produced (not values held from earlier frames)."""
    values = mapper.sources(frame)
    present = {row.target for row in mapper.rows if row.source in values}
    present.update(mapper.points.targets(frame).keys())
    return present
