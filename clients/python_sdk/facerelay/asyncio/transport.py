"""asyncio transports: one WebSocket connection or one connected UDP socket, as recv/send/close."""

from __future__ import annotations

import asyncio
import logging
import socket
from typing import Protocol, cast

from websockets.asyncio.client import ClientConnection, connect as ws_connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from .._version import __version__
from ..errors import ConnectionLost
from ..protocol import codec
from ..url import ServerURL

#: seconds a close waits for the server's closing handshake (websockets' default is 10): a
#: connection closed because the server went silent (``stale_after``) would otherwise stay
#: "connected" for 10 s more before the client reconnects
CLOSE_TIMEOUT = 1.0

log = logging.getLogger("facerelay")

#: datagrams buffered between the socket and the client loop before new ones are dropped
UDP_QUEUE = 1024


class AsyncTransport(Protocol):
    async def recv(self, timeout: float) -> bytes | None:
        """The next message, None after ``timeout`` seconds; raises ConnectionLost when closed."""

    async def send(self, data: bytes) -> None: ...

    async def close(self) -> None: ...


class WebSocketTransport:
    """A binary-message WebSocket connection (``websockets`` asyncio implementation)."""

    def __init__(self, ws: ClientConnection) -> None:
        self._ws = ws

    @classmethod
    async def open(cls, url: ServerURL, timeout: float | None) -> WebSocketTransport:
        try:
            ws = await ws_connect(
                url.url, max_size=codec.MAX_SERVER_MESSAGE, open_timeout=timeout, compression=None,
                user_agent_header=f"facerelay-python/{__version__}", max_queue=64, close_timeout=CLOSE_TIMEOUT,
            )
        except (InvalidURI, InvalidHandshake, OSError, asyncio.TimeoutError) as exc:
            raise ConnectionLost(f"cannot connect to {url.url}: {exc or type(exc).__name__}") from exc
        return cls(ws)

    async def recv(self, timeout: float) -> bytes | None:
        try:
            data = await asyncio.wait_for(self._ws.recv(), timeout)
        except asyncio.TimeoutError:
            return None
        except ConnectionClosed as exc:
            raise ConnectionLost(f"connection closed ({exc})") from exc
        if isinstance(data, str):  # protocol messages are binary; a text one is malformed
            return b""
        return data

    async def send(self, data: bytes) -> None:
        try:
            await self._ws.send(data)
        except ConnectionClosed as exc:
            raise ConnectionLost(f"connection closed ({exc})") from exc

    async def close(self) -> None:
        await self._ws.close()


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.queue: asyncio.Queue[bytes | Exception] = asyncio.Queue(UDP_QUEUE)
        self.dropped = 0

    def _put(self, item: bytes | Exception) -> None:
        try:
            self.queue.put_nowait(item)
        except asyncio.QueueFull:
            self.dropped += 1

    def datagram_received(self, data: bytes, addr: object) -> None:
        self._put(data)

    def error_received(self, exc: Exception) -> None:
        self._put(exc)  # e.g. ConnectionRefusedError: nothing listens on the server port

    def connection_lost(self, exc: Exception | None) -> None:
        self._put(exc or ConnectionLost("UDP socket closed"))


class UDPTransport:
    """A UDP socket connected to the server address (datagrams from others are discarded by the OS)."""

    def __init__(self, transport: asyncio.DatagramTransport, proto: _Datagrams) -> None:
        self._transport = transport
        self._proto = proto

    @classmethod
    async def open(cls, url: ServerURL, timeout: float | None) -> UDPTransport:
        loop = asyncio.get_running_loop()
        try:
            infos = await loop.getaddrinfo(url.host, url.port, type=socket.SOCK_DGRAM)
            family, _, _, _, addr = infos[0]
            # (an IPv6 address is a 4-tuple with flow info and scope, which asyncio accepts too)
            transport, proto = await loop.create_datagram_endpoint(
                _Datagrams, remote_addr=cast("tuple[str, int]", addr), family=family)
        except OSError as exc:
            raise ConnectionLost(f"cannot open UDP socket to {url.host}:{url.port}: {exc}") from exc
        return cls(transport, proto)

    @property
    def dropped(self) -> int:
        return self._proto.dropped

    async def recv(self, timeout: float) -> bytes | None:
        try:
            item = await asyncio.wait_for(self._proto.queue.get(), timeout)
        except asyncio.TimeoutError:
            return None
        if isinstance(item, Exception):
            raise ConnectionLost(f"UDP: {item}") from item
        return item

    async def send(self, data: bytes) -> None:
        if self._transport.is_closing():
            raise ConnectionLost("UDP socket closed")
        self._transport.sendto(data)

    async def close(self) -> None:
        self._transport.close()


async def open_transport(url: ServerURL, timeout: float | None) -> WebSocketTransport | UDPTransport:
    """Open the transport the URL names; raises ConnectionLost on failure."""
    if url.transport == "udp":
        return await UDPTransport.open(url, timeout)
    return await WebSocketTransport.open(url, timeout)
