"""Blocking transports: a WebSocket connection (``websockets.sync``) or a connected UDP socket."""

from __future__ import annotations

import socket
from typing import Protocol

from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
from websockets.sync.client import ClientConnection, connect as ws_connect

from .._version import __version__
from ..errors import ConnectionLost
from ..protocol import codec
from ..url import ServerURL

#: seconds a close waits for the server's closing handshake (websockets' default is 10): a
#: connection closed because the server went silent (``stale_after``) would otherwise stay
#: "connected" for 10 s more before the client reconnects
CLOSE_TIMEOUT = 1.0


class SyncTransport(Protocol):
    def recv(self, timeout: float) -> bytes | None:
        """The next message, None after ``timeout`` seconds; raises ConnectionLost when closed."""

    def send(self, data: bytes) -> None: ...

    def close(self) -> None: ...


class WebSocketTransport:
    """A binary-message WebSocket connection (thread-safe send)."""

    def __init__(self, ws: ClientConnection) -> None:
        self._ws = ws

    @classmethod
    def open(cls, url: ServerURL, timeout: float | None) -> WebSocketTransport:
        try:
            ws = ws_connect(url.url, max_size=codec.MAX_SERVER_MESSAGE, open_timeout=timeout, compression=None,
                            user_agent_header=f"facerelay-python/{__version__}", max_queue=64,
                            close_timeout=CLOSE_TIMEOUT)
            # entering the context gives the connection whether connect() returned it (websockets < 18)
            # or a connecter (the announced future default); it also avoids the 17.x legacy warning
            ws = ws.__enter__()
        except (InvalidURI, InvalidHandshake, OSError, TimeoutError) as exc:
            raise ConnectionLost(f"cannot connect to {url.url}: {exc or type(exc).__name__}") from exc
        return cls(ws)

    def recv(self, timeout: float) -> bytes | None:
        try:
            data = self._ws.recv(timeout=timeout)
        except TimeoutError:
            return None
        except ConnectionClosed as exc:
            raise ConnectionLost(f"connection closed ({exc})") from exc
        if isinstance(data, str):
            return b""  # protocol messages are binary; a text one is malformed
        return data

    def send(self, data: bytes) -> None:
        try:
            self._ws.send(data)
        except ConnectionClosed as exc:
            raise ConnectionLost(f"connection closed ({exc})") from exc

    def close(self) -> None:
        self._ws.close()


class UDPTransport:
    """A UDP socket connected to the server address."""

    def __init__(self, sock: socket.socket) -> None:
        self._sock = sock

    @classmethod
    def open(cls, url: ServerURL, timeout: float | None) -> UDPTransport:
        try:
            family, _, _, _, addr = socket.getaddrinfo(url.host, url.port, type=socket.SOCK_DGRAM)[0]
            sock = socket.socket(family, socket.SOCK_DGRAM)
            try:
                sock.connect(addr)
            except OSError:
                sock.close()
                raise
        except OSError as exc:
            raise ConnectionLost(f"cannot open UDP socket to {url.host}:{url.port}: {exc}") from exc
        return cls(sock)

    def recv(self, timeout: float) -> bytes | None:
        self._sock.settimeout(max(timeout, 1e-3))
        try:
            return self._sock.recv(65536)
        except TimeoutError:
            return None
        except OSError as exc:  # ConnectionRefusedError (ICMP), closed socket
            raise ConnectionLost(f"UDP: {exc}") from exc

    def send(self, data: bytes) -> None:
        try:
            self._sock.send(data)
        except OSError as exc:
            raise ConnectionLost(f"UDP: {exc}") from exc

    def close(self) -> None:
        self._sock.close()


def open_transport(url: ServerURL, timeout: float | None) -> WebSocketTransport | UDPTransport:
    """Open the transport the URL names; raises ConnectionLost on failure."""
    if url.transport == "udp":
        return UDPTransport.open(url, timeout)
    return WebSocketTransport.open(url, timeout)
