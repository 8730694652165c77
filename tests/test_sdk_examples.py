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
