"""The sans-I/O core: a FaceRelay client connection as a state machine (no sockets, no threads, no clock).

Feed it what arrives (:meth:`ClientConnection.receive`), call :meth:`~ClientConnection.tick` when
:meth:`~ClientConnection.next_deadline` passes, and send what :meth:`~ClientConnection.data_to_send`
returns.  It handles ``hello``/``subscribe``, version checks, UDP renewals, sequence ordering
(serial-number arithmetic), duplicate and late frame dropping, gap counting, control request/answer
matching with timeouts and UDP retries (same id), and silence detection.  Times are
``time.monotonic()`` seconds unless passed in explicitly; wall-clock receipt times are seconds since
the epoch.  The asyncio and sync clients are thin I/O loops around this class.
"""

from __future__ import annotations

import logging
import random
import time
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Literal, Union

from pydantic import ValidationError

from ._version import __version__
from ._wire import decode_server
from .errors import (
    ClientClosed, ConnectionLost, ControlError, ControlTimeout, FaceRelayError, ServerError, VersionMismatch,
)
from .frame import Frame, Layout, ServerState
from .protocol import codec, messages
from .protocol.names import PROTOCOL_VERSION
from .seq import SEQ_MOD, SeqTracker

log = logging.getLogger("facerelay")

Transport = Literal["ws", "udp"]
DEFAULT_CLIENT_NAME = f"facerelay-python/{__version__}"


class ConnectionState(str, Enum):
    """Where a client is in its life (``client.state``; passed to ``on_state`` callbacks)."""

    CONNECTING = "connecting"      # first connection attempt in progress
    CONNECTED = "connected"        # hello received, subscribed: frames flow
    RECONNECTING = "reconnecting"  # the connection was lost; retrying with back-off
    CLOSED = "closed"              # closed by the application, or gave up (see client.error)


@dataclass
class Stats:
    """Counters of a client (cumulative over reconnections)."""

    #: frames accepted and handed to the application
    frames: int = 0
    #: frames dropped because their seq equals the newest one's (UDP duplicates)
    duplicates: int = 0
    #: frames dropped because they are older than the newest one (UDP reordering)
    late: int = 0
    #: sequence numbers skipped over: frames lost in the network or while disconnected
    lost: int = 0
    #: messages that could not be decoded (dropped)
    malformed: int = 0
    #: frames that arrived before any hello (cannot be interpreted; dropped)
    before_hello: int = 0
    #: frames the server skipped for this subscriber, as last reported by state.dropped
    server_dropped: int = 0
    #: frames dropped locally because the application read too slowly (buffer / latest-frame slot)
    buffer_dropped: int = 0
    #: successful connections after the first
    reconnects: int = 0
    #: control requests re-sent (UDP)
    control_retries: int = 0
    #: answers to control requests nobody waits for any more (late duplicates over UDP)
    stray_answers: int = 0


# ---- events -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class HelloReceived:
    """A ``hello`` arrived: first on this connection, or the server session/layout changed."""

    layout: Layout
    #: first hello this client ever got
    first: bool
    #: the server restarted (another session id) since the previous hello
    session_changed: bool
    #: first hello on the current transport connection (a (re)connection completed)
    new_connection: bool = True


@dataclass(frozen=True)
class FrameReceived:
    frame: Frame


@dataclass(frozen=True)
class StateReceived:
    state: ServerState


@dataclass(frozen=True)
class ControlAnswered:
    """A control request finished: ``result`` on ack, else ``error`` (ControlError, ControlTimeout, ...)."""

    request_id: int
    op: str
    result: dict[str, Any] | None = None
    error: FaceRelayError | None = None


@dataclass(frozen=True)
class ServerErrorReceived:
    """A non-fatal-to-the-client server error not tied to a request (fatal ones drop the connection)."""

    error: ServerError


@dataclass(frozen=True)
class Fatal:
    """Reconnecting cannot help (incompatible version, not authorised): the client must stop."""

    error: FaceRelayError


@dataclass(frozen=True)
class Stale:
    """Nothing arrived for ``silent_for`` seconds (several heartbeats): the connection is presumed dead."""

    silent_for: float


Event = Union[HelloReceived, FrameReceived, StateReceived, ControlAnswered, ServerErrorReceived, Fatal, Stale]


@dataclass
class _Pending:
    op: str
    data: bytes
    deadline: float
    timeout: float
    attempts: int = 0
    next_retry: float | None = None
    retry_interval: float = 0.25
    #: connection number it was last sent on (0 = not sent yet)
    sent_on: int = 0


@dataclass
class ClientConnection:
    """Sans-I/O FaceRelay client for one logical client (it survives reconnections).

    ``transport`` is ``"ws"`` (reliable: no retries, control waits for hello) or ``"udp"`` (subscribe
    and renew, control retried with the same id).  ``stale_after`` None means
    ``max(2.0, 3 * hello.heartbeat)``.
    """

    transport: Transport = "ws"
    client_name: str = DEFAULT_CLIENT_NAME
    streams: list[int] | None = None
    token: str | None = None
    control_timeout: float = 5.0
    retry_interval: float = 0.25
    stale_after: float | None = None
    #: UDP renewal period; None = hello.udp_ttl / 4 (the spec asks for at least every udp_ttl / 3)
    renew_interval: float | None = None
    stats: Stats = field(default_factory=Stats)

    def __post_init__(self) -> None:
        if self.transport not in ("ws", "udp"):
            raise ValueError(f"transport must be 'ws' or 'udp', not {self.transport!r}")
        if self.control_timeout <= 0 or self.retry_interval <= 0:
            raise ValueError("control_timeout and retry_interval must be > 0")
        self.max_size = codec.MAX_DATAGRAM if self.transport == "udp" else codec.MAX_SERVER_MESSAGE
        self._send_limit = codec.MAX_DATAGRAM if self.transport == "udp" else codec.MAX_CLIENT_MESSAGE
        #: the latest hello's layout (kept across reconnections)
        self.layout: Layout | None = None
        #: the hello of the current connection (None until it arrives)
        self.current: Layout | None = None
        self.server_state: ServerState | None = None
        self._trackers: dict[int, SeqTracker] = {}
        self._out: list[bytes] = []
        self._pending: dict[int, _Pending] = {}
        self._next_id = random.randrange(1, SEQ_MOD)
        self._conn = 0
        self._open = False
        self._last_rx = 0.0
        self._stale_reported = False
        self._next_sub: float | None = None
        self._sub_retry = self.retry_interval
        #: the wait before re-sending a UDP renewal that no hello answered yet (backing off)
        self._renew_retry = self.retry_interval
        self._subscribe = codec.encode(
            messages.Subscribe(client=self.client_name[:64], streams=self.streams, token=self.token),
            max_size=self._send_limit,
        )

    # ---- connection life ---------------------------------------------------------------------------

    def connection_made(self, now: float | None = None) -> None:
        """A transport is open (WebSocket handshake done / UDP socket ready).  UDP subscribes at once."""
        now = time.monotonic() if now is None else now
        self._conn += 1
        self._open = True
        self._out.clear()
        self.current = None
        self._last_rx = now
        self._stale_reported = False
        if self.transport == "udp":
            self._out.append(self._subscribe)
            self._sub_retry = self._renew_retry = self.retry_interval
            self._next_sub = now + self._sub_retry
            for p in self._pending.values():  # continue UDP retries on the new socket
                self._send_pending(p, now)

    def connection_lost(self) -> list[ControlAnswered]:
        """The transport closed.  Over WebSocket, requests already sent fail with ConnectionLost."""
        self._open = False
        self.current = None
        self._next_sub = None
        self._out.clear()
        events: list[ControlAnswered] = []
        if self.transport == "ws":
            for rid, p in list(self._pending.items()):
                if p.sent_on:
                    del self._pending[rid]
                    events.append(ControlAnswered(rid, p.op, error=ConnectionLost(
                        f"{p.op}: the connection closed before the server answered (id {rid})")))
        return events

    def close(self) -> list[ControlAnswered]:
        """The application closes the client: every waiting request fails with ClientClosed.

        Over UDP an ``unsubscribe`` is queued (send it before closing the socket).
        """
        events: list[ControlAnswered] = [
            ControlAnswered(rid, p.op, error=ClientClosed(f"{p.op}: the client was closed (id {rid})"))
            for rid, p in self._pending.items()
        ]
        self._pending.clear()
        if self.transport == "udp" and self._open:
            self._out.append(codec.encode(messages.Unsubscribe()))
        self._next_sub = None
        return events

    @property
    def connected(self) -> bool:
        """A transport is open and its hello arrived."""
        return self._open and self.current is not None

    def data_to_send(self) -> list[bytes]:
        """Messages to send now, in order (each one WebSocket binary message / UDP datagram)."""
        out, self._out = self._out, []
        return out

    # ---- receiving ---------------------------------------------------------------------------------

    def receive(self, data: bytes | bytearray | memoryview, now: float | None = None,
                received: float | None = None) -> list[Event]:
        """One message (WebSocket binary message or UDP datagram) from the server -> events.

        Undecodable messages are dropped and counted in ``stats.malformed``; an incompatible
        protocol major gives a :class:`Fatal` event carrying :class:`VersionMismatch`.
        """
        now = time.monotonic() if now is None else now
        received = time.time() if received is None else received
        self._last_rx = now
        self._stale_reported = False
        try:
            msg = decode_server(data, self.max_size)
        except codec.VersionError as exc:
            return [Fatal(VersionMismatch(
                f"the server speaks protocol {_fmt(exc.version)}, this SDK speaks "
                f"{PROTOCOL_VERSION[0]}.x (upgrade the SDK or the server)",
                server_version=exc.version, client_version=PROTOCOL_VERSION))]
        except codec.ProtocolError as exc:
            self.stats.malformed += 1
            log.debug("dropped a message from the server: %s", exc)
            return []
        if isinstance(msg, messages.Frame):
            return self._on_frame(msg, bytes(data), received)
        if isinstance(msg, messages.StateMsg):
            state = ServerState.from_message(msg, received)
            self.server_state = state
            self.stats.server_dropped = state.dropped
            return [StateReceived(state)]
        if isinstance(msg, messages.Hello):
            return self._on_hello(msg, bytes(data), now)
        if isinstance(msg, messages.Ack):
            return self._on_ack(msg)
        if isinstance(msg, messages.Error):
            return self._on_error(msg)
        return []  # preview: never requested by this SDK

    def _on_frame(self, msg: messages.Frame, raw: bytes, received: float) -> list[Event]:
        layout = self.layout
        if layout is None:
            self.stats.before_hello += 1
            return []
        tracker = self._trackers.get(msg.stream)
        if tracker is None:
            tracker = self._trackers[msg.stream] = SeqTracker()
        before = (tracker.duplicates, tracker.late, tracker.lost)
        ok = tracker.accept(msg.seq)
        self.stats.duplicates += tracker.duplicates - before[0]
        self.stats.late += tracker.late - before[1]
        self.stats.lost += tracker.lost - before[2]
        if not ok:
            return []
        self.stats.frames += 1
        return [FrameReceived(Frame.from_message(msg, layout, received, raw))]

    def _on_hello(self, msg: messages.Hello, raw: bytes, now: float) -> list[Event]:
        old = self.layout
        layout = Layout.from_hello(msg, raw)
        first_here = self.current is None
        session_changed = old is not None and old.session != layout.session
        changed = old is None or session_changed or old.points != layout.points or \
            old.channels != layout.channels or old.arkit != layout.arkit
        if session_changed:
            for t in self._trackers.values():
                t.reset()
        if changed or first_here:
            self.layout = layout
        self.current = self.layout
        if self.transport == "ws":
            if first_here:
                self._out.append(self._subscribe)
                for p in self._pending.values():
                    if not p.sent_on:
                        self._send_pending(p, now)
        else:
            self._next_sub = now + self._renew_interval()
            self._renew_retry = self.retry_interval
        if (first_here or changed) and self.layout is not None:
            return [HelloReceived(self.layout, first=old is None, session_changed=session_changed,
                                  new_connection=first_here)]
        return []

    def _on_ack(self, msg: messages.Ack) -> list[Event]:
        p = self._pending.pop(msg.id, None)
        if p is None:
            self.stats.stray_answers += 1
            return []
        if msg.op != p.op:
            log.warning("ack for request %d names op %r, expected %r", msg.id, msg.op, p.op)
        return [ControlAnswered(msg.id, p.op, result=dict(msg.result))]

    def _on_error(self, msg: messages.Error) -> list[Event]:
        events: list[Event] = []
        if msg.id is not None:
            p = self._pending.pop(msg.id, None)
            if p is not None:
                events.append(ControlAnswered(msg.id, p.op, error=ControlError(msg.code, msg.message, p.op, msg.id)))
            elif msg.code not in ("version_mismatch",) and not msg.fatal:
                self.stats.stray_answers += 1
                return []
        if msg.code == "version_mismatch":
            events.append(Fatal(VersionMismatch(
                f"the server rejected protocol {PROTOCOL_VERSION[0]}.{PROTOCOL_VERSION[1]}: {msg.message}",
                client_version=PROTOCOL_VERSION)))
        elif msg.code == "unauthorized" and msg.id is None:
            events.append(Fatal(ServerError(msg.code, msg.message or "the server requires a token", msg.fatal)))
        elif msg.id is None or msg.fatal:
            events.append(ServerErrorReceived(ServerError(msg.code, msg.message, msg.fatal)))
        return events

    # ---- control -----------------------------------------------------------------------------------

    def send_control(self, op: str, args: dict[str, Any] | None = None, *, timeout: float | None = None,
                     now: float | None = None) -> int:
        """Queue a ``control`` request; returns its id.  Its answer arrives as a ControlAnswered event.

        Raises ValueError when the request cannot be encoded (bad args, too large).
        """
        now = time.monotonic() if now is None else now
        rid = self._next_id
        self._next_id = self._next_id % (SEQ_MOD - 1) + 1
        try:
            data = codec.encode(messages.Control(id=rid, op=op, args=args or {}, token=self.token),
                                max_size=self._send_limit)
        except ValidationError as exc:
            raise ValueError(f"invalid control request {op!r}: {exc.errors()[0].get('msg')}") from None
        except codec.ProtocolError as exc:  # too large, or an argument msgpack cannot carry
            raise ValueError(f"invalid control request {op!r}: {exc}") from None
        timeout = self.control_timeout if timeout is None else timeout
        p = _Pending(op, data, deadline=now + timeout, timeout=timeout, retry_interval=self.retry_interval)
        self._pending[rid] = p
        if self._open and (self.transport == "udp" or self.current is not None):
            self._send_pending(p, now)
        return rid

    def expire_control(self, request_id: int) -> ControlAnswered | None:
        """End a still-pending request with its :class:`ControlTimeout` (as :meth:`tick` does at its
        deadline): for a client whose I/O loop is not ticking (connecting, or waiting to reconnect).
        None when the request is no longer pending."""
        p = self._pending.pop(request_id, None)
        if p is None:
            return None
        return ControlAnswered(request_id, p.op, error=ControlTimeout(p.op, request_id, p.timeout, p.attempts))

    def control_timeout_of(self, request_id: int) -> float | None:
        """The timeout (seconds) of a pending request, None when it is not pending."""
        p = self._pending.get(request_id)
        return None if p is None else p.timeout

    def cancel_control(self, request_id: int) -> None:
        """Stop waiting for (and retrying) a request."""
        self._pending.pop(request_id, None)

    @property
    def pending_controls(self) -> int:
        return len(self._pending)

    def _send_pending(self, p: _Pending, now: float) -> None:
        self._out.append(p.data)
        if p.attempts:
            self.stats.control_retries += 1
        p.attempts += 1
        p.sent_on = self._conn
        if self.transport == "udp":
            p.next_retry = now + p.retry_interval
            p.retry_interval = min(p.retry_interval * 2, 1.0)

    # ---- timers ------------------------------------------------------------------------------------

    def _renew_interval(self) -> float:
        if self.renew_interval is not None:
            return self.renew_interval
        ttl = self.layout.udp_ttl if self.layout is not None else 5.0
        return ttl / 4

    def _stale_limit(self) -> float:
        if self.stale_after is not None:
            return self.stale_after
        hb = self.layout.heartbeat if self.layout is not None else 1.0
        return max(2.0, 3 * hb)

    def next_deadline(self) -> float | None:
        """The monotonic time at which :meth:`tick` has work, or None."""
        times = [p.deadline for p in self._pending.values()]
        times += [p.next_retry for p in self._pending.values() if p.next_retry is not None and self._open]
        if self._open:
            if self._next_sub is not None:
                times.append(self._next_sub)
            if not self._stale_reported:
                times.append(self._last_rx + self._stale_limit())
        return min(times) if times else None

    def tick(self, now: float | None = None) -> list[Event]:
        """Run due timers: control timeouts and UDP retries, UDP subscribe renewals, silence detection."""
        now = time.monotonic() if now is None else now
        events: list[Event] = []
        for rid, p in list(self._pending.items()):
            if now >= p.deadline:
                del self._pending[rid]
                events.append(ControlAnswered(rid, p.op, error=ControlTimeout(p.op, rid, p.timeout, p.attempts)))
            elif self._open and p.next_retry is not None and now >= p.next_retry:
                self._send_pending(p, now)
        if self._open and self._next_sub is not None and now >= self._next_sub:
            self._out.append(self._subscribe)
            if self.current is None:  # no hello yet on this socket: retry faster, backing off
                self._sub_retry = min(self._sub_retry * 2, self._renew_interval())
                self._next_sub = now + self._sub_retry
            else:
                # a renewal: the server answers each with a hello, which puts the next one a renewal
                # period on (_on_hello).  Until it does, re-send sooner, backing off: renewals lost
                # among a flood of datagrams let a subscription expire while its client was there
                self._next_sub = now + min(self._renew_retry, self._renew_interval())
                self._renew_retry = min(self._renew_retry * 2, self._renew_interval())
        if self._open and not self._stale_reported:
            silent = now - self._last_rx
            if silent >= self._stale_limit():
                self._stale_reported = True
                events.append(Stale(silent))
        return events


def _fmt(v: Any) -> str:
    if isinstance(v, (list, tuple)) and len(v) == 2:
        return f"{v[0]}.{v[1]}"
    return repr(v)[:32]
