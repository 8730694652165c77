"""What offline tracking can do that a live stream cannot: look ahead.

:class:`OfflineRun` is ``python -m server track`` (unless ``--causal``), in two parts:

* **Post-processing both ways** (:class:`TwoWaySmoother`, every mode).  The live post-processor is
  causal, so its smoothing lags moving points and channels; offline a second one runs over the
  same raw results backwards in time and the two are averaged per frame: no lag.
* **Marker mode: the pupil prior primed** (:class:`PrimedMarkerRun`).  The
  :class:`~server.tracking.markers.pupil_prior.PupilPrior` learns, per stream, how the pupils
  relate to the brow markers (inter-pupil distance / brow span, the pupils' heights and places
  beside their brows) as running medians over its last ``history`` (300) consistent frames.  Live,
  those medians start empty and settle over the first seconds, so the early frames are
  constrained with whatever the detector gave then.  Offline, the prior first learns on the
  input's first ``PRIME_FRAMES`` frames, is rewound (learnt medians kept, per-frame state reset),
  and the whole input is then tracked with it from its first frame, learning on as live.  What
  is learnt is the detector's own, from that input.

Each frame is detected once: the first frames' detections (:meth:`Tracker.detect`, which never
depends on what :meth:`Tracker.finish` does) are kept while the prior learns on them, then
finished with the primed prior.  So priming costs the prior's update of at most 300 frames twice,
and the two-way smoothing one more post-processing per frame (about 0.4 ms), not a second
detection pass.

Frames in, results out: no files, no camera (the ``track`` command and the robustness bench feed it).
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import replace
from typing import Any

import numpy as np

from .config import TrackerConfig
from .markers.pupil_prior import HISTORY, PupilPrior
from .pipeline import FrameDetection, Tracker
from .processing.despike import despike_brows, despike_mouth
from .result import PointObs, TrackResult

log = logging.getLogger(__name__)


#: frames the prior is primed on: its window
PRIME_FRAMES = HISTORY


class PrimedMarkerRun:
    """Marker-mode tracking of one input with the pupil prior primed on its first frames.

    Construction reads and detects the first ``PRIME_FRAMES`` of ``frames`` ((t seconds, BGR frame
    or None)) and primes the prior on them (``on_frame(n)`` after each, for a progress bar);
    iterating yields ``(frame, readable, result)`` for every frame of the input, in order:
    ``frame`` is None for those first frames (they are not kept; ``readable`` says whether the
    input had one), the input's frame after them.  ``config`` is the tracking config (its marker
    profile spec is used unless ``profile``, a ready ``MarkerProfile``, is given).  ``primed`` is
    False when fewer than the prior's ``min_frames`` frames had both pupils and the brow markers:
    the run is then exactly a one-pass (live) one."""

    def __init__(self, frames: Iterable[tuple[float, np.ndarray | None]], config: TrackerConfig,
                 profile: Any | None = None, on_frame: Callable[[int], None] | None = None) -> None:
        self._frames = iter(frames)
        self.tracker = Tracker(config.model_copy(update={"mode": "markers"}))
        if profile is not None:
            self.tracker.set_marker_profile(profile)
        self.prior = PupilPrior()
        self._head: list[tuple[FrameDetection, bool]] = []
        for n, (t, frame) in enumerate(self._frames, start=1):
            d = self.tracker.detect(frame, t)
            if d.markers is not None and d.pupils:
                self.prior.update(d.pupils, d.markers.points)  # what finish() would have learnt
            self._head.append((d, frame is not None))
            if on_frame is not None:
                on_frame(n)
            if n >= PRIME_FRAMES:
                break
        #: frames read and detected by the constructor (finished when iterating)
        self.head_frames = len(self._head)
        self.primed = self.prior.state() is not None
        if self.primed:
            self.prior.rewind()
        else:
            self.prior = PupilPrior()  # too little to learn from: track as live
        self.tracker.set_marker_prior(self.prior)

    def __iter__(self) -> Iterator[tuple[np.ndarray | None, bool, TrackResult]]:
        head, self._head = self._head, []
        for d, readable in head:
            yield None, readable, self.tracker.finish(d)
        for t, frame in self._frames:
            yield frame, frame is not None, self.tracker.process(frame, t)


def prime_marker_prior(frames: Iterable[tuple[float, np.ndarray | None]], config: TrackerConfig,
                       profile: Any | None = None) -> PupilPrior | None:
    """A marker pupil prior primed on the first ``PRIME_FRAMES`` of ``frames`` (the rest is not
    read) and rewound, for a tracker of the same input (``Tracker.set_marker_prior``); None when
    too few frames had both pupils and the brow markers."""
    run = PrimedMarkerRun(frames, config.model_copy(update={"postprocess": False}), profile)
    return run.prior if run.primed else None


# -- zero-lag post-processing -----------------------------------------------------------------

#: frames emitted per backward run, and the frames beyond them the backward run starts from (4 s
#: at 30 fps: the two-way runs' slowest rest cut-off, the eye corners' 0.5 Hz x 0.25, has a time
#: constant of 1.3 s, so a backward run settles over about three of them; the fixation's holds
#: are < 1 s)
SMOOTH_CHUNK, SMOOTH_MARGIN = 300, 120


class TwoWaySmoother:
    """Post-processing without lag, for offline tracking: the mean of a forward and a backward run.

    The live post-processor (:class:`~server.tracking.processing.PostProcessor`: fixation,
    head-motion-compensated One-Euro smoothing, channels) is causal, so its smoothing lags moving
    points and channels.  Offline the future is known: a second post-processor runs over the same
    raw results backwards in time (timestamps negated), lagging the other way, and the two outputs
    are averaged per frame: a point's position, every channel (points and channels of the forward
    run where only it has them, of the backward run where only that one does), a point measured
    in only one of them is not ``valid``; everything else (face box, markers, state, timings) is the
    forward run's.  A point held over a dropout is then the mean of the last value before it and
    the first after it.

    Before either run, a marker-less mouth or brow point that the detector got wrong for a single
    frame is taken out (:mod:`~server.tracking.processing.despike`: the median of the mouth's
    shape, and of the brows' offsets from the pupils, over the frame and its two neighbours;
    ``ProcessingConfig.mouth_despike`` / ``brow_despike``).  So
    the forward run processes each raw result when the next one has come, and a backward run
    that starts at the newest result takes that one as it is (it lies in the margin).

    Streaming: :meth:`push` takes each raw result (``postprocess=False`` tracking, or
    :meth:`Tracker.finish_raw`) with a tag and returns the (tag, result) pairs that are ready,
    oldest first; :meth:`flush` returns the rest.  The backward run restarts every ``chunk`` frames
    from ``margin`` frames further on (the margin settles it), so memory stays at chunk + margin
    raw results and the backward run costs (chunk + margin) / chunk of the forward one.  With
    ``chunk`` 1 it is a fixed-lag smoother: each result comes ``margin`` frames late
    (:class:`~server.tracking.lookahead.LookaheadTracker`, the live server's ``--lookahead``).

    ``forward``: the forward post-processor (default: a new one from ``config``), e.g. a live
    tracker's own, so that its options and neutral (``set_option``, ``calibrate_neutral``) are
    the ones used; each backward run starts from a copy of its options and neutral.  Both runs
    are marked ``two_way`` (``PostProcessor.two_way``): their rest cut-offs are scaled by
    ``two_way_cutoff_scale`` (their mean has no lag, so it can smooth more than a causal run) and
    ``blink_gaze`` is off (a blink's held pupils are filled from both sides here)."""

    def __init__(self, config: TrackerConfig, chunk: int = SMOOTH_CHUNK, margin: int = SMOOTH_MARGIN,
                 forward: Any | None = None) -> None:
        from .pipeline import _post_processor

        if chunk < 1 or margin < 0:
            raise ValueError("chunk must be >= 1 and margin >= 0")
        self._forward = forward if forward is not None else _post_processor(
            config.model_copy(update={"postprocess": True}))
        if self._forward is None:
            raise RuntimeError("the post-processor is not available")
        # both runs smooth as one half of a two-way pair: lower rest cut-offs (no lag to trade
        # against noise), a blink's held pupils filled from both sides (docs/tracking.md)
        self._forward.two_way = True
        self.chunk, self.margin = chunk, margin
        #: [tag, raw, despiked raw, forward result]: the last two are None until the next raw
        #: result has come (the despike looks one frame ahead) or the buffer is emitted
        self._buf: list[list[Any]] = []
        self._recent: deque[TrackResult] = deque(maxlen=3)  # the last raw results (despike's window)

    def __len__(self) -> int:
        """Raw results pushed and not yet returned."""
        return len(self._buf)

    def _backward(self) -> Any:
        """A fresh post-processor with the forward one's current options and neutral."""
        fwd = self._forward
        back = type(fwd)(fwd.config)
        back.two_way = True
        back.neutral = None if fwd.neutral is None else replace(fwd.neutral)
        return back

    def push(self, tag: Any, raw: TrackResult) -> list[tuple[Any, TrackResult]]:
        self._recent.append(raw)
        self._buf.append([tag, raw, None, None])
        if len(self._buf) >= 2:
            # the previous frame's neighbours are known now: despike it, run it forward
            prev = self._recent[-3] if len(self._recent) == 3 else None
            self._finish(self._buf[-2], prev, raw)
        if len(self._buf) >= self.chunk + self.margin:
            return self._emit(self.chunk)
        return []

    def flush(self) -> list[tuple[Any, TrackResult]]:
        """Every held-back result; the next pushed result starts a new stream (no despike across)."""
        out = self._emit(len(self._buf))
        self._recent.clear()
        return out

    def _finish(self, entry: list[Any], prev: TrackResult | None, nxt: TrackResult | None) -> None:
        """``entry``'s despiked raw result (``mouth_despike`` / ``brow_despike``) and its forward result."""
        raw = entry[1]
        c = self._forward.config
        clean = raw
        if c.smoothing != "none":
            if c.mouth_despike:
                clean = despike_mouth(prev, clean, nxt)
            if c.brow_despike:
                clean = despike_brows(prev, clean, nxt)
        try:
            fwd = self._forward.process(clean)
        except Exception:  # noqa: BLE001 - as Tracker.post_process: a processing bug must not stop tracking
            log.exception("post-processing failed on a %s frame; keeping the raw result", raw.state)
            fwd = clean
        entry[2], entry[3] = clean, fwd

    def _emit(self, n: int) -> list[tuple[Any, TrackResult]]:
        if n == len(self._buf) and self._buf and self._buf[-1][3] is None:
            # the newest frame goes too (a flush, or no margin): no next frame to despike it with
            prev = self._recent[-2] if len(self._recent) >= 2 else None
            self._finish(self._buf[-1], prev, None)
        backward = self._backward()
        out: list[tuple[Any, TrackResult]] = [None] * n  # type: ignore[list-item]
        for k in range(len(self._buf) - 1, -1, -1):
            tag, orig, raw, fwd = self._buf[k]
            if raw is None:  # the newest, still waiting for its next frame: in the margin, as it is
                raw = orig
            try:
                back = backward.process(replace(raw, t=-raw.t))
            except Exception:  # noqa: BLE001 - the forward results of the rest, the buffer still trimmed
                log.exception("backward post-processing failed; the forward results stand for %d frames",
                              min(k + 1, n))
                for j in range(min(k + 1, n)):
                    out[j] = (self._buf[j][0], self._buf[j][3])
                break
            if k < n:
                res = _mean_result(fwd, back)
                if raw.mask is not None:  # marker mode's mask (the post-processors build new results)
                    res.mask, res.mask_roi = raw.mask, raw.mask_roi
                out[k] = (tag, res)
        del self._buf[:n]
        return out


def _mean_result(fwd: TrackResult, back: TrackResult) -> TrackResult:
    """``fwd`` with its points and channels averaged with ``back``'s (see :class:`TwoWaySmoother`)."""
    points: dict[str, PointObs] = {}
    # (in the forward result's order, then the backward-only names: a set's order changes per process)
    for name in [*fwd.points, *(n for n in back.points if n not in fwd.points)]:
        a, b = fwd.points.get(name), back.points.get(name)
        if a is not None and b is not None:
            points[name] = PointObs(0.5 * (a.x + b.x), 0.5 * (a.y + b.y), min(a.conf, b.conf), a.valid and b.valid)
        else:
            p = a if a is not None else b
            points[name] = PointObs(p.x, p.y, p.conf, False)  # type: ignore[union-attr]
    channels: dict[str, float | None] = {}
    for name in [*fwd.channels, *(n for n in back.channels if n not in fwd.channels)]:
        a, b = fwd.channels.get(name), back.channels.get(name)
        channels[name] = 0.5 * (a + b) if a is not None and b is not None else (a if a is not None else b)
    return replace(fwd, points=points, channels=channels)


# -- the whole offline run ----------------------------------------------------------------------

class OfflineRun:
    """Offline tracking of one input: what ``python -m server track`` does unless ``--causal``.

    ``frames``: (tag, t seconds, BGR frame or None) in order (the tag, e.g. the frame index, comes
    back with its result).  Marker mode primes the pupil prior on the first ``PRIME_FRAMES``
    (:class:`PrimedMarkerRun`, read by the constructor; ``on_frame(n)`` after each); every mode's
    post-processing runs both ways (:class:`TwoWaySmoother`).  Iterating yields
    ``(tag, readable, result)`` for every frame, in order, in chunks (the frames themselves are
    not kept).  ``primed`` says whether the prior was primed; ``tracker`` is the detecting
    tracker (no post-processor: its ``dropped`` counts are the detectors')."""

    def __init__(self, frames: Iterable[tuple[Any, float, np.ndarray | None]], config: TrackerConfig,
                 profile: Any | None = None, on_frame: Callable[[int], None] | None = None) -> None:
        self._tags: deque[tuple[Any, bool]] = deque()
        source = iter(frames)

        def untagged() -> Iterator[tuple[float, np.ndarray | None]]:
            for tag, t, frame in source:
                self._tags.append((tag, frame is not None))
                yield t, frame

        raw_cfg = config.model_copy(update={"postprocess": False})
        self.primed = False
        self.head_frames = 0  # frames the constructor read (marker mode's priming)
        if config.mode == "markers":
            run = PrimedMarkerRun(untagged(), raw_cfg, profile, on_frame)
            self.tracker, self.primed, self.head_frames = run.tracker, run.primed, run.head_frames
            self._raw: Iterator[TrackResult] = (result for _frame, _readable, result in run)
        else:
            self.tracker = Tracker(raw_cfg)
            if profile is not None:
                self.tracker.set_marker_profile(profile)
            self._raw = (self.tracker.process(frame, t) for t, frame in untagged())
        self._smoother = TwoWaySmoother(config)

    def __iter__(self) -> Iterator[tuple[Any, bool, TrackResult]]:
        for raw in self._raw:
            raw.mask = None  # the live preview's; not kept over the smoother's window
            for (tag, readable), result in self._smoother.push(self._tags.popleft(), raw):
                yield tag, readable, result
        for (tag, readable), result in self._smoother.flush():
            yield tag, readable, result
