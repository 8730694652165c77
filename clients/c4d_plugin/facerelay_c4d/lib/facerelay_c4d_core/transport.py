"""Connections to a FaceRelay server: UDP (default) and WebSocket, behind one small interface.

``poll(timeout)`` waits at most ``timeout`` seconds and returns the complete messages that arrived
(possibly none); ``send(data)`` sends one message; ``close()`` is idempotent.  Failures raise
:class:`TransportError` (``fatal`` = the connection is gone and must be re-opened).
"""

from __future__ import annotations

import select
import socket
import struct
import time
from typing import List, Optional, Tuple

from . import websocket as ws
from .msgpack_lite import MAX_DATAGRAM, MAX_SERVER_MESSAGE

MAX_CLIENT_MESSAGE = 16 * 1024
#: a datagram read buffer larger than the limit, so oversized datagrams are seen (and rejected) whole
_RECV_SIZE = 4096
_MAX_BATCH = 256


class TransportError(Exception):
    def __init__(self, message: str, fatal: bool = True) -> None:
        super().__init__(message)
        self.fatal = fatal


def _open(sock: Optional[socket.socket]) -> socket.socket:
    """``sock`` itself; TransportError when the connection was closed (it is None then)."""
    if sock is None:
        raise TransportError("closed")
    return sock


def _readable(sock: socket.socket, timeout: float) -> bool:
    """Wait up to ``timeout`` s for ``sock`` to be readable; TransportError if it is broken."""
    try:
        ready, _, _ = select.select([sock], [], [], max(0.0, timeout))
    except (OSError, ValueError) as exc:
        raise TransportError("select failed: %s" % exc) from None
    return bool(ready)


def _resolve(host: str, port: int, kind: int) -> Tuple[int, Tuple]:
    try:
        infos = socket.getaddrinfo(host, port, 0, kind)
    except (socket.gaierror, UnicodeError, OSError) as exc:
        raise TransportError("cannot resolve %r: %s" % (host, exc)) from None
    if not infos:
        raise TransportError("cannot resolve %r" % host)
    family, _, _, _, addr = infos[0]
    return family, addr


class UdpConnection:
    """A UDP socket "connected" to the server (so only its datagrams are received)."""

    kind = "udp"

    def __init__(self, host: str, port: int) -> None:
        family, addr = _resolve(host, port, socket.SOCK_DGRAM)
        self.address = addr
        self.sock: Optional[socket.socket] = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self.sock.setblocking(False)
            self.sock.connect(addr)
        except OSError as exc:
            self.close()
            raise TransportError("cannot open UDP socket to %s:%d: %s" % (host, port, exc)) from None
        self.oversized = 0

    def send(self, data: bytes) -> None:
        if len(data) > MAX_DATAGRAM:
            raise ValueError("datagram of %d bytes exceeds %d" % (len(data), MAX_DATAGRAM))
        if self.sock is None:
            raise TransportError("closed")
        try:
            self.sock.send(data)
        except (BlockingIOError, InterruptedError):
            pass  # a full send buffer drops this datagram, like the network could
        except ConnectionRefusedError:  # ICMP port unreachable from an earlier datagram
            raise TransportError("nothing listens on the server's UDP port", fatal=False) from None
        except OSError as exc:
            raise TransportError("UDP send failed: %s" % exc, fatal=False) from None

    def poll(self, timeout: float) -> List[bytes]:
        sock = _open(self.sock)
        if not _readable(sock, timeout):
            return []
        out: List[bytes] = []
        for _ in range(_MAX_BATCH):
            try:
                data = sock.recv(_RECV_SIZE)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:
                raise TransportError("nothing listens on the server's UDP port", fatal=False) from None
            except OSError as exc:
                raise TransportError("UDP receive failed: %s" % exc, fatal=False) from None
            out.append(data)
        return out

    def close(self) -> None:
        sock, self.sock = self.sock, None
        if sock is not None:
            try:
                sock.close()
            except OSError:
                pass


class WsConnection:
    """A WebSocket connection (RFC 6455 client) carrying binary protocol messages."""

    kind = "ws"

    def __init__(self, host: str, port: int, path: str = "/", connect_timeout: float = 3.0,
                 max_message: int = MAX_SERVER_MESSAGE) -> None:
        family, addr = _resolve(host, port, socket.SOCK_STREAM)
        self.sock: Optional[socket.socket] = socket.socket(family, socket.SOCK_STREAM)
        self.parser = ws.FrameParser(max_message)
        self.text_ignored = 0
        self.close_code: Optional[int] = None
        self._pending: List[bytes] = []
        try:
            self.sock.settimeout(connect_timeout)
            self.sock.connect(addr)
            self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            key = ws.make_key()
            self.sock.sendall(ws.build_request(host, port, path, key))
            deadline = time.monotonic() + connect_timeout
            buf = b""
            while True:
                split = ws.split_response(buf)
                if split is not None:
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TransportError("WebSocket handshake timed out")
                self.sock.settimeout(left)
                chunk = self.sock.recv(4096)
                if not chunk:
                    raise TransportError("server closed the connection during the handshake")
                buf += chunk
            head, rest = split
            ws.check_response(head, key)
            self.sock.settimeout(None)
            self.sock.setblocking(False)
            if rest:
                self._pending = self._handle(self.parser.feed(rest))
        except ws.WebSocketError as exc:
            self.close()
            raise TransportError("WebSocket handshake failed: %s" % exc) from None
        except TransportError:
            self.close()
            raise
        except OSError as exc:
            self.close()
            raise TransportError("cannot connect to ws://%s:%d%s: %s" % (host, port, path, exc)) from None

    def _send_frame(self, opcode: int, payload: bytes) -> None:
        if self.sock is None:
            raise TransportError("closed")
        data = ws.encode_frame(opcode, payload)
        try:
            self.sock.setblocking(True)
            self.sock.settimeout(2.0)
            self.sock.sendall(data)
        except OSError as exc:
            raise TransportError("WebSocket send failed: %s" % exc) from None
        finally:
            if self.sock is not None:
                try:
                    self.sock.setblocking(False)
                except OSError:
                    pass

    def send(self, data: bytes) -> None:
        if len(data) > MAX_CLIENT_MESSAGE:
            raise ValueError("message of %d bytes exceeds %d" % (len(data), MAX_CLIENT_MESSAGE))
        self._send_frame(ws.OP_BINARY, data)

    def _handle(self, messages: List[Tuple[int, bytes]]) -> List[bytes]:
        out: List[bytes] = []
        for opcode, payload in messages:
            if opcode == ws.OP_BINARY:
                out.append(payload)
            elif opcode == ws.OP_TEXT:
                self.text_ignored += 1
            elif opcode == ws.OP_PING:
                self._send_frame(ws.OP_PONG, payload)
            elif opcode == ws.OP_CLOSE:
                code = struct.unpack(">H", payload[:2])[0] if len(payload) >= 2 else ws.CLOSE_NORMAL
                self.close_code = code
                try:
                    self._send_frame(ws.OP_CLOSE, payload[:2])
                except TransportError:
                    pass
                reason = payload[2:].decode("utf-8", "replace")
                self.close()
                raise TransportError("server closed the WebSocket (%d %s)" % (code, reason))
        return out

    def poll(self, timeout: float) -> List[bytes]:
        if self._pending:
            out, self._pending = self._pending, []
            return out
        sock = _open(self.sock)
        if not _readable(sock, timeout):
            return []
        try:
            chunk = sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError as exc:
            self.close()
            raise TransportError("WebSocket receive failed: %s" % exc) from None
        if not chunk:
            self.close()
            raise TransportError("server closed the connection")
        try:
            return self._handle(self.parser.feed(chunk))
        except ws.WebSocketError as exc:
            try:
                self._send_frame(ws.OP_CLOSE, ws.close_payload(exc.close_code))
            except TransportError:
                pass
            self.close()
            raise TransportError("WebSocket protocol error: %s" % exc) from None

    def close(self) -> None:
        sock, self.sock = self.sock, None
        if sock is not None:
            try:
                sock.close()
            except OSError:
                pass

    def close_gracefully(self) -> None:
        if self.sock is not None:
            try:
                self._send_frame(ws.OP_CLOSE, ws.close_payload(ws.CLOSE_NORMAL))
            except TransportError:
                pass
        self.close()
