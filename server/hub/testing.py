"""Test utilities for the live server: a fake tracker and an in-process server on free ports.

Used by tests/test_server_*.py and the benchmarks; other test suites (e.g. the preview page's
browser test) may use them too::

    async with running_server(source=FakeSource(), tracker=FakeTracker()) as server:
        url = f"ws://127.0.0.1:{server.ws_port}/"
"""

from __future__ import annotations

import contextlib
import threading
from typing import Any, AsyncIterator

import numpy as np

from protocol.names import CHANNEL_NAMES, POINT_NAMES
from server.tracking.result import PointObs, TrackResult


class FakeTracker:
    """Deterministic tracker: a face every frame; ``mouth_open`` = (grey level / 255).

    ``fail_on``: frame numbers (counting calls) whose ``process`` raises; ``calls`` records
    control calls as (name, args) for idempotency tests.  ``delay`` sleeps per frame (a slow
    tracker).
    """

    def __init__(self, fail_on: set[int] | None = None, delay: float = 0.0) -> None:
        self.fail_on = set(fail_on or ())
        self.delay = delay
        self.frames = 0
        self.mode = "markerless"
        self.options: dict[str, Any] = {}
        self.calls: list[tuple[str, tuple[Any, ...]]] = []
        self._lock = threading.Lock()

    def process(self, frame: np.ndarray, t: float) -> TrackResult:
        n = self.frames
        self.frames += 1
        if self.delay:
            import time

            time.sleep(self.delay)
        if n in self.fail_on:
            raise RuntimeError(f"fake tracker failure on frame {n}")
        h, w = frame.shape[:2]
        level = float(frame[0, 0, 0]) / 255.0
        points = {name: PointObs(w * (0.3 + 0.02 * i), h * 0.5, 0.9, True) for i, name in enumerate(POINT_NAMES)}
        channels: dict[str, float | None] = {name: 0.0 for name in CHANNEL_NAMES}
        channels["mouth_open"] = level
        channels["head_scale"] = 1.0
        return TrackResult(t=t, width=w, height=h, face=(w * 0.25, h * 0.2, w * 0.5, h * 0.6),
                           points=points, channels=channels, state="tracking", mode=self.mode)

    def _record(self, name: str, *args: Any) -> None:
        with self._lock:
            self.calls.append((name, args))

    def set_option(self, name: str, value: Any) -> Any:
        self._record("set_option", name, value)
        if name == "smoothing" and value not in ("one_euro", "buffer", "none"):
            raise ValueError(f"smoothing must be one_euro, buffer or none, got {value!r}")
        self.options[name] = value
        return value

    def calibrate_neutral(self, frames: int = 15) -> None:
        self._record("calibrate_neutral", frames)
        self.calibration = {"state": "calibrating", "frames": 0, "of": frames}  # (as the pipeline's)

    def set_mode(self, mode: str) -> None:
        self._record("set_mode", mode)
        self.mode = mode

    def set_marker_profile(self, profile: Any) -> None:
        self._record("set_marker_profile", profile)

    def reset(self) -> None:
        self._record("reset")


class FakeRecorder:
    """An in-memory Recorder (server.hub.recorder protocol)."""

    def __init__(self) -> None:
        self.recording = False
        self.frames: list[bytes] = []
        self.takes = 0

    def start(self, name: str | None = None) -> str:
        from server.hub.recorder import RecorderError

        if self.recording:
            raise RecorderError("already recording")
        self.recording = True
        self.takes += 1
        self.frames = []
        return name or f"take{self.takes}"

    def stop(self) -> dict[str, Any]:
        from server.hub.recorder import RecorderError

        if not self.recording:
            raise RecorderError("not recording")
        self.recording = False
        return {"take": f"take{self.takes}", "frames": len(self.frames)}

    def write(self, frame_bytes: bytes, frame: Any = None) -> None:
        self.frames.append(frame_bytes)

    def close(self) -> None:
        self.recording = False


@contextlib.asynccontextmanager
async def running_server(*, source: Any = None, tracker: Any = None, recorder: Any = None,
                         **overrides: Any) -> AsyncIterator[Any]:
    """An in-process server on free loopback ports (settings ``overrides`` by field name).

    ``source`` is a Source object or a ``--source`` spec string; ``tracker`` an object with the
    tracker's methods (default: the settings' ``tracker``).
    """
    from server.app import Server
    from server.config import load_settings

    base: dict[str, Any] = {"source": "synthetic", "ws_port": 0, "udp_port": 0, "status_interval": 0}
    base.update(overrides)
    if isinstance(source, str):  # a --source spec rather than a Source object
        base["source"], source = source, None
    settings = load_settings(base)
    kwargs: dict[str, Any] = {}
    if source is not None:
        kwargs["source"] = source
    if tracker is not None:
        kwargs["tracker_factory"] = (lambda: tracker)
    if recorder is not None:
        kwargs["recorder"] = recorder
    server = Server(settings, **kwargs)
    try:
        await server.start()
        yield server
    finally:
        await server.stop()
