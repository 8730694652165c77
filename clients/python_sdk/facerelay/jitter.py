"""A small jitter buffer: smooth playback of frames on the capture clock.

Like Unreal Live Link's "smooth latest": frames are rendered at ``now - delay`` on the capture
clock (``delay`` ~ 1.5 frame periods by default), interpolating channels, points and the face box
linearly between the two frames around that time.  Network jitter (frames arriving in bursts)
then no longer shows as stutter, at the cost of ``delay`` seconds of latency.

The capture clock is mapped to the local clock by the smallest recent ``received - t_cap``
(the fastest delivery seen), so server and client clocks need not agree.
"""

from __future__ import annotations

import time
from bisect import bisect_left, insort
from collections import deque

from .frame import Channels, Frame, Point


def _key(f: tuple[int, int, Frame]) -> tuple[int, int]:
    return f[0], f[1]


def _lerp(a: float, b: float, w: float) -> float:
    return a + (b - a) * w


class JitterBuffer:
    """Buffer frames by capture time and sample an interpolated frame for any render time.

    ``delay``: seconds behind the newest capture time to render; None = ``1.5`` times the frame
    period estimated from the capture timestamps (median interval of the buffered frames).
    ``capacity``: frames kept (bounded memory).  Push frames with :meth:`push` (in any order: late
    ones are placed by ``t_cap``, duplicates ignored); read with :meth:`sample`.
    """

    def __init__(self, delay: float | None = None, *, periods: float = 1.5, capacity: int = 64,
                 offset_window: int = 120) -> None:
        if delay is not None and delay < 0:
            raise ValueError("delay must be >= 0")
        if capacity < 2:
            raise ValueError("capacity must be >= 2")
        self.fixed_delay = delay
        self.periods = periods
        self._frames: list[tuple[int, int, Frame]] = []  # (t_cap_us, seq, frame), sorted
        self.capacity = capacity
        self._offsets: deque[float] = deque(maxlen=offset_window)
        #: frames ignored because older than everything kept, or duplicates
        self.discarded = 0

    def __len__(self) -> int:
        return len(self._frames)

    def clear(self) -> None:
        self._frames.clear()
        self._offsets.clear()

    def push(self, frame: Frame) -> None:
        """Add a received frame."""
        key = (frame.t_cap_us, frame.seq)
        frames = self._frames
        if frames and (key[0] < frames[0][0] and len(frames) >= self.capacity):
            self.discarded += 1
            return
        i = bisect_left(frames, key, key=_key)
        if i < len(frames) and _key(frames[i]) == key:  # a duplicate, however old
            self.discarded += 1
            return
        insort(frames, (key[0], key[1], frame), lo=i, key=_key)
        if len(frames) > self.capacity:
            del frames[0]
        if frame.received:
            self._offsets.append(frame.received - frame.t_cap)

    def period(self) -> float | None:
        """The frame period estimated from buffered capture times (median interval), or None."""
        ts = [f[0] for f in self._frames[-16:]]
        gaps = sorted(b - a for a, b in zip(ts, ts[1:]) if b > a)
        if not gaps:
            return None
        return gaps[len(gaps) // 2] * 1e-6

    @property
    def delay(self) -> float:
        """The render delay in seconds now in use."""
        if self.fixed_delay is not None:
            return self.fixed_delay
        p = self.period()
        return 0.0 if p is None else self.periods * p

    def render_time(self, now: float | None = None) -> float | None:
        """The capture time (epoch seconds, server clock) to render at local wall time ``now``."""
        if not self._offsets:
            return None
        now = time.time() if now is None else now
        return now - min(self._offsets) - self.delay

    def sample(self, now: float | None = None, *, at: float | None = None) -> Frame | None:
        """The frame to show at local wall time ``now`` (default: now), or at capture time ``at``.

        Interpolates between the frames around the render time when both are tracking; holds the
        nearest frame otherwise (and the newest one past the end, the oldest before the start:
        no extrapolation).  None while the buffer is empty.
        """
        frames = self._frames
        if not frames:
            return None
        t = at if at is not None else self.render_time(now)
        if t is None:  # frames without receipt times: render relative to the newest capture time
            t = frames[-1][0] * 1e-6 - self.delay
        t_us = t * 1e6
        if t_us <= frames[0][0]:
            return frames[0][2]
        if t_us >= frames[-1][0]:
            return frames[-1][2]
        lo, hi = 0, len(frames) - 1
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if frames[mid][0] <= t_us:
                lo = mid
            else:
                hi = mid
        a, b = frames[lo][2], frames[hi][2]
        span = b.t_cap_us - a.t_cap_us
        w = 0.0 if span <= 0 else (t_us - a.t_cap_us) / span
        return interpolate(a, b, w)


def interpolate(a: Frame, b: Frame, w: float) -> Frame:
    """The frame a fraction ``w`` (0..1) of the way from ``a`` to ``b``.

    Only values present in both frames are interpolated; others come from the nearer frame.  When
    either frame is not tracking (or they come from different layouts), the nearer frame is returned.
    """
    near = a if w < 0.5 else b
    if a.state != "tracking" or b.state != "tracking" or a.layout is not b.layout:
        return near
    ch: dict[str, float | None] = {}
    for name, va in a.channels.items():
        vb = b.channels.get(name)
        ch[name] = _lerp(va, vb, w) if va is not None and vb is not None else near.channels.get(name)
    pts: dict[str, Point | None] = {}
    for name, pa in a.points.items():
        pb = b.points.get(name)
        if pa is not None and pb is not None:
            pts[name] = Point(_lerp(pa.x, pb.x, w), _lerp(pa.y, pb.y, w), _lerp(pa.conf, pb.conf, w),
                              pa.valid and pb.valid)
        else:
            pts[name] = near.points.get(name)
    face = near.face
    if a.face is not None and b.face is not None:
        face = (_lerp(a.face[0], b.face[0], w), _lerp(a.face[1], b.face[1], w),
                _lerp(a.face[2], b.face[2], w), _lerp(a.face[3], b.face[3], w))
    return Frame(
        stream=a.stream, seq=near.seq, t_cap_us=round(_lerp(a.t_cap_us, b.t_cap_us, w)),
        t_send_us=near.t_send_us, t=_lerp(a.t, b.t, w), state="tracking", mode=near.mode, size=near.size,
        face=face, conf=_lerp(a.conf, b.conf, w), points=pts, channels=Channels(ch), markers=near.markers,
        received=near.received, layout=a.layout, raw=None,
    )
