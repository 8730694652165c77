"""The SDK examples (clients/python_sdk/examples/) run against the in-process fake server."""

from __future__ import annotations

import asyncio
import csv
import importlib.util
import socket
import struct
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Iterator

import pytest

facerelay = pytest.importorskip("facerelay", reason="SDK not installed: pip install ./clients/python_sdk")
from facerelay.testing import FakeServer  # noqa: E402

EXAMPLES = Path(__file__).resolve().parent.parent / "clients" / "python_sdk" / "examples"
pytestmark = pytest.mark.timeout(60)


def _load(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"sdk_example_{name}", EXAMPLES / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture
def server() -> Iterator[FakeServer]:
    srv = FakeServer(fps=60).start()
    yield srv
    srv.stop()


def _parse_osc(data: bytes) -> tuple[str, list[object]]:
    def string(off: int) -> tuple[str, int]:
        end = data.index(b"\x00", off)
        return data[off:end].decode(), (end + 4) & ~3

    address, off = string(0)
    tags, off = string(off)
    args: list[object] = []
    for t in tags[1:]:
        if t == "s":
            s, off = string(off)
            args.append(s)
        elif t == "f":
            args.append(struct.unpack_from(">f", data, off)[0])
            off += 4
    assert off == len(data)
    return address, args


def test_osc_encoding() -> None:
    vmc = _load("vmc_forward")
    assert vmc.osc_message("/VMC/Ext/Blend/Apply", []) == b"/VMC/Ext/Blend/Apply\x00\x00\x00\x00,\x00\x00\x00"
    msg = vmc.osc_message("/VMC/Ext/Blend/Val", ["jawOpen", 0.5])
    assert _parse_osc(msg) == ("/VMC/Ext/Blend/Val", ["jawOpen", 0.5])


@pytest.mark.parametrize("vrm", [False, True])
def test_vmc_forward_sends_blendshapes(server: FakeServer, vrm: bool) -> None:
    vmc = _load("vmc_forward")
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5)
    port = rx.getsockname()[1]

    async def run() -> None:
        try:
            await asyncio.wait_for(vmc.main(server.ws_url, "127.0.0.1", port, 60.0, vrm), 1.0)
        except asyncio.TimeoutError:
            pass

    asyncio.run(run())
    seen: list[tuple[str, list[object]]] = []
    rx.settimeout(0.2)
    try:
        while True:
            seen.append(_parse_osc(rx.recv(2048)))
    except TimeoutError:
        pass
    rx.close()
    vals = {a[0]: a[1] for addr, a in seen if addr == "/VMC/Ext/Blend/Val"}
    assert ("A" if vrm else "jawOpen") in vals and all(0.0 <= float(v) <= 1.0 for v in vals.values())  # type: ignore[arg-type]
    if vrm:
        assert not any(name[0].islower() for name in vals)  # VRM clips only, no ARKit names
    assert ("/VMC/Ext/Blend/Apply", []) in seen


def test_vrm_clips_from_channels() -> None:
    vmc = _load("vmc_forward")
    got = vmc.vrm_clips({"mouth_open": 0.4, "eye_blink_l": 1.0, "eye_blink_r": 0.25, "mouth_smile_l": 0.6,
                         "mouth_smile_r": 0.2, "gaze_x": -0.5})
    # a wink of the left eye over a quarter-closed right one: Blink takes the common quarter
    assert got == pytest.approx({"A": 0.4, "Blink": 0.25, "Blink_L": 0.75, "Blink_R": 0.0, "Joy": 0.4,
                                 "Sorrow": 0.0, "LookLeft": 0.0, "LookRight": 0.5})
    frown = vmc.vrm_clips({"mouth_smile_l": -0.5, "mouth_smile_r": -0.3, "mouth_open": 1.7})
    assert frown == pytest.approx({"A": 1.0, "Joy": 0.0, "Sorrow": 0.4})
    # a v1.0 server: no blink or smile channels, no such clips
    assert vmc.vrm_clips({"mouth_open": 0.1, "eye_blink_l": None, "eye_blink_r": None}) == {"A": 0.1}


def test_print_channels(server: FakeServer, capsys: pytest.CaptureFixture[str]) -> None:
    mod = _load("print_channels")

    async def run() -> None:
        try:
            await asyncio.wait_for(mod.main(server.udp_url), 0.7)
        except asyncio.TimeoutError:
            pass

    asyncio.run(run())
    out = capsys.readouterr().out
    assert "connected to facerelay" in out and "mouth_open=" in out


def test_log_csv(server: FakeServer, tmp_path: Path) -> None:
    out = tmp_path / "log.csv"
    proc = subprocess.run([sys.executable, str(EXAMPLES / "log_csv.py"), str(out), "--url", server.ws_url,
                           "--seconds", "1"], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.reader(out.open()))
    header, body = rows[0], rows[1:]
    assert header[:5] == ["seq", "t_cap", "latency_ms", "state", "mouth_open"] and "pupil_l_x" in header
    assert len(body) > 5 and all(len(r) == len(header) for r in body)
    seqs = [int(r[0]) for r in body]
    assert seqs == sorted(seqs)
    assert "frames to" in proc.stdout


def test_vmc_forward_target_and_rate_are_checked() -> None:
    vmc = _load("vmc_forward")
    assert vmc.parse_target("127.0.0.1:39539") == ("127.0.0.1", 39539)
    assert vmc.parse_target("[::1]:39539") == ("::1", 39539)
    assert vmc.parse_target(":9000") == ("127.0.0.1", 9000)
    for bad in ("127.0.0.1", "localhost:abc", "127.0.0.1:99999", "127.0.0.1:0"):
        with pytest.raises(ValueError, match="--to"):
            vmc.parse_target(bad)
    for bad in (0.0, -5.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="rate"):
            asyncio.run(vmc.main("ws://127.0.0.1:1", "127.0.0.1", 9, bad))
    # the command line says so in one line (argparse), no traceback
    for args in (["--rate", "0"], ["--rate", "nan"], ["--to", "127.0.0.1"], ["--to", "x:99999"]):
        proc = subprocess.run([sys.executable, str(EXAMPLES / "vmc_forward.py"), *args],
                              capture_output=True, text=True, timeout=30)
        assert proc.returncode == 2 and "error: argument" in proc.stderr and "Traceback" not in proc.stderr


def _count_datagrams(rx: socket.socket, seconds: float) -> int:
    """Datagrams received over the next ``seconds``."""
    import time

    end = time.monotonic() + seconds
    n = 0
    while (left := end - time.monotonic()) > 0:
        rx.settimeout(left)
        try:
            rx.recv(2048)
            n += 1
        except TimeoutError:
            break
    return n


def test_vmc_forward_pauses_while_the_server_is_away_and_stops_on_a_fatal_error() -> None:
    """No frozen pose re-sent as if live while no frames come; an incompatible server ends it."""
    vmc = _load("vmc_forward")
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    port = rx.getsockname()[1]
    srv = FakeServer(fps=60).start()
    ws_port = srv.ws_port

    async def run() -> tuple[int, int, BaseException | None]:
        task = asyncio.create_task(vmc.main(srv.ws_url, "127.0.0.1", port, 60.0))
        live = await asyncio.to_thread(_count_datagrams, rx, 0.8)
        await asyncio.to_thread(srv.stop)
        await asyncio.to_thread(_count_datagrams, rx, 1.0)  # the last frames, then the pause
        away = await asyncio.to_thread(_count_datagrams, rx, 1.0)
        # back on the same port, speaking protocol 2: the forwarder must end with the error
        srv2 = FakeServer(ws_port=ws_port, fps=60, version=(2, 0))
        await asyncio.to_thread(srv2.start)
        try:
            done, _ = await asyncio.wait({task}, timeout=20)
        finally:
            await asyncio.to_thread(srv2.stop)
        err = task.exception() if done else None
        if not done:
            task.cancel()
        return live, away, err

    live, away, err = asyncio.run(run())
    rx.close()
    assert live > 10 and away == 0
    assert isinstance(err, facerelay.VersionMismatch)


def test_log_csv_keeps_rows_under_their_header_when_the_layout_changes(tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """A server that comes back with another layout (v1.0 channels, another point set): every row
    still has the header's columns, each value under its own name."""
    from facerelay.frame import Channels, Frame, Layout, Point

    mod = _load("log_csv")
    first = Layout(points=("pupil_l", "pupil_r"), channels=("mouth_open", "eye_blink_l"), arkit=(), session="a")
    second = Layout(points=("pupil_r", "nose"), channels=("mouth_open", "gaze_x"), arkit=(), session="b")

    def frame(seq: int, layout: Layout) -> Frame:
        values = {name: 0.1 * (i + 1) for i, name in enumerate(layout.channels)}
        points = {name: Point(10.0 * (i + 1), 20.0, 0.9, True) for i, name in enumerate(layout.points)}
        return Frame(seq=seq, t_cap_us=seq * 1000, points=points, channels=Channels(values), layout=layout)

    class StubClient:
        def __init__(self, url: str, **options: object) -> None:
            self.layout = first
            self.frames = [frame(1, first), frame(2, second)]
            self.stats = type("S", (), {"lost": 0, "buffer_dropped": 0, "server_dropped": 0, "reconnects": 1})()

        def __enter__(self) -> "StubClient":
            return self

        def __exit__(self, *exc: object) -> None:
            pass

        def recv(self, timeout: float | None = None) -> Frame:
            if not self.frames:
                raise KeyboardInterrupt  # Ctrl-C: the summary is still printed, the rows kept
            return self.frames.pop(0)

    monkeypatch.setattr(mod.facerelay, "Client", StubClient)
    out = tmp_path / "log.csv"
    with pytest.raises(KeyboardInterrupt):
        mod.main(str(out), "ws://127.0.0.1:1", 30.0)
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 2
    assert rows[0]["eye_blink_l"] == "0.20000" and rows[0]["pupil_l_x"] == "10.00" and rows[0]["pupil_r_x"] == "20.00"
    # the second layout: mouth_open still under its name, eye_blink_l and pupil_l empty, gaze_x / nose left out
    assert rows[1]["mouth_open"] == "0.10000" and rows[1]["eye_blink_l"] == "" and rows[1]["pupil_l_x"] == ""
    assert rows[1]["pupil_r_x"] == "10.00" and "gaze_x" not in rows[1] and None not in rows[1]


def test_log_csv_command_line_errors_are_one_line(tmp_path: Path) -> None:
    for url, code in (("localhost:19", 2), ("ws://127.0.0.1:1", 1)):
        proc = subprocess.run([sys.executable, str(EXAMPLES / "log_csv.py"), str(tmp_path / "x.csv"), "--url", url],
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == code and "Traceback" not in proc.stderr, proc.stderr
        assert not (tmp_path / "x.csv").exists()
