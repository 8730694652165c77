"""TakeRecorder: frames from the synthetic actor, non-blocking writes, SIGKILL safety, video, hub glue."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from protocol.codec import MAX_SERVER_MESSAGE, decode, encode
from protocol.messages import Frame, StateMsg
from server.hub.convert import result_to_frame
from server.takes import TakeError, TakeReader, TakeRecorder
from server.takes.demo import actor_results

ROOT = Path(__file__).resolve().parent.parent


def actor_frames(n: int) -> list[tuple[bytes, Frame]]:
    out = []
    for i, r in enumerate(actor_results(n, width=160, height=120)):
        f = result_to_frame(r, seq=i, t_cap=1_700_000_000_000_000 + i * 33_333, t_send=1_700_000_000_000_500 + i * 33_333,
                            t=r.t)
        data = encode(f)
        out.append((data, decode(data, max_size=MAX_SERVER_MESSAGE)))  # type: ignore[arg-type]
    return out


def test_record_synthetic_frames_and_read_back(tmp_path: Path) -> None:
    frames = actor_frames(45)
    rec = TakeRecorder(tmp_path, source="synthetic", width=160, height=120, fps=30.0)
    assert not rec.recording
    path = rec.start("scene1")
    assert rec.recording and path.endswith("scene1.frtake")
    with pytest.raises(TakeError, match="already recording"):
        rec.start()
    for i, (data, f) in enumerate(frames):
        rec.write(data, f if i % 2 else None)  # with or without the model
        if i == 10:
            rec.write_state(encode(StateMsg(t_send=1, state="face_lost")))
    out = rec.stop()
    assert not rec.recording
    assert out["take"] == path and out["frames"] == 45 and out["dropped"] == 0 and out["complete"]
    assert out["duration"] == pytest.approx(44 / 30, abs=1e-4)
    with pytest.raises(TakeError, match="not recording"):
        rec.stop()
    rec.write(frames[0][0])  # not recording: ignored
    with TakeReader(path) as r:
        assert r.header.source == "synthetic" and (r.header.width, r.header.height) == (160, 120)
        assert r.header.origin == "record" and r.header.start_us > 0
        got = list(r.frames())
        assert r.complete and r.end is not None and r.end["frames"] == 45 and r.end["states"] == 1
    assert got == [f for _, f in frames]
    # every start writes a NEW take
    p2 = rec.start("scene1")
    rec.write(frames[0][0])
    assert rec.stop()["frames"] == 1
    assert p2 != path and Path(p2).name == "scene1-2.frtake"
    p3 = rec.start()
    rec.stop()
    assert Path(p3).name.startswith("take-")
    rec.close()


def test_write_never_blocks_when_the_disk_stalls(tmp_path: Path) -> None:
    frames = actor_frames(3)
    rec = TakeRecorder(tmp_path, queue_size=8)
    path = rec.start()
    session = rec._session
    assert session is not None
    gate = threading.Event()
    original = session.writer.write_frame

    def stalled(data: bytes, t: float | None = None) -> None:
        gate.wait(30)
        original(data, t)

    session.writer.write_frame = stalled  # type: ignore[method-assign]
    n = 60
    for i in range(n):
        rec.write(frames[i % 3][0])  # returns at once although the writer is stuck
    st = rec.stats()
    assert st["frames"] + st["dropped"] == n
    assert st["dropped"] >= n - 8 - 1
    gate.set()
    out = rec.stop()
    assert out["complete"] and out["dropped"] == st["dropped"]
    assert out["frames"] == st["frames"]
    with TakeReader(path) as r:
        assert sum(1 for _ in r.frames()) == st["frames"]


CHILD = r"""
import sys, time
from protocol.codec import encode
from protocol.messages import Frame
from server.takes import TakeRecorder
rec = TakeRecorder(sys.argv[1], source="child")
print(rec.start("killed"), flush=True)
t0 = time.monotonic()
i = 0
while True:
    t = time.monotonic() - t0
    rec.write(encode(Frame(seq=i, t_cap=1_000_000 + int(t * 1e6), t_send=1_000_000 + int(t * 1e6), t=t,
                           size=(64, 48), channels=[float(i)])))
    print(i, repr(t), flush=True)
    i += 1
    time.sleep(0.005)
"""


def test_sigkilled_writer_leaves_a_readable_take(tmp_path: Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path)], stdout=subprocess.PIPE, text=True,
                            env=env, cwd=ROOT)
    try:
        assert proc.stdout is not None
        path = proc.stdout.readline().strip()
        assert path.endswith(".frtake"), path
        last_i, last_t = -1, 0.0
        for line in proc.stdout:
            i, t = line.split()
            last_i, last_t = int(i), float(t)
            if last_t >= 2.5:
                break
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    with TakeReader(path) as r:
        frames = list(r.frames())
        assert not r.complete  # no clean stop
    assert frames, "nothing survived the kill"
    assert [f.seq for f in frames] == list(range(len(frames)))  # an intact prefix
    assert [f.channels[0] for f in frames] == [float(i) for i in range(len(frames))]
    # at most the last second is lost (relative to the last frame the child reported written)
    assert frames[-1].t >= last_t - 1.0, (frames[-1].t, last_t, last_i, len(frames))


def test_source_video_beside_the_take(tmp_path: Path) -> None:
    rec = TakeRecorder(tmp_path, record_video=True, fps=25.0, video_fourcc="MJPG", video_ext=".avi")
    path = Path(rec.start("vid"))
    frames = actor_frames(2)
    for i in range(12):
        img = np.full((48, 64, 3), i * 20, np.uint8)
        rec.write_video(img, i / 25)
        rec.write(frames[i % 2][0])
    rec.write_video(np.zeros((10, 10, 3), np.uint8), 1.0)  # another size: dropped and counted
    out = rec.stop()
    assert out["video_frames"] == 12 and out["video_dropped"] == 1
    video = Path(out["video"])
    assert video == path.with_suffix(".avi") and video.is_file()
    with TakeReader(path) as r:
        assert r.header.video == "vid.avi"
    cap = cv2.VideoCapture(str(video))
    n = 0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        assert img.shape == (48, 64, 3)
        n += 1
    cap.release()
    assert n == 12
    times = video.with_suffix(".avi.times.csv").read_text().splitlines()
    assert times[0] == "index,t" and len(times) == 13 and times[5] == f"4,{4 / 25!r}"


def test_unwritable_directory_is_a_clear_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rec = TakeRecorder(blocker / "sub")
    with pytest.raises(TakeError, match="cannot create take directory"):
        rec.start()
    assert not rec.recording


def test_hub_recorder_factory(tmp_path: Path) -> None:
    from server.hub.recorder import RecorderError, StreamDescription, recorder_factory
    from server.takes.integration import install

    install()
    factory = recorder_factory()
    assert factory is not None
    info = StreamDescription(stream=0, source="camera:0", width=160, height=120, fps=30.0, mode="markerless",
                             points=(), channels=())
    rec = factory(SimpleNamespace(record=tmp_path, record_video=False), info)  # type: ignore[arg-type]
    with pytest.raises(RecorderError, match="not recording"):
        rec.stop()
    path = rec.start("hub")
    data, frame = actor_frames(1)[0]
    rec.write(data, frame)
    assert rec.recording
    out = rec.stop()
    assert out["frames"] == 1 and Path(out["take"]).parent == tmp_path
    rec.close()
    with TakeReader(path) as r:
        assert r.header.source == "camera:0" and list(r.frames()) == [frame]


def test_stop_wakes_the_writer_at_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``stop`` does not wait out the writer's flush interval (it was ~0.27 s, on the event loop)."""
    import queue as queue_mod

    from server.takes import recorder as recorder_mod

    waiting = threading.Event()

    class TimerNeverFires(queue_mod.Queue):  # type: ignore[type-arg]
        """The writer's idle wait (timeout = flush interval) lasts until something is queued."""

        def get(self, block: bool = True, timeout: float | None = None) -> object:
            if timeout is not None and timeout >= 0.25:
                waiting.set()
                timeout = None
            return super().get(block, timeout)

    monkeypatch.setattr(recorder_mod._Session, "queue_class", TimerNeverFires)
    rec = TakeRecorder(tmp_path, flush_interval=0.25)
    path = rec.start("quick")
    session = rec._session
    assert session is not None
    assert waiting.wait(10)  # the writer sits in its idle wait
    try:
        out = rec.stop(timeout=5.0)
        assert out["complete"] and out["frames"] == 0
    finally:
        session.q.put(recorder_mod._STOP)  # frees a writer that was never woken (the old code)
    with TakeReader(path) as r:
        assert list(r.frames()) == [] and r.complete


def _wait_for(pred: object, timeout: float = 10.0) -> None:
    import time

    deadline = time.monotonic() + timeout
    while not pred():  # type: ignore[operator]
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.01)


def test_a_disk_that_fills_mid_take(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                    caplog: pytest.LogCaptureFixture) -> None:
    """The stats say so while recording; the stop's frames are what the file holds; one ERROR line."""
    from _full_disk import patch_open_new_take

    caplog.set_level("INFO", logger="server.takes")
    patch_open_new_take(monkeypatch, room=20_000)  # the header and ~35 frames
    frames = actor_frames(4)
    rec = TakeRecorder(tmp_path)
    path = rec.start("full")
    n = 200
    for i in range(n):
        rec.write(*frames[i % 4])
    _wait_for(lambda: rec.stats()["error"] and rec.stats()["backlog"] == 0)
    st = rec.stats()
    assert "No space left on device" in st["error"] and st["dropped"] > 0 and rec.recording
    out = rec.stop()
    with TakeReader(path) as r:
        kept = list(r.frames())
        assert not r.complete  # no end record after a failed write: it reads as truncated
    assert 20 < len(kept) < 40
    assert out["frames"] == len(kept) and out["frames"] + out["dropped"] == n
    assert out["duration"] == pytest.approx(kept[-1].t - kept[0].t, abs=1e-6)
    assert "No space left on device" in out["error"]
    errors = [r for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and "No space left on device" in errors[0].getMessage()
    rec.close()


def test_a_full_disk_at_start_is_a_clear_error_and_leaves_no_file(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    from _full_disk import patch_open_new_take

    made = patch_open_new_take(monkeypatch, room=0)
    rec = TakeRecorder(tmp_path)
    with pytest.raises(TakeError, match=r"cannot create take .*full\.frtake: No space left on device"):
        rec.start("full")
    assert not rec.recording and made and made[0].closed
    assert list(tmp_path.iterdir()) == []
