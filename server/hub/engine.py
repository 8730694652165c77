"""The tracker, run on ONE executor thread so the event loop never blocks on OpenCV.

Frames and control operations (set_option, calibrate_neutral, ...) go through the same
single worker, so the tracker is never used from two threads and needs no locks.

The tracker is built by a factory (``make_tracker_factory``): the tracking core's
``server.tracking.pipeline.Tracker`` by default, :class:`NullTracker` with ``--tracker none``,
or anything with the same methods in tests.
"""

from __future__ import annotations

import asyncio
import inspect
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Any, Callable, Protocol

import numpy as np

from server.tracking.result import TrackResult

if TYPE_CHECKING:
    from server.config import ServerSettings

log = logging.getLogger(__name__)


class TrackerLike(Protocol):
    def process(self, frame: np.ndarray, t: float) -> TrackResult: ...


TrackerFactory = Callable[[], TrackerLike]


class Unsupported(RuntimeError):
    """The tracker has no such operation."""


class NullTracker:
    """``--tracker none``: no tracking at all (frames carry state face_lost and no face).

    For measuring the server's own fan-out cost and for serving a source without a face.
    """

    def __init__(self, mode: str = "markerless") -> None:
        self.mode = mode

    def process(self, frame: np.ndarray, t: float) -> TrackResult:
        h, w = frame.shape[:2]
        return TrackResult(t=t, width=w, height=h, state="face_lost", mode=self.mode)

    def set_mode(self, mode: str) -> None:
        self.mode = mode

    def reset(self) -> None:
        pass


def make_tracker_factory(settings: "ServerSettings") -> tuple[TrackerFactory, str]:
    """(factory, description) for ``settings.tracker``; raises RuntimeError when unavailable."""
    if settings.tracker == "none":
        return (lambda: NullTracker(settings.mode)), "none"
    try:
        from server.tracking.pipeline import Tracker
        from server.tracking.config import TrackerConfig
    except ImportError as exc:
        missing = getattr(exc, "name", "") or ""
        if settings.tracker == "auto" and missing.startswith("server.tracking"):
            log.warning("the tracking pipeline is not installed (%s): serving WITHOUT tracking "
                        "(--tracker none)", exc)
            return (lambda: NullTracker(settings.mode)), "none (pipeline missing)"
        raise RuntimeError(f"the tracking pipeline cannot be loaded: {exc}") from exc
    # the marker profile is checked now, whatever the starting mode: a bad --markers found only by
    # the first switch to marker mode (a control request) could not be fixed without a restart
    from server.tracking.markers import ProfileError, load_profile
    try:
        load_profile(settings.markers)
    except ProfileError as exc:
        raise RuntimeError(f"--markers {settings.markers!r}: {exc}") from None

    def factory() -> TrackerLike:
        return Tracker(TrackerConfig(mode=settings.mode, markers=settings.markers))

    return factory, "pipeline"


class TrackingEngine:
    """Owns the tracker and its worker thread.

    ``lookahead`` N > 0 (``--lookahead``): results come N frames late, smoothed both ways
    (:class:`server.tracking.lookahead.LookaheadTracker` around a pipeline tracker; another
    tracker runs without it, with a warning).  :meth:`track` then returns the frames that are
    ready, each with the item it was pushed with, and :meth:`flush` the held-back ones."""

    def __init__(self, factory: TrackerFactory, lookahead: int = 0) -> None:
        self._factory = factory
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tracker")
        self.tracker: TrackerLike | None = None
        self.lookahead = lookahead
        self._ahead: Any | None = None  # the LookaheadTracker around ``tracker``, when on
        #: mean tracking time per frame (ms), exponentially smoothed
        self.track_ms = 0.0
        self.frames = 0
        self.errors = 0

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self.tracker = await loop.run_in_executor(self._executor, self._factory)
        if self.lookahead > 0:
            try:
                from server.tracking.lookahead import LookaheadTracker
                from server.tracking.pipeline import Tracker

                if not isinstance(self.tracker, Tracker):
                    raise ValueError(f"the {type(self.tracker).__name__} tracker has no two-way smoothing")
                self._ahead = LookaheadTracker(self.tracker, self.lookahead)
            except (ImportError, ValueError) as exc:  # no pipeline, another tracker, or no post-processor
                log.warning("look-ahead off: %s", exc)
                self.lookahead = 0

    def _timed(self, fn: Callable[..., Any], *args: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return fn(*args)
        finally:
            ms = (time.perf_counter() - t0) * 1000.0
            self.track_ms = ms if self.frames == 0 else self.track_ms + 0.05 * (ms - self.track_ms)
            self.frames += 1

    def _timed_process(self, image: np.ndarray, t: float) -> TrackResult:
        assert self.tracker is not None
        return self._timed(self.tracker.process, image, t)

    async def track(self, item: Any) -> list[tuple[Any, TrackResult]]:
        """Track the captured ``item`` (``.image``, ``.t``) on the worker thread: the (item,
        result) pairs ready now, oldest first (with a look-ahead, none for its first frames);
        exceptions propagate (the caller reports them)."""
        if self._ahead is None:
            return [(item, await self.process(item.image, item.t))]
        loop = asyncio.get_running_loop()
        try:
            return await loop.run_in_executor(self._executor, self._timed, self._ahead.push, item, item.image, item.t)
        except Exception:
            self.errors += 1
            raise

    @property
    def pending(self) -> int:
        """Frames tracked whose results a look-ahead still holds back."""
        return self._ahead.pending if self._ahead is not None else 0

    async def flush(self) -> list[tuple[Any, TrackResult]]:
        """The results a look-ahead still holds back, oldest first (the source ended or was lost)."""
        if self._ahead is None or not self._ahead.pending:
            return []
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._executor, self._ahead.flush)

    async def process(self, image: np.ndarray, t: float) -> TrackResult:
        """Track one frame on the worker thread; exceptions propagate (the caller reports them)."""
        loop = asyncio.get_running_loop()
        try:
            result = await loop.run_in_executor(self._executor, self._timed_process, image, t)
        except Exception:
            self.errors += 1
            raise
        if not isinstance(result, TrackResult):
            self.errors += 1
            raise TypeError(f"tracker returned {type(result).__name__}, not TrackResult")
        return result

    def supports(self, name: str) -> bool:
        return callable(getattr(self.tracker, name, None))

    def accepts_args(self, name: str) -> bool:
        method = getattr(self.tracker, name, None)
        if method is None:
            return False
        try:
            params = inspect.signature(method).parameters.values()
        except (TypeError, ValueError):
            return True
        return any(p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD, p.VAR_POSITIONAL) for p in params)

    async def call(self, name: str, *args: Any) -> Any:
        """Call ``tracker.name(*args)`` on the worker thread; Unsupported when it has no such method."""
        method = getattr(self.tracker, name, None)
        if not callable(method):
            raise Unsupported(f"the tracker ({type(self.tracker).__name__}) does not support {name}")
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._executor, lambda: method(*args))

    def run_in_worker(self, fn: Callable[[], Any]) -> "asyncio.Future[Any]":
        return asyncio.get_running_loop().run_in_executor(self._executor, fn)

    def shutdown(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)
