"""Sources, the capture thread (newest frame, back-off, end/loop) and the source registry."""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import msgpack
import numpy as np
import pytest
import websockets

from server.capture import Captured, CaptureThread, LatestSlot
from server.config import load_settings
from server.hub.testing import FakeTracker, running_server
from server.sources.base import SourceError
from server.sources.fake import FakeSource
from server.sources.folder import FolderSource
from server.sources.registry import make_source, register_source_scheme
from server.sources.video import VideoSource

pytestmark = pytest.mark.timeout(60)


class Recorder:
    """Collects capture-thread callbacks."""

    def __init__(self) -> None:
        self.states: list[tuple[str, str]] = []
        self.frames = 0
        self.lock = threading.RLock()

    def on_state(self, state: str, text: str) -> None:
        with self.lock:
            self.states.append((state, text))

    def on_frame(self) -> None:
        with self.lock:
            self.frames += 1

    def wait(self, pred: Any, timeout: float = 5.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if pred(self):
                    return
            time.sleep(0.01)
        raise AssertionError(f"condition not reached; states={self.states} frames={self.frames}")

    def names(self) -> list[str]:
        with self.lock:
            return [s for s, _ in self.states]


def test_latest_slot_keeps_newest_and_counts_drops() -> None:
    slot = LatestSlot()
    img = np.zeros((2, 2, 3), np.uint8)
    for i in range(5):
        slot.put(Captured(img, i, i, i))
    item = slot.take()
    assert item is not None and item.index == 4
    assert slot.dropped == 4 and slot.take() is None


def test_slow_consumer_gets_newest_frames() -> None:
    rec = Recorder()
    cap = CaptureThread(FakeSource(fps=200), on_frame=rec.on_frame, on_state=rec.on_state)
    cap.start()
    try:
        taken = []
        for _ in range(5):
            time.sleep(0.05)  # a slow tracker
            item = cap.slot.take()
            if item is not None:
                taken.append(item.index)
        assert len(taken) >= 3
        assert all(b - a > 1 for a, b in zip(taken, taken[1:]))  # it skipped stale frames
        assert cap.dropped > 0
    finally:
        cap.stop()
        cap.join(2)
    assert not cap.is_alive()


def test_camera_that_vanishes_is_reopened_with_backoff() -> None:
    rec = Recorder()
    src = FakeSource(fps=100)
    cap = CaptureThread(src, on_frame=rec.on_frame, on_state=rec.on_state, retry_min=0.02, retry_max=0.1)
    cap.start()
    try:
        rec.wait(lambda r: r.frames > 5)
        src.vanish()
        rec.wait(lambda r: "source_lost" in r.names())
        rec.wait(lambda r: r.names().count("searching") >= 3)  # retries while gone
        assert src.open_failures >= 2
        frames_then = rec.frames
        src.restore()
        rec.wait(lambda r: r.frames > frames_then + 5)
        assert rec.names()[-1] == "ok"
        assert src.opened >= 2
    finally:
        cap.stop()
        cap.join(2)


def test_source_that_throws_is_reported_and_retried() -> None:
    rec = Recorder()
    src = FakeSource(fps=200, raise_on={3})
    cap = CaptureThread(src, on_frame=rec.on_frame, on_state=rec.on_state, retry_min=0.01)
    cap.start()
    try:
        rec.wait(lambda r: r.frames > 10)
        lost = [t for s, t in rec.states if s == "source_lost"]
        assert lost and "fake failure at frame 3" in lost[0]
    finally:
        cap.stop()
        cap.join(2)


def test_file_source_ends_or_loops_with_monotonic_time() -> None:
    rec = Recorder()
    cap = CaptureThread(FakeSource(fps=1000, n_frames=5, live=False), on_frame=rec.on_frame,
                        on_state=rec.on_state, realtime=False)
    cap.start()
    rec.wait(lambda r: "source_ended" in r.names())
    cap.stop()
    cap.join(2)
    assert cap.captured == 5

    times: list[float] = []
    src = FakeSource(fps=1000, n_frames=5, live=False)
    holder: dict[str, CaptureThread] = {}

    def on_frame() -> None:
        item = holder["cap"].slot.take()
        if item is not None:
            times.append(item.t)

    cap = CaptureThread(src, on_frame=on_frame, on_state=rec.on_state, loop=True, realtime=False)
    holder["cap"] = cap
    cap.start()
    deadline = time.monotonic() + 5
    while len(times) < 14 and time.monotonic() < deadline:
        time.sleep(0.01)
    cap.stop()
    cap.join(2)
    assert len(times) >= 14
    assert all(b > a for a, b in zip(times, times[1:]))  # t keeps growing across loops
    assert times[5] == pytest.approx(0.005)


def test_realtime_paces_file_sources() -> None:
    """The capture thread waits each frame's due time (recorded, not slept: no wall-clock asserts)."""
    rec = Recorder()
    cap = CaptureThread(FakeSource(fps=50, n_frames=10, live=False), on_frame=rec.on_frame,
                        on_state=rec.on_state, realtime=True)
    waits: list[float] = []
    real_event = cap._stop_event

    class RecordingEvent:
        def wait(self, timeout: float | None = None) -> bool:
            if timeout is None:  # the end of the source: idle until stopped
                return real_event.wait()
            waits.append(timeout)
            return False

        def is_set(self) -> bool:
            return real_event.is_set()

        def set(self) -> None:
            real_event.set()

    cap._stop_event = RecordingEvent()  # type: ignore[assignment]
    cap.start()
    rec.wait(lambda r: "source_ended" in r.names())
    cap.stop()
    cap.join(2)
    # frame i is due i/50 s after frame 0; the thread did not advance real time while "waiting",
    # so each recorded wait is the whole offset of that frame from the first one
    assert len(waits) == 9
    for i, w in enumerate(waits, start=1):
        assert w == pytest.approx(i / 50, abs=0.01)

    # --no-realtime: no waiting at all
    waits.clear()
    cap = CaptureThread(FakeSource(fps=50, n_frames=10, live=False), on_frame=rec.on_frame,
                        on_state=rec.on_state, realtime=False)
    real_event = cap._stop_event
    cap._stop_event = RecordingEvent()  # type: ignore[assignment]
    rec.states.clear()
    cap.start()
    rec.wait(lambda r: "source_ended" in r.names())
    cap.stop()
    cap.join(2)
    assert waits == []


def test_video_and_folder_sources(tmp_path: Path) -> None:
    frames = [np.full((48, 64, 3), 20 * i, np.uint8) for i in range(6)]
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(folder / f"{i:03d}.png"), f)
    (folder / "zzz.png").write_bytes(b"not an image")
    src = FolderSource(folder, fps=10)
    src.open()
    got = []
    while (fr := src.read()) is not None:
        got.append(fr)
    assert len(got) == 6 and src.skipped == 1
    assert [g.t for g in got] == pytest.approx([i / 10 for i in range(6)])
    assert int(got[3].image[0, 0, 0]) == 60

    video = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    assert vw.isOpened()
    for f in frames:
        vw.write(f)
    vw.release()
    src = VideoSource(video)
    src.open()
    n = 0
    while src.read() is not None:
        n += 1
    assert n == 6 and src.fps == pytest.approx(25.0)
    assert src.rewind() and src.read() is not None

    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SourceError, match="holds no images"):
        FolderSource(empty).open()


def test_registry_specs(tmp_path: Path) -> None:
    settings = load_settings({"source": "synthetic"})
    assert make_source("synthetic", settings).description.startswith("synthetic")
    assert make_source("camera:3", settings).description == "camera:3"
    assert make_source("/dev/video7", settings).description == "camera:/dev/video7"
    assert isinstance(make_source(str(tmp_path), settings), FolderSource)
    with pytest.raises(SourceError, match="unknown source scheme"):
        make_source("warp:9", settings)
    with pytest.raises(SourceError, match="not a camera"):
        make_source(str(tmp_path / "missing.mp4"), settings)
    register_source_scheme("fakecam", lambda arg, s: FakeSource(description=f"fakecam:{arg}"))
    assert make_source("fakecam:xyz", settings).description == "fakecam:xyz"


def test_clients_stay_connected_through_source_loss() -> None:
    """End to end: a camera vanishes; the client sees source_lost/searching, then frames again."""
    async def main() -> None:
        src = FakeSource(fps=60)
        async with running_server(source=src, tracker=FakeTracker(), camera_retry_max=0.2) as server:
            ws = await websockets.connect(f"ws://127.0.0.1:{server.ws_port}/", close_timeout=0.5)
            await ws.recv()
            await ws.send(msgpack.packb({"v": [1, 0], "type": "subscribe", "client": "t"}))
            seen: list[str] = []

            async def until(pred: Any) -> dict[str, Any]:
                while True:
                    m = msgpack.unpackb(await asyncio.wait_for(ws.recv(), 5))
                    if m["type"] == "state":
                        seen.append(m["state"])
                    if pred(m):
                        return m

            await until(lambda m: m["type"] == "frame")
            src.vanish()
            await until(lambda m: m["type"] == "state" and m["state"] == "source_lost")
            await until(lambda m: m["type"] == "state" and m["state"] == "searching")
            src.restore()
            f = await until(lambda m: m["type"] == "frame" and m["state"] == "tracking")
            st = await until(lambda m: m["type"] == "state")
            assert st["state"] == "tracking" and f["seq"] > 0
            assert "source_lost" in seen and "searching" in seen
            await ws.close()
    asyncio.run(main())


class PretrackedSource(FakeSource):
    """A replay-like source: each read carries a recorded protocol Frame (pretracked = True)."""

    pretracked = True

    def read(self) -> Any:
        from dataclasses import dataclass

        from protocol.messages import Frame

        base = super().read()
        if base is None:
            return None

        @dataclass
        class Replayed:
            image: Any
            t: float
            frame: Frame

        i = int(round(base.t * self.fps))
        frame = Frame(seq=1000 + i, t_cap=1, t_send=1, t=base.t, state="tracking", size=(160, 120),
                      face=(10.0, 20.0, 30.0, 40.0), conf=0.75, points=[(1.0 * i, 2.0, 0.5, False)] + [None] * 17,
                      channels=[0.25] + [None] * 10)
        return Replayed(base.image, base.t, frame)


def test_pretracked_source_is_broadcast_without_tracking() -> None:
    async def main() -> None:
        tracker = FakeTracker()
        async with running_server(source=PretrackedSource(fps=60), tracker=tracker) as server:
            ws = await websockets.connect(f"ws://127.0.0.1:{server.ws_port}/", close_timeout=0.5)
            await ws.recv()
            await ws.send(msgpack.packb({"v": [1, 0], "type": "subscribe", "client": "t"}))
            frames = []
            while len(frames) < 5:
                m = msgpack.unpackb(await asyncio.wait_for(ws.recv(), 5))
                if m["type"] == "frame":
                    frames.append(m)
            f = frames[-1]
            assert f["face"] == [10.0, 20.0, 30.0, 40.0] and f["conf"] == 0.75
            assert f["points"][0][1:] == [2.0, 0.5, False] and f["points"][1] is None
            assert f["channels"][0] == 0.25 and f["channels"][1] is None
            assert f["seq"] < 1000 and f["t_cap"] > 1  # fresh seq / t_cap from this server
            assert f["points"][0][0] == pytest.approx(f["t"] * 60)
            assert tracker.frames == 0  # the tracker never ran
            await ws.close()
    asyncio.run(main())
