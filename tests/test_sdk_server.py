"""The SDK against the real server process (``python -m server --source synthetic``), both transports:
frames, control, reconnection after the server restarts, version mismatch, slow consumer.

Skips cleanly while the server (server/cli/serve.py, issue 5) is not in the tree.
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

facerelay = pytest.importorskip("facerelay", reason="SDK not installed: pip install ./clients/python_sdk")
from facerelay import AsyncClient, Backoff, ConnectionState  # noqa: E402
from facerelay.protocol import codec, messages  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SERVE = ROOT / "server" / "cli" / "serve.py"

pytestmark = [
    pytest.mark.timeout(90),
    pytest.mark.skipif(not SERVE.is_file(), reason="the live server (server/cli/serve.py, issue 5) is not in the tree"),
]
FAST = Backoff(initial=0.1, maximum=0.5, jitter=0.0)


def _free_ports() -> tuple[int, int]:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as t, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u:
        t.bind(("127.0.0.1", 0))
        for _ in range(50):
            port = t.getsockname()[1]
            try:
                u.bind(("127.0.0.1", port + 1))
                return port, port + 1
            except OSError:
                t.close()
                t = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                t.bind(("127.0.0.1", 0))
    raise RuntimeError("no free port pair")


class ServerProcess:
    """``python -m server`` on free loopback ports, restartable on the same ports."""

    def __init__(self) -> None:
        self.ws_port, self.udp_port = _free_ports()
        self.proc: subprocess.Popen[bytes] | None = None
        self.log = b""

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.ws_port}/"

    @property
    def udp_url(self) -> str:
        return f"udp://127.0.0.1:{self.udp_port}"

    def start(self) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "server", "--source", "synthetic", "--ws-port", str(self.ws_port),
             "--udp-port", str(self.udp_port), "--log-level", "WARNING"],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        )
        end = time.monotonic() + 30
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                out = self.proc.stdout.read() if self.proc.stdout else b""
                pytest.fail(f"server exited with {self.proc.returncode}: {out.decode(errors='replace')[-2000:]}")
            try:
                with socket.create_connection(("127.0.0.1", self.ws_port), timeout=0.2):
                    return
            except OSError:
                time.sleep(0.1)
        self.stop()
        pytest.fail("server did not open its WebSocket port within 30 s")

    def stop(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self.proc.stdout:
            self.log += self.proc.stdout.read()
            self.proc.stdout.close()
        self.proc = None

    def restart(self) -> None:
        self.stop()
        self.start()


@pytest.fixture(scope="module")
def server() -> Iterator[ServerProcess]:
    srv = ServerProcess()
    srv.start()
    yield srv
    srv.stop()


def _url(srv: ServerProcess, transport: str) -> str:
    return srv.ws_url if transport == "ws" else srv.udp_url


@pytest.mark.parametrize("transport", ["ws", "udp"])
def test_frames_and_control(server: ServerProcess, transport: str) -> None:
    async def main() -> None:
        async with facerelay.connect(_url(server, transport), buffer=64, open_timeout=20) as client:
            layout = client.layout
            assert layout is not None and layout.server == "facerelay" and layout.protocol_version[0] == 1
            got = []
            async for frame in client.frames():
                got.append(frame)
                if len(got) == 15:
                    break
            seqs = [f.seq for f in got]
            assert all(facerelay.seq_newer(b, a) for a, b in zip(seqs, seqs[1:]))
            tracked = [f for f in got if f.tracking]
            assert tracked, "the synthetic source should give tracked frames"
            f = tracked[-1]
            assert f.face is not None and set(f.points) == set(layout.points)
            assert any(p is not None for p in f.points.values())
            assert f.channels.head_scale is None or 0.25 <= f.channels.head_scale <= 4
            assert all(0.0 <= v <= 1.0 for v in f.arkit.values())
            status = await client.get_status()
            assert status.get("session") == layout.session
            assert await client.calibrate_neutral() == {"frames": 15}
            with pytest.raises(facerelay.ControlError) as exc:
                await client.control("no_such_operation")
            assert exc.value.code == "unknown_op"
            assert client.server_state is not None

    asyncio.run(main())


@pytest.mark.parametrize("transport", ["ws", "udp"])
def test_sync_client(server: ServerProcess, transport: str) -> None:
    seen: list[int] = []
    with facerelay.Client(_url(server, transport), on_frame=lambda f: seen.append(f.seq), open_timeout=20) as client:
        frame = client.recv(timeout=10)
        assert client.latest() is not None and frame.seq <= client.latest().seq
        assert client.get_status().get("session") == client.layout.session
    assert seen and not [t for t in threading.enumerate() if t.name.startswith("facerelay ")]


def test_slow_consumer_gets_latest_frame(server: ServerProcess) -> None:
    async def main() -> None:
        async with facerelay.connect(server.ws_url, open_timeout=20) as client:
            await client.recv(timeout=10)
            before = client.stats.frames
            await asyncio.sleep(1.0)  # not reading
            assert len(client._buffer) <= 1
            frame = await client.recv(timeout=10)
            newest = client.latest()
            assert newest is not None and not facerelay.seq_newer(frame.seq, newest.seq)
            received = client.stats.frames - before
            assert received > 3 and client.stats.buffer_dropped >= received - 2

    asyncio.run(main())


def test_version_mismatch_from_the_server() -> None:
    """The real server answers a v2 subscribe with version_mismatch; the SDK raises VersionMismatch."""
    srv = ServerProcess()
    srv.start()
    try:
        async def main() -> None:
            client = AsyncClient(srv.ws_url, open_timeout=20, backoff=FAST)
            bad = messages.Subscribe(v=(2, 0), client="future-client")
            client._conn._subscribe = codec.encode(bad)  # pretend to be a protocol-2 client
            await client.start()  # the server's hello is compatible; its answer to the subscribe is not
            try:
                with pytest.raises(facerelay.VersionMismatch):
                    await client.recv(timeout=10)
                assert client.state is ConnectionState.CLOSED and isinstance(client.error, facerelay.VersionMismatch)
            finally:
                await client.close()

        asyncio.run(main())
    finally:
        srv.stop()


@pytest.mark.parametrize("transport", ["ws", "udp"])
def test_reconnects_after_server_restart(transport: str) -> None:
    srv = ServerProcess()
    srv.start()
    states: list[ConnectionState] = []
    try:
        async def main() -> None:
            async with facerelay.connect(_url(srv, transport), backoff=FAST, on_state=states.append,
                                         open_timeout=20, stale_after=2.0) as client:
                first = await client.recv(timeout=10)
                await asyncio.to_thread(srv.restart)
                while True:
                    frame = await client.recv(timeout=30)
                    if frame.session != first.session:
                        break
                assert client.stats.reconnects >= 1 and client.state is ConnectionState.CONNECTED
                assert (await client.get_status()).get("session") == frame.session

        asyncio.run(main())
    finally:
        srv.stop()
    assert ConnectionState.RECONNECTING in states and states[-1] is ConnectionState.CLOSED
