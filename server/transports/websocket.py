"""WebSocket transport (the ``websockets`` asyncio server), plus the preview page over HTTP.

Per connection: ``hello`` at once; ``subscribe`` makes it a hub subscriber; ``control`` is
answered by ``ack``/``error``.  Every protocol message is one binary WebSocket message.

Fan-out never waits on a client: frames are written without awaiting (like
``websockets.broadcast``) only while the connection's user-space write buffer is below
``FRAME_HIGH_WATER``; otherwise the frame goes into the client's one-frame slot (the newest
replaces the older, which is counted in ``dropped``) and is flushed when the buffer drains.
A client whose buffer stays full for ``--ws-max-behind`` seconds gets ``error too_slow``
(fatal) and is disconnected.  The kernel send buffer is made small (``--ws-sndbuf``) so a
client that stops reading is noticed within a second or two instead of after megabytes.
"""

from __future__ import annotations

import asyncio
import fcntl
import logging
import socket
import sys
import time
from typing import TYPE_CHECKING, Any

from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.protocol import State

from protocol.codec import MAX_CLIENT_MESSAGE, ProtocolError, VersionError, decode, encode
from protocol.messages import Control, Error, Subscribe, Unsubscribe

from server.hub.hub import Hub, Peer
from server.hub.subscriber import Subscriber

from .http import StaticSite

if TYPE_CHECKING:
    from server.config import ServerSettings

log = logging.getLogger(__name__)

#: frames/previews are skipped while this much is waiting in user space
FRAME_HIGH_WATER = 16 * 1024
#: frames are also skipped while this much sits unacknowledged in the KERNEL send queue (Linux
#: TIOCOUTQ), so a client that stops reading is noticed after ~16 KiB instead of after the
#: kernel buffers filled (which takes seconds at 60 fps); in-flight previews are added to it
OUTQ_HIGH_WATER = 16 * 1024
_TIOCOUTQ = 0x5411 if sys.platform.startswith("linux") else None
#: beyond this even hello/state/ack/error are not queued: the client is dropped as too slow
HARD_LIMIT = 2 * 1024 * 1024
#: the library refuses (close 1009) messages beyond this; between 16 KiB and this we answer too_large
LIBRARY_MAX_SIZE = 4 * MAX_CLIENT_MESSAGE
#: protocol errors in a row before a client is dropped as abusive
MAX_ERRORS_IN_A_ROW = 100

CLOSE_PROTOCOL = 1002
CLOSE_POLICY = 1008
CLOSE_TOO_BIG = 1009
CLOSE_GOING_AWAY = 1001


_last_payload: bytes = b""
_last_frame: bytes = b""


def binary_frame(payload: bytes) -> bytes:
    """An unmasked, final, binary WebSocket frame (RFC 6455 5.2) holding ``payload``.

    Built once per message and reused for every client (a one-entry cache: fan-out hands the
    same bytes object to every subscriber in turn).
    """
    global _last_payload, _last_frame
    if payload is _last_payload:
        return _last_frame
    n = len(payload)
    if n < 126:
        header = bytes((0x82, n))
    elif n < 65536:
        header = bytes((0x82, 126)) + n.to_bytes(2, "big")
    else:
        header = bytes((0x82, 127)) + n.to_bytes(8, "big")
    _last_payload, _last_frame = payload, header + payload
    return _last_frame


class WsClient(Subscriber):
    transport = "ws"

    def __init__(self, ws: ServerConnection, hub: Hub, settings: "ServerSettings") -> None:
        addr = ws.remote_address or ("?", 0)
        super().__init__(key=f"{addr[0]}:{addr[1]}#{id(ws):x}")
        self.ws = ws
        self.hub = hub
        self.settings = settings
        self.preview_fps = settings.preview_fps
        self.preview_width = settings.preview_width
        self.subscribed = False
        self.pending: bytes | None = None
        self.behind_since: float | None = None
        self.preview_dropped = 0
        self.errors_in_a_row = 0
        self.doomed = False
        self._close_task: asyncio.Future[None] | None = None
        self._fd: int | None = None
        self._last_preview_size = 0
        self._kernel_full = False
        if _TIOCOUTQ is not None and ws.transport is not None:
            sock = ws.transport.get_extra_info("socket")
            self._fd = sock.fileno() if sock is not None else None

    # ---- writing (never awaits) --------------------------------------------------------------
    def _buffered(self) -> int:
        transport = self.ws.transport
        if transport is None or transport.is_closing():
            return HARD_LIMIT + 1
        return transport.get_write_buffer_size()

    def _kernel_queued(self) -> int:
        if self._fd is None:
            return 0
        try:
            return int.from_bytes(fcntl.ioctl(self._fd, _TIOCOUTQ, b"\0\0\0\0"), sys.byteorder)
        except OSError:
            self._fd = None
            return 0

    def _congested(self, recheck_kernel: bool = False) -> bool:
        """True while frames cannot go out now (the client is not taking them).

        The kernel queue is read (one ioctl) only on ``recheck_kernel`` -- the 20 Hz poll and
        after a preview -- not per frame; between checks the last answer holds.
        """
        if recheck_kernel:
            self._kernel_full = self._kernel_queued() > OUTQ_HIGH_WATER + self._last_preview_size
        return self._kernel_full or self._buffered() > FRAME_HIGH_WATER

    def _open(self) -> bool:
        return not self.doomed and self.ws.protocol.state is State.OPEN

    def _write(self, data: bytes) -> None:
        transport = self.ws.transport
        if transport is None or transport.is_closing():
            return
        # the same pre-built binary frame for every client (server frames are unmasked and we
        # never fragment or compress), written straight to the transport as websockets'
        # broadcast() does via its protocol object; the library flushes its own output (pings,
        # close) immediately, so nothing of it is pending and the order is kept
        transport.write(binary_frame(data))

    def offer_frame(self, data: bytes) -> None:
        if not self._open():
            return
        if self.pending is not None or self._congested():
            if self.pending is not None:
                self.dropped += 1
            self.pending = data
            if self.behind_since is None:
                self.behind_since = time.monotonic()
            self._flush()
            return
        self._write(data)
        self.frames_sent += 1

    def _flush(self) -> None:
        congested = self._congested(recheck_kernel=True)
        if self.pending is not None and not congested:
            data, self.pending = self.pending, None
            self._write(data)
            self.frames_sent += 1
            congested = self._congested(recheck_kernel=True)
        if self.pending is None and not congested:
            self.behind_since = None

    def offer_preview(self, data: bytes) -> None:
        if not self._open():
            return
        if self._congested(recheck_kernel=True):
            self.preview_dropped += 1
            return
        self._last_preview_size = len(data)
        self._write(data)

    def send(self, data: bytes) -> None:
        if not self._open():
            return
        if self._buffered() > HARD_LIMIT:
            self.kill("too_slow", "the client does not read: its send buffer is full")
            return
        self._write(data)

    def poll(self, now: float) -> bool:
        if self.doomed or self.ws.protocol.state is not State.OPEN:
            return False
        self._flush()
        if self.behind_since is not None and now - self.behind_since > self.settings.ws_max_behind:
            self.kill("too_slow", f"more than {self.settings.ws_max_behind:g} s behind; disconnected")
            return False
        return True

    # ---- closing -------------------------------------------------------------------------------
    def kill(self, code: str, message: str, close_code: int = CLOSE_POLICY) -> None:
        """Send a fatal error (without waiting for the client) and close the connection."""
        if self.doomed:
            return
        if self.ws.protocol.state is State.OPEN:
            try:
                self._write(encode(Error(code=code, message=message[:512], fatal=True)))
            except Exception:
                log.debug("could not write the fatal error", exc_info=True)
        self.doomed = True
        self.pending = None
        log.warning("dropping %s: %s (%s)", self.describe(), code, message)
        self._close_task = asyncio.ensure_future(self._close(close_code, code))

    async def _close(self, close_code: int, reason: str) -> None:
        try:
            await asyncio.wait_for(self.ws.close(close_code, reason[:120]), timeout=2.0)
        except (asyncio.TimeoutError, Exception):
            pass
        if self.ws.transport is not None:
            self.ws.transport.abort()  # no-op when already closed; frees a client that never reads

    # ---- reading -------------------------------------------------------------------------------
    def reply(self, data: bytes) -> None:
        self.send(data)

    def error(self, code: str, message: str, request_id: int | None = None) -> None:
        self.errors_in_a_row += 1
        self.reply(encode(Error(code=code, message=message[:512], id=request_id, fatal=False)))
        if self.errors_in_a_row >= MAX_ERRORS_IN_A_ROW:
            self.kill("bad_message", f"{self.errors_in_a_row} invalid messages in a row", CLOSE_POLICY)

    async def handle(self, message: Any) -> None:
        if self.doomed:
            return
        if isinstance(message, str):
            self.error("malformed", "text frames are not protocol messages: send msgpack in binary frames")
            return
        if len(message) > MAX_CLIENT_MESSAGE:
            self.kill("too_large", f"{len(message)} bytes exceeds the {MAX_CLIENT_MESSAGE}-byte limit", CLOSE_TOO_BIG)
            return
        try:
            msg = decode(message, max_size=MAX_CLIENT_MESSAGE)
        except VersionError as exc:
            self.kill("version_mismatch", exc.message, CLOSE_PROTOCOL)
            return
        except ProtocolError as exc:
            self.error(exc.code, exc.message, exc.request_id)
            return
        self.errors_in_a_row = 0
        if isinstance(msg, Subscribe):
            self.on_subscribe(msg)
        elif isinstance(msg, Control):
            answer = await self.hub.control(msg, Peer("ws", self.key, self if self.subscribed else None))
            if not self.doomed:
                self.reply(encode(answer))
        elif isinstance(msg, Unsubscribe):
            if self.subscribed:
                self.subscribed = False
                self.preview_on = False
                self.hub.remove(self)
        elif isinstance(msg, Error):
            log.info("client %s reported error %s: %s", self.describe(), msg.code, msg.message)
        else:
            self.error("bad_message", f"a client does not send {msg.type!r} messages")

    def on_subscribe(self, msg: Subscribe) -> None:
        if self.settings.read_token_required and not self.hub.token_ok(msg.token):
            self.kill("unauthorized", "this server requires a token to subscribe", CLOSE_POLICY)
            return
        self.client = msg.client
        self.streams = msg.streams
        self.preview_on = bool(msg.preview) and self.hub.preview is not None
        if not self.subscribed:
            self.subscribed = True
            self.hub.add(self)
        else:
            self.hub.send_state(self)


class WebSocketTransport:
    """The WebSocket server; also answers plain HTTP on the same port (the preview page)."""

    def __init__(self, hub: Hub, settings: "ServerSettings", site: StaticSite | None = None) -> None:
        self.hub = hub
        self.settings = settings
        self.site = site or StaticSite()
        self.server: Any = None
        self.clients: set[WsClient] = set()
        self.port = 0
        self.rejected = 0

    async def start(self) -> None:
        self.server = await serve(
            self._handler,
            self.settings.host,
            self.settings.ws_port,
            process_request=self._process_request,
            max_size=LIBRARY_MAX_SIZE,
            max_queue=16,
            write_limit=FRAME_HIGH_WATER,
            ping_interval=20,
            ping_timeout=20,
            close_timeout=2,
            compression=None,
            server_header="facerelay",
        )
        sock = next(iter(self.server.sockets))
        self.port = sock.getsockname()[1]

    def _process_request(self, connection: ServerConnection, request: Any) -> Any:
        upgrade = request.headers.get("Upgrade", "")
        if upgrade.lower() == "websocket":
            if len(self.clients) >= self.settings.ws_max_clients:
                self.rejected += 1
                return connection.respond(503, "too many clients\n")
            return None
        return self.site.respond(connection, request, self.hub)

    async def _handler(self, ws: ServerConnection) -> None:
        client = WsClient(ws, self.hub, self.settings)
        self.clients.add(client)
        try:
            sock = ws.transport.get_extra_info("socket") if ws.transport is not None else None
            if sock is not None and self.settings.ws_sndbuf > 0:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.settings.ws_sndbuf)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:
            log.debug("could not tune the client socket", exc_info=True)
        log.debug("connection from %s", client.key)
        try:
            if self.hub.closing:
                client.kill("shutting_down", "the server is shutting down", CLOSE_GOING_AWAY)
                return
            client.reply(self.hub.hello_bytes())
            async for message in ws:
                await client.handle(message)
                if client.doomed:
                    break
        except ConnectionClosed:
            pass
        except Exception:
            log.exception("websocket handler failed for %s", client.describe())
        finally:
            self.clients.discard(client)
            if client.subscribed:
                self.hub.remove(client)
            if client.doomed:
                # wait for the close task (bounded) so the handler does not return before it
                try:
                    await asyncio.wait_for(ws.wait_closed(), timeout=3.0)
                except (asyncio.TimeoutError, Exception):
                    pass

    async def close(self) -> None:
        """After the hub sent the closing state: close every connection (1001), then the server."""
        if self.server is None:
            return
        clients = list(self.clients)
        await asyncio.gather(*(self._close_one(c) for c in clients), return_exceptions=True)
        self.server.close()
        try:
            await asyncio.wait_for(self.server.wait_closed(), timeout=3.0)
        except asyncio.TimeoutError:
            log.warning("websocket server did not close in time")

    async def _close_one(self, client: WsClient) -> None:
        try:
            await asyncio.wait_for(client.ws.close(CLOSE_GOING_AWAY, "server shutting down"), timeout=2.0)
        except (asyncio.TimeoutError, Exception):
            if client.ws.transport is not None:
                client.ws.transport.abort()
