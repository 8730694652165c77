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

Everything refused or dropped is counted (``hub.status()`` ``dropped`` / ``refused`` /
``client_errors``) and logged without flooding: refusals at most once per 10 s per kind with a
count, a client's first invalid message at once and the later ones as counts (every 10 s and at
disconnect).  A request that is not GET gets 405 (the library would close it without an answer).
"""

from __future__ import annotations

import asyncio
import fcntl
import logging
import re
import socket
import sys
import time
from collections import Counter
from typing import TYPE_CHECKING, Any

from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.protocol import State

from protocol.codec import MAX_CLIENT_MESSAGE, ProtocolError, VersionError, decode, encode
from protocol.messages import Control, Error, Subscribe, Unsubscribe

from server.hub.hub import Hub, Peer
from server.hub.subscriber import Subscriber
from server.logutil import LogLimiter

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

#: a client's invalid messages after its first are logged as a count at most this often (s)
ERROR_REPORT_S = 10.0
#: first invalid messages of clients logged one by one per 10 s (then summarised)
FIRST_ERRORS_LOGGED = 20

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

    def __init__(self, ws: ServerConnection, hub: Hub, settings: "ServerSettings",
                 owner: "WebSocketTransport | None" = None) -> None:
        addr = ws.remote_address or ("?", 0)
        super().__init__(key=f"{addr[0]}:{addr[1]}#{id(ws):x}")
        self.ws = ws
        self.hub = hub
        self.settings = settings
        #: the transport, which counts and logs refusals and errors for all clients
        self.owner = owner
        self.preview_fps = settings.preview_fps
        self.preview_width = settings.preview_width
        self.subscribed = False
        self.pending: bytes | None = None
        self.behind_since: float | None = None
        self.errors_in_a_row = 0
        #: invalid messages from this client, by code; after the first (logged by the transport)
        #: they are logged as counts, at most every ERROR_REPORT_S and when the client goes
        self.errors: Counter[str] = Counter()
        self.error_log = LogLimiter(log, interval=ERROR_REPORT_S, burst=0,
                                    clock=(lambda: owner.log_clock()) if owner is not None else time.monotonic)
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
    def kill(self, code: str, message: str, close_code: int = CLOSE_POLICY, request_id: int | None = None) -> None:
        """Send a fatal error (without waiting for the client) and close the connection."""
        if self.doomed:
            return
        if self.ws.protocol.state is State.OPEN:
            try:
                self._write(encode(Error(code=code, message=message[:512], id=request_id, fatal=True)))
            except Exception:
                log.debug("could not write the fatal error", exc_info=True)
        self.doomed = True
        self.pending = None
        if self.owner is not None:
            self.owner.on_kill(self, code, message)
        else:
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
        self.note_error(code, message)
        self.reply(encode(Error(code=code, message=message[:512], id=request_id, fatal=False)))
        if self.errors_in_a_row >= MAX_ERRORS_IN_A_ROW:
            self.kill("bad_message", f"{self.errors_in_a_row} invalid messages in a row", CLOSE_POLICY)

    def note_error(self, code: str, message: str) -> None:
        """Count an invalid message; log the client's first one, the later ones as counts."""
        self.errors[code] += 1
        if self.owner is not None:
            self.owner.client_errors[code] += 1
        if sum(self.errors.values()) == 1:
            text = ("client %s sent an invalid message: %s: %s (its further ones are counted, "
                    "logged at most every %g s)")
            args = (self.describe(), code, message[:200], ERROR_REPORT_S)
            if self.owner is not None:  # bounded for all clients together (a flood of new clients)
                self.owner.first_error_log.log("first", text, *args, detail=code)
            else:
                log.info(text, *args)
            return
        self.error_log.labels["invalid"] = f"client {self.describe()}: invalid messages"
        self.error_log.log("invalid", "", detail=code)

    def report_errors(self, force: bool = False) -> None:
        """Log the invalid messages not reported yet, if ERROR_REPORT_S have passed (or ``force``)."""
        self.error_log.flush(force=force)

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
            self.kill("version_mismatch", exc.message, CLOSE_PROTOCOL, exc.request_id)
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
                try:
                    data = encode(answer)
                except ProtocolError as exc:  # e.g. a value msgpack cannot carry: still answer
                    log.warning("control %s: the answer could not be encoded: %s", msg.op, exc.message)
                    data = encode(Error(code="failed", id=msg.id, message=f"{msg.op} ran, but its answer "
                                        f"could not be encoded: {exc.message}"[:512]))
                self.reply(data)
        elif isinstance(msg, Unsubscribe):
            if self.subscribed:
                self.subscribed = False
                self.preview_on = False
                self.hub.remove(self)
        elif isinstance(msg, Error):
            text, args = "client %s reported error %s: %s", (self.describe(), msg.code, msg.message)
            if self.owner is not None:
                self.owner.reported_log.log("reported", text, *args, detail=msg.code)
            else:
                log.info(text, *args)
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


_METHOD = re.compile(rb"^[A-Z][A-Z_-]{0,19} ")


class _HttpConnection(ServerConnection):
    """A connection that answers a request that is not GET with 405 Method Not Allowed.

    The library parses the request line itself and closes requests with a body (a POST) without
    any response; this looks at the first bytes before the library does.  ``owner`` is the
    transport (set on a subclass per transport).
    """

    owner: "WebSocketTransport"
    _sniffed = False
    _head = b""

    def data_received(self, data: bytes) -> None:
        if self._sniffed:
            super().data_received(data)
            return
        head = self._head + data
        if b" " not in head[:21] and len(head) < 21:  # not yet the whole method name
            self._head = head
            return
        self._sniffed, self._head = True, b""
        if _METHOD.match(head) and not head.startswith(b"GET "):
            self._refuse_method(head.split(b" ", 1)[0].decode("ascii"))
            return  # the rest (a body) is discarded by the protocol after its response
        super().data_received(head)

    def eof_received(self) -> bool | None:
        if not self._sniffed and self._head:
            self._sniffed, head, self._head = True, self._head, b""
            super().data_received(head)
        return super().eof_received()

    def _refuse_method(self, method: str) -> None:
        response = self.protocol.reject(405, f"{method} is not allowed here: this port answers GET "
                                             f"(the preview page, /status.json, WebSocket)\n")
        response.headers["Allow"] = "GET"
        response.headers["Server"] = "facerelay"
        self.protocol.send_response(response)
        self.send_data()
        addr = self.transport.get_extra_info("peername") if self.transport is not None else None
        self.owner.on_refused_method(method, addr)


class WebSocketTransport:
    """The WebSocket server; also answers plain HTTP on the same port (the preview page)."""

    def __init__(self, hub: Hub, settings: "ServerSettings", site: StaticSite | None = None) -> None:
        self.hub = hub
        self.settings = settings
        self.site = site or StaticSite()
        self.server: Any = None
        self.clients: set[WsClient] = set()
        self.port = 0
        #: the log limiters' clock (this transport's and its clients'; tests replace it)
        self.log_clock = time.monotonic
        #: connections refused with 503 (``--ws-max-clients``)
        self.rejected = 0
        #: requests refused with 405 (not GET); subscribers refused for want of the token;
        #: clients dropped as too slow; invalid messages from clients, by error code
        self.refused_method = 0
        self.unauthorized = 0
        self.too_slow = 0
        self.client_errors: Counter[str] = Counter()
        self.refusal_log = LogLimiter(log, level=logging.WARNING, labels={
            "ws_max_clients": "WebSocket connections refused (503, --ws-max-clients)",
            "http_method": "HTTP requests refused (405, not GET)"})
        self.drop_log = LogLimiter(log, level=logging.WARNING, burst=10,
                                   labels={"dropped": "WebSocket clients dropped"})
        self.first_error_log = LogLimiter(log, burst=FIRST_ERRORS_LOGGED, labels={
            "first": "WebSocket clients that sent a first invalid message (not logged one by one)"})
        self.reported_log = LogLimiter(log, burst=10, labels={"reported": "errors reported by WebSocket clients"})
        self._limiters = (self.refusal_log, self.drop_log, self.first_error_log, self.reported_log)
        for limiter in self._limiters:
            limiter.clock = lambda: self.log_clock()
        hub.add_status_provider(self.fill_status)
        hub.add_housekeeping(self.housekeeping)

    # ---- counting and logging --------------------------------------------------------------------
    def fill_status(self, status: dict[str, Any]) -> None:
        status["dropped"]["ws_too_slow"] = self.too_slow
        refused = status["refused"]
        refused["ws_max_clients"] = self.rejected
        refused["ws_unauthorized"] = self.unauthorized
        refused["http_method"] = self.refused_method
        errors = status["client_errors"]
        errors["ws"] = dict(self.client_errors)
        errors["http_not_found"] = self.site.refused

    def housekeeping(self) -> None:
        for limiter in self._limiters:
            limiter.flush()
        for client in list(self.clients):
            client.report_errors()

    def on_kill(self, client: WsClient, code: str, message: str) -> None:
        if code == "too_slow":
            self.too_slow += 1
        elif code == "unauthorized":
            self.unauthorized += 1
        elif code != "shutting_down":
            self.client_errors[code] += 1  # a fatal protocol error (too_large, version_mismatch, ...)
        self.drop_log.log("dropped", "dropping %s: %s (%s)", client.describe(), code, message, detail=code)

    def on_refused_method(self, method: str, addr: Any) -> None:
        self.refused_method += 1
        where = f"{addr[0]}:{addr[1]}" if isinstance(addr, tuple) and len(addr) >= 2 else "?"
        self.refusal_log.log("http_method", "refused an HTTP %s request from %s with 405 (only GET is served)",
                             method[:20], where, detail=method[:20])

    async def start(self) -> None:
        self.server = await serve(
            self._handler,
            self.settings.host,
            self.settings.ws_port,
            process_request=self._process_request,
            create_connection=type("FaceRelayConnection", (_HttpConnection,), {"owner": self}),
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
                addr = connection.remote_address or ("?", 0)
                self.refusal_log.log("ws_max_clients", "refused a WebSocket connection from %s:%s with 503: "
                                     "%d clients is the maximum (--ws-max-clients)", addr[0], addr[1],
                                     self.settings.ws_max_clients)
                return connection.respond(503, "too many clients\n")
            return None
        return self.site.respond(connection, request, self.hub)

    async def _handler(self, ws: ServerConnection) -> None:
        client = WsClient(ws, self.hub, self.settings, owner=self)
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
            client.report_errors(force=True)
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
        if self.server is not None:
            clients = list(self.clients)
            await asyncio.gather(*(self._close_one(c) for c in clients), return_exceptions=True)
            self.server.close()
            try:
                await asyncio.wait_for(self.server.wait_closed(), timeout=3.0)
            except asyncio.TimeoutError:
                log.warning("websocket server did not close in time")
        # the counts not logged yet (the last clients' "unsubscribed" lines too)
        for limiter in self._limiters:
            limiter.flush(force=True)
        self.hub.flush_logs()

    async def _close_one(self, client: WsClient) -> None:
        try:
            await asyncio.wait_for(client.ws.close(CLOSE_GOING_AWAY, "server shutting down"), timeout=2.0)
        except (asyncio.TimeoutError, Exception):
            if client.ws.transport is not None:
                client.ws.transport.abort()
