"""SDK playback helpers: the jitter buffer (interpolation on the capture clock) and raw frame logs."""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

import pytest

facerelay = pytest.importorskip("facerelay", reason="SDK not installed: pip install ./clients/python_sdk")
from facerelay import ClientConnection, JitterBuffer, RecordingError, interpolate  # noqa: E402
from facerelay.connection import FrameReceived  # noqa: E402
from facerelay.protocol import codec, messages  # noqa: E402
from facerelay.protocol.names import ARKIT_MAP, CHANNEL_NAMES, POINT_NAMES  # noqa: E402
from facerelay.recording import MAGIC  # noqa: E402

T0 = 1_765_000_000_000_000
PERIOD_US = 33_333


def _hello(session: str = "s") -> bytes:
    return codec.encode(messages.Hello(session=session, points=list(POINT_NAMES), channels=list(CHANNEL_NAMES),
                                       arkit=[(a, CHANNEL_NAMES.index(c), g) for a, c, g in ARKIT_MAP]))


def _frame_msg(seq: int, mouth: float | None, x: float, state: str = "tracking") -> bytes:
    chans: list[Any] = [0.0] * len(CHANNEL_NAMES)
    chans[0] = mouth
    pts: list[Any] = [(x, 100.0, 1.0, True)] + [None] * (len(POINT_NAMES) - 1)
    return codec.encode(messages.Frame(seq=seq, t_cap=T0 + seq * PERIOD_US, t_send=T0 + seq * PERIOD_US + 500,
                                       size=(640, 480), state=state, face=(0.0, 0.0, 10.0 + x, 10.0),
                                       points=pts, channels=chans))


def _frames(specs: list[tuple[int, float | None, float]], latency: float = 0.002, state: str = "tracking",
            conn: ClientConnection | None = None) -> list[facerelay.Frame]:
    if conn is None:
        conn = ClientConnection("ws")
        conn.connection_made(now=0.0)
        conn.receive(_hello(), now=0.0)
    out = []
    for seq, mouth, x in specs:
        recv = (T0 + seq * PERIOD_US) * 1e-6 + latency
        for ev in conn.receive(_frame_msg(seq, mouth, x, state), now=0.0, received=recv):
            assert isinstance(ev, FrameReceived)
            out.append(ev.frame)
    return out


# ---- jitter buffer --------------------------------------------------------------------------------

def test_interpolates_channels_points_and_box_on_capture_clock() -> None:
    a, b = _frames([(0, 0.0, 100.0), (1, 1.0, 110.0)])
    jb = JitterBuffer(delay=0.0)
    jb.push(b)
    jb.push(a)  # out of order: placed by t_cap
    mid = jb.sample(at=(T0 + PERIOD_US // 4) * 1e-6)
    assert mid is not None and mid.raw is None
    w = (PERIOD_US // 4) / PERIOD_US
    assert mid.channels.mouth_open == pytest.approx(w, abs=1e-6)
    assert mid.points["pupil_l"].x == pytest.approx(100.0 + 10.0 * w, abs=1e-4)
    assert mid.points["pupil_r"] is None
    assert mid.face[2] == pytest.approx(110.0 + 10.0 * w, abs=1e-4)
    assert mid.arkit["jawOpen"] == pytest.approx(w, abs=1e-6)
    assert mid.seq == a.seq  # nearer frame


def test_holds_ends_and_does_not_extrapolate() -> None:
    a, b = _frames([(0, 0.0, 100.0), (1, 1.0, 110.0)])
    jb = JitterBuffer(delay=0.0)
    jb.push(a)
    jb.push(b)
    assert jb.sample(at=(T0 - 10_000) * 1e-6) is a
    assert jb.sample(at=(T0 + 5 * PERIOD_US) * 1e-6) is b
    assert JitterBuffer().sample() is None


def test_default_delay_is_one_and_a_half_periods_and_follows_local_clock() -> None:
    frames = _frames([(i, i * 0.1, 100.0 + i) for i in range(10)], latency=0.002)
    jb = JitterBuffer()
    for f in frames:
        jb.push(f)
    assert jb.period() == pytest.approx(PERIOD_US * 1e-6)
    assert jb.delay == pytest.approx(1.5 * PERIOD_US * 1e-6)
    # local wall time just as the newest frame arrived: render 1.5 periods behind its capture time
    now = frames[-1].received
    out = jb.sample(now)
    assert out is not None
    assert out.t_cap == pytest.approx(frames[-1].t_cap - 1.5 * PERIOD_US * 1e-6, abs=1e-6)
    assert out.channels.mouth_open == pytest.approx(0.9 - 0.15, abs=1e-6)


def test_render_time_uses_fastest_delivery_so_jitter_does_not_shift_it() -> None:
    jb = JitterBuffer(delay=0.05)
    lat = [0.002, 0.030, 0.002, 0.045, 0.002]
    for i, f in enumerate(_frames([(i, 0.0, 1.0) for i in range(5)])):
        f.received = f.t_cap + lat[i]
        jb.push(f)
    assert jb.render_time(now=T0 * 1e-6 + 1.0) == pytest.approx(T0 * 1e-6 + 1.0 - 0.002 - 0.05)


def test_no_interpolation_across_lost_face() -> None:
    (a,) = _frames([(0, 0.0, 100.0)])
    (b,) = _frames([(1, None, 110.0)], state="face_lost")
    assert interpolate(a, b, 0.25) is a and interpolate(a, b, 0.75) is b


def test_value_missing_on_one_side_comes_from_nearer_frame() -> None:
    conn = ClientConnection("ws")
    conn.connection_made(now=0.0)
    conn.receive(_hello(), now=0.0)
    a, b = _frames([(0, 0.2, 100.0), (1, None, 110.0)], conn=conn)
    assert interpolate(a, b, 0.3).channels.mouth_open == pytest.approx(0.2)
    assert interpolate(a, b, 0.7).channels.mouth_open is None


def test_buffer_is_bounded_and_ignores_duplicates() -> None:
    jb = JitterBuffer(capacity=8)
    frames = _frames([(i, 0.0, 1.0) for i in range(20)])
    for f in frames:
        jb.push(f)
    jb.push(frames[-1])
    jb.push(frames[0])  # older than everything kept
    assert len(jb) == 8 and jb.discarded == 2
    jb.push(frames[13])  # a duplicate older than the newest four (before: inserted a second time)
    assert len(jb) == 8 and jb.discarded == 3
    assert [entry[2].seq for entry in jb._frames] == [f.seq for f in frames[12:]]


# ---- record / read_recording ------------------------------------------------------------------

def _write_log(path: Path, n: int = 5) -> list[facerelay.Frame]:
    frames = _frames([(i, i * 0.1, 100.0 + i) for i in range(n)])
    with facerelay.record(path) as rec:
        for f in frames:
            rec.write(f)
    assert rec.records == n + 1  # hello first
    return frames


def test_record_and_read_back(tmp_path: Path) -> None:
    path = tmp_path / "take.frlog"
    frames = _write_log(path)
    rec = facerelay.read_recording(path)
    back = list(rec)
    assert [f.seq for f in back] == [f.seq for f in frames]
    assert [f.channels.mouth_open for f in back] == [f.channels.mouth_open for f in frames]
    assert [f.received for f in back] == pytest.approx([f.received for f in frames], abs=1e-6)
    assert back[0].points["pupil_l"] == frames[0].points["pupil_l"]
    assert back[0].arkit == frames[0].arkit
    assert not rec.truncated and rec.skipped == 0
    raws = list(rec.records())
    assert codec.decode(raws[0].data, max_size=codec.MAX_SERVER_MESSAGE).type == "hello"
    assert raws[1].data == frames[0].raw


def test_truncated_file_reads_up_to_last_whole_record(tmp_path: Path) -> None:
    path = tmp_path / "take.frlog"
    _write_log(path, n=4)
    data = path.read_bytes()
    record_sizes = []
    off = len(MAGIC)
    while off < len(data):
        n, _ = struct.unpack_from("<IQ", data, off)
        record_sizes.append(12 + n)
        off += 12 + n
    ends = [len(MAGIC) + sum(record_sizes[: i + 1]) for i in range(len(record_sizes))]
    near_ends = {e + d for e in [len(MAGIC)] + ends for d in (-1, 0, 1, 5, 11, 12, 13)}
    cuts = sorted(c for c in set(range(len(MAGIC), len(data), 17)) | near_ends if len(MAGIC) <= c < len(data))
    for cut in cuts:
        (tmp_path / "cut.frlog").write_bytes(data[:cut])
        rec = facerelay.read_recording(tmp_path / "cut.frlog")
        frames = list(rec)
        whole = sum(1 for e in ends if e <= cut)
        assert len(frames) == max(0, whole - 1), cut  # minus the hello
        assert rec.truncated == (cut not in ends and cut != len(MAGIC)), cut


def test_bad_files_raise_clear_errors(tmp_path: Path) -> None:
    p = tmp_path / "x.frlog"
    p.write_bytes(b"not a log at all")
    with pytest.raises(RecordingError, match="not a FaceRelay frame log"):
        facerelay.read_recording(p)
    p.write_bytes(MAGIC + struct.pack("<IQ", 0xFFFFFFF0, 0) + b"xx")
    with pytest.raises(RecordingError, match="corrupt record length"):
        list(facerelay.read_recording(p))


def test_undecodable_record_is_skipped(tmp_path: Path) -> None:
    path = tmp_path / "take.frlog"
    frames = _frames([(0, 0.1, 1.0), (1, 0.2, 2.0)])
    with facerelay.record(path) as rec:
        rec.write(frames[0])
        rec.write_raw(b"\xc1garbage")
        rec.write(frames[1])
    r = facerelay.read_recording(path)
    assert [f.seq for f in r] == [0, 1] and r.skipped == 1


def test_recording_writes_new_hello_when_session_changes(tmp_path: Path) -> None:
    conn = ClientConnection("ws")
    conn.connection_made(now=0.0)
    conn.receive(_hello("one"), now=0.0)
    f1 = _frames([(5, 0.1, 1.0)], conn=conn)
    conn.connection_lost()
    conn.connection_made(now=1.0)
    conn.receive(_hello("two"), now=1.0)
    f2 = _frames([(0, 0.2, 2.0)], conn=conn)
    path = tmp_path / "two.frlog"
    with facerelay.record(path) as rec:
        for f in f1 + f2:
            rec.write(f)
    back = list(facerelay.read_recording(path))
    assert [(f.session, f.seq) for f in back] == [("one", 5), ("two", 0)]


def test_interpolated_frames_cannot_be_recorded(tmp_path: Path) -> None:
    a, b = _frames([(0, 0.0, 1.0), (1, 1.0, 2.0)])
    with facerelay.record(tmp_path / "x.frlog") as rec, pytest.raises(ValueError):
        rec.write(interpolate(a, b, 0.5))
