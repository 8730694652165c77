"""SDK behaviours a QA pass found wrong: a dead WebSocket server noticed late, a refused UDP subscriber
not told why, a frame delivered after close()."""

from __future__ import annotations

import asyncio
import socket
import threading
from collections.abc import Iterator

import pytest

facerelay = pytest.importorskip("facerelay", reason="SDK not installed: pip install ./clients/python_sdk")
from facerelay import Backoff  # noqa: E402
from facerelay.asyncio import transport as async_transport  # noqa: E402
from facerelay.errors import ClientClosed, ConnectionLost  # noqa: E402
from facerelay.sync import transport as sync_transport  # noqa: E402
from facerelay.testing import FakeServer  # noqa: E402
from facerelay.url import parse_url  # noqa: E402

from protocol import codec  # noqa: E402
from protocol.messages import Error  # noqa: E402

pytestmark = pytest.mark.timeout(60)
FAST = Backoff(initial=0.05, maximum=0.2, jitter=0.0)


@pytest.fixture
def server() -> Iterator[FakeServer]:
    srv = FakeServer(fps=100).start()
    yield srv
    srv.stop()


def test_websocket_closes_wait_about_a_second_for_the_servers_handshake(server: FakeServer) -> None:
    """A connection dropped because the server went silent (``stale_after``) waited for the dead
    server's closing handshake for websockets' default 10 s: the client said "connected" for 13 s
    after a 3 s silence.  Both transports now wait CLOSE_TIMEOUT."""
    assert async_transport.CLOSE_TIMEOUT <= 2.0 and sync_transport.CLOSE_TIMEOUT <= 2.0
    url = parse_url(server.ws_url)
    t = sync_transport.WebSocketTransport.open(url, 5.0)
    try:
        assert t._ws.close_timeout == sync_transport.CLOSE_TIMEOUT
    finally:
        t.close()

    async def main() -> float:
        at = await async_transport.WebSocketTransport.open(url, 5.0)
        try:
            return at._ws.close_timeout
        finally:
            await at.close()

    assert asyncio.run(main()) == async_transport.CLOSE_TIMEOUT


class _RefusingUDPServer:
    """Answers every datagram with the error a full server sends a new UDP subscriber."""

    TEXT = "the server has its maximum of 2 UDP subscribers"

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.url = f"udp://127.0.0.1:{self.sock.getsockname()[1]}"
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        answer = codec.encode(Error(code="failed", message=self.TEXT))
        while not self._stop.is_set():
            try:
                _data, addr = self.sock.recvfrom(2048)
            except OSError:
                continue
            self.sock.sendto(answer, addr)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


def test_a_refused_udp_subscriber_is_told_why() -> None:
    """The server's reason was only in the log; the exception said "could not connect ... within 3 s"."""
    srv = _RefusingUDPServer()
    try:
        client = facerelay.Client(srv.url, open_timeout=1.0, backoff=FAST)
        with pytest.raises(ConnectionLost) as err:
            client.start()
        client.close()
        assert srv.TEXT in str(err.value)

        async def main() -> str:
            aclient = facerelay.AsyncClient(srv.url, open_timeout=1.0, backoff=FAST)
            try:
                await aclient.start()
            except ConnectionLost as exc:
                return str(exc)
            finally:
                await aclient.close()
            return ""

        assert srv.TEXT in asyncio.run(main())
    finally:
        srv.close()


@pytest.mark.parametrize("transport", ["ws", "udp"])
def test_recv_after_close_raises_even_with_a_frame_buffered(server: FakeServer, transport: str) -> None:
    url = server.ws_url if transport == "ws" else server.udp_url
    client = facerelay.Client(url, buffer=10, backoff=FAST).start()
    client.recv(timeout=5)
    client.recv(timeout=5)                                     # frames are flowing into the buffer
    client.close()
    with pytest.raises(ClientClosed):
        client.recv(timeout=1)

    async def main() -> None:
        aclient = await facerelay.AsyncClient(url, buffer=10, backoff=FAST).start()
        await aclient.recv(timeout=5)
        await aclient.recv(timeout=5)
        await aclient.close()
        with pytest.raises(ClientClosed):
            await aclient.recv(timeout=1)

    asyncio.run(main())
