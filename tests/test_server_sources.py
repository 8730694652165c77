"""Sources, the capture thread (newest frame, back-off, end/loop) and the source registry."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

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


def test_a_source_that_stays_away_is_reported_once_not_on_every_retry(caplog) -> None:
    """An unplugged camera is retried every few seconds for as long as the server runs: that was a
    warning (and OpenCV's own stderr line) per retry, forever.  Now: one warning, the retries at
    DEBUG, a reminder about once a minute, and a line when it opens at last."""
    import logging

    rec = Recorder()
    src = FakeSource(fps=100)
    src.vanish()
    cap = CaptureThread(src, on_frame=rec.on_frame, on_state=rec.on_state, retry_min=0.01, retry_max=0.02,
                        opened=False)
    with caplog.at_level(logging.DEBUG, logger="server.capture"):
        cap.start()
        try:
            rec.wait(lambda r: src.open_failures >= 6)
            src.restore()
            rec.wait(lambda r: r.frames > 2)
        finally:
            cap.stop()
            cap.join(2)
    tries = [r for r in caplog.records if r.getMessage().startswith("source unavailable")]
    assert len(tries) >= 6
    assert [r.levelno for r in tries].count(logging.WARNING) == 1 and tries[0].levelno == logging.WARNING
    assert any("opened after" in r.getMessage() for r in caplog.records)
    assert rec.names().count("searching") >= 3                # the clients still see every retry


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


class PacingEvent:
    """Stands in for the capture thread's stop event: its timed waits (the pacing) go to
    ``on_wait(timeout) -> stopped`` instead of sleeping; an untimed wait (idle at the source's
    end) and set / is_set are the real event's."""

    def __init__(self, real: threading.Event, on_wait: Callable[[float], bool]) -> None:
        self.real, self.on_wait = real, on_wait

    def wait(self, timeout: float | None = None) -> bool:
        return self.real.wait() if timeout is None else self.on_wait(timeout)

    def is_set(self) -> bool:
        return self.real.is_set()

    def set(self) -> None:
        self.real.set()


def test_realtime_paces_file_sources() -> None:
    """The capture thread waits each frame's due time (recorded, not slept: no wall-clock asserts)."""
    rec = Recorder()
    cap = CaptureThread(FakeSource(fps=50, n_frames=10, live=False), on_frame=rec.on_frame,
                        on_state=rec.on_state, realtime=True)
    waits: list[float] = []

    def record(timeout: float) -> bool:
        waits.append(timeout)
        return False

    cap._stop_event = PacingEvent(cap._stop_event, record)  # type: ignore[assignment]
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
    cap._stop_event = PacingEvent(cap._stop_event, record)  # type: ignore[assignment]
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


def test_a_folder_with_unreadable_images_ends_incomplete_and_warns_once_per_file(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    folder = tmp_path / "mixed"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"{i}.png"), np.full((40, 60, 3), 50 * i, np.uint8))
    (folder / "1b.png").write_bytes(b"\x89PNG but not really")
    (folder / "2b.jpg").write_bytes(b"")
    caplog.set_level("DEBUG", logger="server.sources.folder")
    # through the capture thread with --loop: each pass is incomplete, every loss counted
    cap = None
    seen: list[float] = []

    def on_frame() -> None:
        item = cap.slot.take()  # type: ignore[union-attr]
        if item is not None:
            seen.append(item.t)
        if len(seen) >= 9:
            cap.stop()  # type: ignore[union-attr]

    cap = CaptureThread(FolderSource(folder, fps=10), on_frame=on_frame, on_state=lambda s, t: None,
                        loop=True, realtime=False)
    cap.start()
    cap.join(10)
    assert len(seen) >= 9 and cap.lost >= 5  # 2 a pass; the third stopped at its last good image
    warnings = [r for r in caplog.records if r.levelname == "WARNING" and r.getMessage().startswith("skipping")]
    assert sorted(r.getMessage() for r in warnings) == ["skipping unreadable image 1b.png",
                                                       "skipping unreadable image 2b.jpg"]
    # one pass, no loop: source_ended "incomplete", naming what was skipped
    src = FolderSource(folder, fps=10)
    src.open()
    while src.read() is not None:
        pass
    assert src.end_problem == "2 of 5 images unreadable (skipped)"
    assert src.rewind() and src.end_problem == ""
    # nothing readable at all: an error at start, not a silent empty run
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "x.jpg").write_bytes(b"")
    with pytest.raises(SourceError, match="none of its 1 images can be read"):
        FolderSource(junk).open()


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


def test_synthetic_spec_takes_the_logged_size_and_rate_or_refuses_junk() -> None:
    settings = load_settings({"source": "synthetic"})
    # the form the server logs can be pasted back as a --source
    src = make_source("synthetic:320x240@15", settings)
    assert src.description == "synthetic:320x240@15"
    assert src.size == (320, 240) and src.fps == 15.0
    assert make_source("synthetic:800x600", settings).description == "synthetic:800x600@30"
    assert make_source("synthetic:", settings).description == "synthetic:640x480@30"
    for bad, words in (("synthetic:xyz", "WIDTHxHEIGHT"), ("synthetic:8x8", "outside"),
                       ("synthetic:640x480@0", "outside"), ("synthetic:640x480@999", "outside"),
                       ("synthetic:640x480@", "WIDTHxHEIGHT")):
        with pytest.raises(SourceError, match=words):
            make_source(bad, settings)


def test_camera_spec_arguments_are_checked(tmp_path: Path) -> None:
    settings = load_settings({"source": "synthetic"})
    for ok, desc in (("camera:", "camera:0"), ("camera:2", "camera:2"), ("camera:/dev/video9", "camera:/dev/video9"),
                     ("camera:rtsp://10.0.0.5/stream", "camera:rtsp://10.0.0.5/stream")):
        assert make_source(ok, settings).description == desc  # an unplugged /dev/videoN is reopened later
    clip = tmp_path / "clip.mp4"
    clip.write_bytes(b"x")
    for bad, words in (("camera:foo", "not a camera index"), ("camera:-1", "not a camera index"),
                       (f"camera:{clip}", "is a file"), ("camera:/dev/no_such_cam", "does not exist")):
        with pytest.raises(SourceError, match=words):  # these retried "source_lost" forever
            make_source(bad, settings)


def test_stop_wakes_a_slow_self_paced_source() -> None:
    """A synthetic source at 0.1 fps slept up to 10 s in read(): shutdown waited for it (3.2 s, then
    "the capture thread did not stop in time").  stop() now wakes it, and that is no source end."""
    from server.sources.synthetic_source import SyntheticSource

    states: list[tuple[str, str]] = []
    got_one = threading.Event()
    cap = CaptureThread(SyntheticSource(64, 48, fps=0.1), on_frame=got_one.set,
                        on_state=lambda s, t: states.append((s, t)))
    cap.start()
    assert got_one.wait(10)  # the first frame is due at once; the next one in 10 s
    cap.stop()
    cap.join(5)  # a hang guard, far below the 10 s the old sleep took
    assert not cap.is_alive()
    assert not [s for s, _ in states if s == "source_ended"]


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


# ---- damaged videos ---------------------------------------------------------------------------

def _write_clip(path: Path, fourcc: str, n: int = 100, fps: float = 25.0, size: tuple[int, int] = (160, 120)) -> None:
    """``n`` frames of seeded noise (incompressible: the file's middle is the middle frames)."""
    rng = np.random.default_rng(7)
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, size)
    if not vw.isOpened():
        pytest.skip(f"OpenCV cannot write {fourcc} {path.suffix} here")
    for i in range(n):
        img = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
        cv2.putText(img, str(i), (10, size[1] // 2), cv2.FONT_HERSHEY_SIMPLEX, 1.5, (255, 255, 255), 3)
        vw.write(img)
    vw.release()


def _corrupt_middle(src: Path, dst: Path, lo: float = 0.4, hi: float = 0.6) -> None:
    data = bytearray(src.read_bytes())
    a, b = int(len(data) * lo), int(len(data) * hi)
    data[a:b] = np.random.default_rng(1).integers(0, 256, b - a, dtype=np.uint8).tobytes()
    dst.write_bytes(bytes(data))


def _read_all(src: VideoSource) -> list[float]:
    times = []
    while (frame := src.read()) is not None:
        times.append(frame.t)
    return times


def _plain_read_count(path: Path) -> int:
    """What a loop that stops at the first failed ``cap.read()`` gets (the old VideoSource)."""
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    return n


def test_a_damaged_video_is_read_past_the_bad_spot_and_its_lost_frames_counted(tmp_path: Path) -> None:
    clip, bad = tmp_path / "clip.mp4", tmp_path / "bad.mp4"
    _write_clip(clip, "mp4v")
    _corrupt_middle(clip, bad)

    intact = VideoSource(clip)
    intact.open()
    assert len(_read_all(intact)) == 100
    assert intact.frames_lost == 0 and intact.end_problem == "" and intact.read_errors == 0

    plain = _plain_read_count(bad)
    assert plain < 100, "the corruption no longer makes OpenCV's reads fail: corrupt differently"
    src = VideoSource(bad)
    src.open()
    assert src.frame_count == 100
    times = _read_all(src)
    decoded, lost = len(times), src.frames_lost
    assert decoded > plain                                   # it got past the bad spot
    assert lost > 0 and src.read_errors > 0
    assert abs(decoded + lost + src.stale_frames - 100) <= src.tolerance  # every frame accounted for
    assert f"{lost} of 100 frames lost" in src.end_problem or "decoding stopped" in src.end_problem
    assert all(b > a for a, b in zip(times, times[1:]))      # t follows the media position
    assert max(round(t * 25) for t in times) >= 100 - src.tolerance - 1
    # another pass (--loop) loses the same frames again: the count goes on
    assert src.rewind()
    assert len(_read_all(src)) == decoded and src.frames_lost == 2 * lost


def test_ffmpeg_is_quiet_about_a_damaged_video(tmp_path: Path) -> None:
    """FFmpeg wrote each decoding error straight to stderr (a looping damaged file: thousands of
    lines, and a blocked decoder when nobody read the pipe); the server's sources report it."""
    clip, bad = tmp_path / "clip.mp4", tmp_path / "bad.mp4"
    _write_clip(clip, "mp4v")
    _corrupt_middle(clip, bad)
    code = ("import server, server.sources.video as v\n"
            f"s = v.VideoSource({str(bad)!r}); s.open()\n"
            "n = 0\n"
            "while s.read() is not None: n += 1\n"
            "print(n, s.frames_lost)\n")
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_FFMPEG_LOGLEVEL"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env,
                         cwd=str(Path(__file__).resolve().parent.parent))
    assert out.returncode == 0, out.stderr
    decoded, lost = map(int, out.stdout.split())
    assert lost > 0  # it was damaged, and the source counted it
    assert "@ 0x" not in out.stderr and "[mpeg4" not in out.stderr and "[h264" not in out.stderr, out.stderr[:500]


def test_a_truncated_video_ends_early_with_its_missing_frames_counted(tmp_path: Path) -> None:
    clip, cut = tmp_path / "clip.avi", tmp_path / "cut.avi"
    _write_clip(clip, "MJPG", n=60, size=(96, 64))
    data = clip.read_bytes()
    cut.write_bytes(data[: len(data) * 6 // 10])             # the index says 60 frames
    src = VideoSource(cut)
    src.open()
    decoded = len(_read_all(src))
    assert 0 < decoded < 60 - src.tolerance
    assert src.frames_lost == 60 - decoded
    assert src.end_problem.startswith(f"decoding stopped at frame {decoded} of 60")


class ScriptedCapture:
    """A cv2.VideoCapture stand-in: ``n`` frames at ``fps``; reads of frames in ``bad`` fail
    (and do not move on); seeking works except into ``bad``; ``count`` = the container's count."""

    def __init__(self, n: int, fps: float = 25.0, bad: range = range(0), count: int | None = None,
                 pts: bool = True) -> None:
        self.n, self.fps, self.bad, self.pts = n, fps, bad, pts
        self.count = n if count is None else count
        self.pos = 0
        self.last = -1
        self.failed_reads = 0
        self.seeks: list[int] = []

    def isOpened(self) -> bool:
        return True

    def release(self) -> None:
        pass

    def get(self, prop: int) -> float:
        return {cv2.CAP_PROP_FPS: self.fps, cv2.CAP_PROP_FRAME_WIDTH: 8.0, cv2.CAP_PROP_FRAME_HEIGHT: 6.0,
                cv2.CAP_PROP_FRAME_COUNT: float(self.count),
                cv2.CAP_PROP_POS_MSEC: 1000.0 * self.last / self.fps if self.pts and self.last >= 0 else 0.0,
                cv2.CAP_PROP_POS_FRAMES: float(self.pos)}.get(prop, 0.0)

    def set(self, prop: int, value: float) -> bool:
        if prop != cv2.CAP_PROP_POS_FRAMES or not 0 <= value < self.n:
            return False
        self.seeks.append(int(value))
        self.pos = int(value)
        return True

    def read(self) -> tuple[bool, Any]:
        if self.pos >= self.n or self.pos in self.bad:
            self.failed_reads += 1
            return False, None
        self.last = self.pos
        self.pos += 1
        return True, np.full((6, 8, 3), self.last % 256, np.uint8)


def _scripted(cap: ScriptedCapture) -> VideoSource:
    class Scripted(VideoSource):
        def _open_capture(self) -> Any:
            return cap

    src = Scripted("scripted.mp4")
    src.open()
    return src


def test_an_intact_video_ends_as_before() -> None:
    cap = ScriptedCapture(50)
    src = _scripted(cap)
    times = _read_all(src)
    assert times == pytest.approx([i / 25 for i in range(50)])
    assert cap.failed_reads == 1 and cap.seeks == []         # one failed read at the end, no retry
    assert src.frames_lost == 0 and src.end_problem == ""
    # a container that over-counts by a frame or two: a normal end (no retries, nothing lost)
    cap = ScriptedCapture(50, count=52)
    src = _scripted(cap)
    assert len(_read_all(src)) == 50
    assert cap.failed_reads == 1 and src.frames_lost == 0 and src.end_problem == ""


def test_a_bad_spot_that_reads_cannot_pass_is_skipped_by_seeking() -> None:
    for pts in (True, False):                                # with and without frame timestamps
        cap = ScriptedCapture(100, bad=range(40, 50), pts=pts)
        src = _scripted(cap)
        times = _read_all(src)
        decoded = len(times)
        assert cap.seeks and max(cap.seeks) >= 50            # it sought past the bad spot
        assert src.frames_lost == 100 - decoded > 0
        after = times[40]                                    # the first frame past the bad spot
        assert after >= 50 / 25 and round(after * 25) == 100 - len(times[40:])
        assert src.end_problem == f"{src.frames_lost} of 100 frames lost to decoding errors ({decoded} decoded)"
    # nothing decodes after frame 60 and nothing can be sought to: give up, count the rest
    cap = ScriptedCapture(100, bad=range(60, 100))
    src = _scripted(cap)
    assert len(_read_all(src)) == 60
    assert src.frames_lost == 40
    assert src.end_problem == "decoding stopped at frame 60 of 100 (60 frames decoded, 40 lost)"
    assert cap.failed_reads <= 64                            # bounded retries


class DamagedFake(FakeSource):
    """A file-like fake source whose every pass loses ``lost`` frames (a damaged video)."""

    def __init__(self, lost: int, **kwargs: Any) -> None:
        super().__init__(live=False, **kwargs)
        self.lost_per_pass = lost
        self.frames_lost = 0
        self.end_problem = ""

    def read(self) -> Any:
        frame = super().read()
        if frame is None:
            self.frames_lost += self.lost_per_pass
            self.end_problem = f"{self.lost_per_pass} of {self.n_frames} frames lost to decoding errors"
        return frame

    def rewind(self) -> bool:
        self.end_problem = ""
        return super().rewind()


def test_capture_reports_an_incomplete_end_apart_from_a_normal_one(caplog: Any) -> None:
    caplog.set_level("INFO", logger="server.capture")
    rec = Recorder()
    cap = CaptureThread(DamagedFake(7, n_frames=5, fps=1000), on_frame=rec.on_frame, on_state=rec.on_state,
                        realtime=False)
    cap.start()
    rec.wait(lambda r: "source_ended" in r.names())
    cap.stop()
    cap.join(2)
    assert rec.states[-1] == ("source_ended", "fake ended incomplete: 7 of 5 frames lost to decoding errors")
    assert cap.end == "incomplete" and cap.lost == 7
    assert [r.levelname for r in caplog.records if "ended" in r.getMessage()] == ["WARNING"]

    caplog.clear()
    rec = Recorder()
    cap = CaptureThread(FakeSource(n_frames=5, fps=1000, live=False), on_frame=rec.on_frame,
                        on_state=rec.on_state, realtime=False)
    cap.start()
    rec.wait(lambda r: "source_ended" in r.names())
    cap.stop()
    cap.join(2)
    assert rec.states[-1] == ("source_ended", "fake ended") and cap.end == "complete" and cap.lost == 0
    assert [r.levelname for r in caplog.records if "ended" in r.getMessage()] == ["INFO"]


def test_a_damaged_video_shows_in_the_status_and_the_end_state(tmp_path: Path) -> None:
    clip, bad = tmp_path / "clip.mp4", tmp_path / "bad.mp4"
    _write_clip(clip, "mp4v")
    _corrupt_middle(clip, bad)

    async def run(path: Path) -> tuple[dict[str, Any], dict[str, Any], str, int]:
        """(source_ended state, status, status line, frames the source lost)."""
        async with running_server(source=str(path), tracker=FakeTracker(), realtime=False) as server:
            ws = await websockets.connect(f"ws://127.0.0.1:{server.ws_port}/", close_timeout=0.5)
            await ws.recv()
            await ws.send(msgpack.packb({"v": [1, 0], "type": "subscribe", "client": "t"}))
            while True:
                m = msgpack.unpackb(await asyncio.wait_for(ws.recv(), 10))
                if m["type"] == "state" and m["state"] == "source_ended":
                    break
            await ws.send(msgpack.packb({"v": [1, 0], "type": "control", "id": 1, "op": "get_status"}))
            while (a := msgpack.unpackb(await asyncio.wait_for(ws.recv(), 5)))["type"] != "ack":
                pass
            await ws.close()
            return m, a["result"], server.status_line(), server.source.frames_lost

    ended, status, line, lost = asyncio.run(run(bad))
    assert lost > 0
    assert ended["text"].startswith("video:bad.mp4 ended incomplete: ") and str(lost) in ended["text"]
    assert status["dropped"]["source"] == lost and status["source_end"] == "incomplete"
    assert "| source_ended (incomplete) |" in line and f"also dropped source {lost}" in line

    ended, status, line, lost = asyncio.run(run(clip))       # the intact file: a plain end
    assert lost == 0 and ended["text"] == "video:clip.mp4 ended"
    assert status["dropped"]["source"] == 0 and status["source_end"] == "complete"
    assert "| source_ended |" in line and "also dropped source" not in line


# ---- looping ----------------------------------------------------------------------------------

class FakeClock:
    """The pacing clock: time moves only when the capture thread waits (no wall-clock asserts)."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def _paced_handover_times(src: Any, frames: int, *, loop: bool = True) -> tuple[list[float], CaptureThread]:
    """The fake-clock instants at which the capture thread handed over its first ``frames`` frames."""
    clock = FakeClock()
    times: list[float] = []
    holder: dict[str, CaptureThread] = {}

    def on_frame() -> None:
        times.append(clock.now)
        if len(times) >= frames:
            holder["cap"].stop()

    cap = CaptureThread(src, on_frame=on_frame, on_state=lambda s, t: None, loop=loop, realtime=True, clock=clock)
    holder["cap"] = cap
    real_event = cap._stop_event

    def advance(timeout: float) -> bool:
        clock.now += timeout
        return real_event.is_set()

    cap._stop_event = PacingEvent(real_event, advance)  # type: ignore[assignment]
    cap.start()
    cap.join(10)
    assert not cap.is_alive()
    return times, cap


@pytest.mark.parametrize("n_frames", [1, 2, 5])
def test_looping_sources_keep_their_frame_rate_across_wraps(n_frames: int, caplog: Any) -> None:
    caplog.set_level("DEBUG", logger="server.capture")
    times, cap = _paced_handover_times(FakeSource(fps=5, n_frames=n_frames, live=False), 16)
    assert len(times) == 16 and cap.loops >= 15 // n_frames
    gaps = [b - a for a, b in zip(times, times[1:])]
    assert gaps == pytest.approx([0.2] * 15, abs=1e-6)       # every frame, wrap or not, 1/5 s apart
    looping = [r for r in caplog.records if "looping" in r.getMessage()]
    assert len(looping) == cap.loops
    assert [r.levelname for r in looping].count("INFO") == 1  # the first wrap; the rest at DEBUG


def test_a_looping_folder_of_one_image_is_paced(tmp_path: Path) -> None:
    folder = tmp_path / "one"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), np.zeros((8, 8, 3), np.uint8))
    times, cap = _paced_handover_times(FolderSource(folder, fps=5), 10)
    assert [b - a for a, b in zip(times, times[1:])] == pytest.approx([0.2] * 9, abs=1e-6)


def test_a_looping_source_without_frames_ends_instead_of_spinning() -> None:
    rec = Recorder()
    cap = CaptureThread(FakeSource(n_frames=0, live=False), on_frame=rec.on_frame, on_state=rec.on_state,
                        loop=True, realtime=False)
    cap.start()
    rec.wait(lambda r: "source_ended" in r.names())
    cap.stop()
    cap.join(2)
    assert cap.loops == 0 and rec.frames == 0


class LateStartSource(FakeSource):
    """A file-like source whose t starts at 3.0 (a take recorded mid-run, a clip cut from a longer one)."""

    def read(self) -> Any:
        frame = super().read()
        if frame is not None:
            frame.t += 3.0
        return frame


def test_a_looping_source_whose_t_does_not_start_at_0_steps_one_period_at_the_wrap() -> None:
    times: list[float] = []
    holder: dict[str, CaptureThread] = {}

    def on_frame() -> None:
        item = holder["cap"].slot.take()
        if item is not None:
            times.append(item.t)
        if len(times) >= 12:
            holder["cap"].stop()

    cap = CaptureThread(LateStartSource(fps=5, n_frames=4, live=False), on_frame=on_frame,
                        on_state=lambda s, t: None, loop=True, realtime=False)
    holder["cap"] = cap
    cap.start()
    cap.join(10)
    assert not cap.is_alive() and len(times) == 12 and cap.loops >= 2
    assert times == pytest.approx([3.0 + i / 5 for i in range(12)], abs=1e-9)  # was +3.0 at each wrap
    # and paced at its rate across the wraps (the pacing follows t)
    handed, _ = _paced_handover_times(LateStartSource(fps=5, n_frames=4, live=False), 12)
    assert [b - a for a, b in zip(handed, handed[1:])] == pytest.approx([0.2] * 11, abs=1e-6)


# ---- the end state after the last frame -------------------------------------------------------

class GatedSource(FakeSource):
    """A file-like fake source that delivers nothing until ``gate`` is set (the client is ready)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(live=False, **kwargs)
        self.gate = threading.Event()

    def read(self) -> Any:
        self.gate.wait(10)
        return super().read()


def test_source_ended_comes_after_the_last_frame() -> None:
    """A slow tracker is still busy when the source ends: the end state waits for its frames."""
    async def main() -> None:
        src = GatedSource(n_frames=6, fps=100)
        async with running_server(source=src, tracker=FakeTracker(delay=0.15)) as server:
            ws = await websockets.connect(f"ws://127.0.0.1:{server.ws_port}/", close_timeout=0.5)
            await ws.recv()
            await ws.send(msgpack.packb({"v": [1, 0], "type": "subscribe", "client": "t"}))
            await asyncio.sleep(0.1)
            src.gate.set()
            seqs: list[int] = []
            while True:
                m = msgpack.unpackb(await asyncio.wait_for(ws.recv(), 10))
                if m["type"] == "frame":
                    seqs.append(m["seq"])
                elif m["type"] == "state" and m["state"] == "source_ended":
                    ended = m
                    break
            late: list[int] = []
            try:
                while True:
                    m = msgpack.unpackb(await asyncio.wait_for(ws.recv(), 0.6))
                    if m["type"] == "frame":
                        late.append(m["seq"])
            except asyncio.TimeoutError:
                pass
            assert late == []                                # nothing after source_ended
            assert seqs and ended["seq"] == seqs[-1] == server.hub.stats.frames - 1
            assert server.capture.captured == 6 and server.capture.dropped > 0  # the slow tracker skipped some
            await ws.close()
    asyncio.run(main())


def test_a_one_frame_video_loops(tmp_path: Path) -> None:
    """The backend acks the seek to frame 0 of a one-frame mp4 but then reads nothing: it used to
    end as 'no frame since the last rewind: not looping'."""
    clip = tmp_path / "one.mp4"
    _write_clip(clip, "mp4v", n=1)
    src = VideoSource(clip)
    src.open()
    passes = []
    for _ in range(3):
        passes.append(len(_read_all(src)))
        assert src.rewind()
    assert passes == [1, 1, 1] and src.frames_lost == 0 and src.end_problem == ""


def test_a_long_bad_spot_is_sought_past_to_the_decodable_tail() -> None:
    """QA: damage over frames 80..299 of 354; the doubling seeks stopped 127 frames past the
    failed frame (8 seeks), though frames 300..353 decode.  The doubling now goes on to the end and
    then bisects back to the first decodable frame."""
    cap = ScriptedCapture(354, bad=range(80, 300))
    src = _scripted(cap)
    times = _read_all(src)
    assert len(times) == 80 + 54 and round(times[80] * 25) == 300  # the tail, from its first frame
    assert sorted(cap.seeks[:8]) == cap.seeks[:8] and 335 in cap.seeks  # doubling, then bisecting back
    assert src.frames_lost == 354 - len(times)
    assert src.end_problem.endswith(f"frames lost to decoding errors ({len(times)} decoded)")
