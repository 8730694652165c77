"""Logic shared by the asyncio and sync clients: event handling, state, buffering, callbacks."""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from typing import Any, ContextManager

from .buffer import DropBuffer
from .config import ClientConfig
from .connection import (
    ClientConnection, ConnectionState, ControlAnswered, Event, Fatal, FrameReceived, HelloReceived, Stale,
    StateReceived, Stats, ServerErrorReceived,
)
from .errors import ClientClosed, ConnectionLost, ControlTimeout, FaceRelayError
from .frame import Frame, Layout, ServerState
from .url import ServerURL, parse_url

log = logging.getLogger("facerelay")

StateCallback = Callable[[ConnectionState], Any]

#: longest wait in the receive loop (keeps timers and close responsive)
POLL = 0.1
#: a connection that lasted this long after its hello resets the back-off
STABLE_AFTER = 1.0
#: a control request's caller waits this much longer than the request's timeout before expiring it
#: itself: in a session the I/O loop's timer ends it first (with its attempt count); while the client
#: connects or waits to reconnect nothing else would
CONTROL_GRACE = 0.05


def _stable(hello_at: float | None) -> bool:
    return hello_at is not None and time.monotonic() - hello_at >= STABLE_AFTER


class ClientBase:
    """State every client has; subclasses do the I/O and resolve control futures."""

    def __init__(self, url: str, *, on_state: StateCallback | None = None,
                 lock: ContextManager[Any] | None = None, **options: Any) -> None:
        self.url: ServerURL = parse_url(url)
        self.config = ClientConfig(**options)
        c = self.config
        self._conn = ClientConnection(
            transport="udp" if self.url.transport == "udp" else "ws",
            client_name=c.client_name, streams=c.streams, token=c.token, control_timeout=c.control_timeout,
            retry_interval=c.retry_interval, stale_after=c.stale_after, renew_interval=c.renew_interval,
        )
        self._buffer: DropBuffer[Frame] = DropBuffer(c.buffer)
        self._lock: ContextManager[Any] = lock if lock is not None else contextlib.nullcontext()
        self._on_state = on_state
        self._state = ConnectionState.CLOSED
        self._latest: Frame | None = None
        self._connected_once = False
        #: the error that stopped the client (VersionMismatch, ServerError, ConnectionLost), if any
        self.error: FaceRelayError | None = None
        #: futures (asyncio or concurrent.futures) of the control requests waiting for an answer, by id
        self._waiters: dict[int, Any] = {}
        #: why the last connection ended ("" before any)
        self._last_error = ""
        #: the last error the server sent before a hello (a full server refusing a subscriber), "" if none
        self._refusal = ""

    # ---- public read-only state ------------------------------------------------------------------

    @property
    def state(self) -> ConnectionState:
        """The connection state (connecting, connected, reconnecting, closed)."""
        return self._state

    @property
    def stats(self) -> Stats:
        """Counters: frames, duplicates, late, lost, buffer_dropped, server_dropped, reconnects, ..."""
        return self._conn.stats

    @property
    def layout(self) -> Layout | None:
        """What the latest ``hello`` said (names, ARKit map, session, server version); None before it."""
        return self._conn.layout

    @property
    def server_state(self) -> ServerState | None:
        """The latest ``state`` message (tracking state, fps, recording, ...), None before one arrives."""
        return self._conn.server_state

    @property
    def transport(self) -> str:
        """``"ws"`` or ``"udp"``."""
        return self.url.transport

    def latest(self) -> Frame | None:
        """The newest frame received (it stays available after being read); None before the first."""
        return self._latest

    # ---- hooks -----------------------------------------------------------------------------------

    def _stop(self, exc: FaceRelayError) -> None:
        """Give up: record ``exc`` as ``self.error``, fail the waiters, wake readers, state CLOSED."""
        raise NotImplementedError

    def _frame_pushed(self, frame: Frame) -> None:
        """Called (lock held) after a frame went into the buffer."""

    def _connected(self) -> None:
        """Called after a (re)connection's hello."""

    # ---- shared logic ----------------------------------------------------------------------------

    def _resolve(self, answer: ControlAnswered) -> None:
        fut = self._waiters.pop(answer.request_id, None)
        if fut is None or fut.done():
            return
        if answer.error is not None:
            fut.set_exception(answer.error)
        else:
            fut.set_result(answer.result or {})

    def _control_wait(self, rid: int, timeout: float | None) -> float:
        """How long a caller waits for request ``rid`` before :meth:`_expire` (lock held)."""
        t = self._conn.control_timeout_of(rid)
        if t is None:
            t = self.config.control_timeout if timeout is None else timeout
        return t + CONTROL_GRACE

    def _expire(self, rid: int, op: str, waited: float) -> ControlTimeout:
        """Request ``rid`` got no answer in time (lock held): end it, resolve its waiter with the
        timeout and return that error for the caller to raise."""
        answer = self._conn.expire_control(rid)
        if answer is not None:
            self._resolve(answer)
            if isinstance(answer.error, ControlTimeout):
                return answer.error
        return ControlTimeout(op, rid, waited - CONTROL_GRACE, 0)

    def _fail_waiters(self, exc: FaceRelayError) -> None:
        for fut in self._waiters.values():
            if not fut.done():
                fut.set_exception(exc)
        self._waiters.clear()

    def _next_buffered(self, closed: Callable[[], bool]) -> Frame | None:
        """The next buffered frame; else raise the stopping error, or ClientClosed when ``closed()``;
        else None (the caller waits)."""
        if closed():  # (before the buffer: nothing is delivered after close(), as documented)
            raise ClientClosed("the client was closed")
        frame = self._buffer.pop()
        if frame is not None:
            return frame
        if self.error is not None:
            raise self.error
        return None

    def _connection_ended(self, reason: str, was_connected: bool, failures: int) -> int | None:
        """A connection ended (not by close): the new failure count for the back-off delay, or None
        when the client gave up (reconnect disabled, back-off exhausted; ``_stop`` was called)."""
        self._last_error = reason if not self._refusal or self._refusal in reason else \
            f"{reason}; the server said: {self._refusal}"
        # a lost connection and the first failed attempt are warnings; the retries that follow
        # (one per back-off step while the server is away) are logged at INFO
        level = logging.WARNING if was_connected or failures == 0 else logging.INFO
        lost = self._state == ConnectionState.CONNECTED
        log.log(level, "facerelay %s: %s%s", self.url.url, "connection lost: " if lost else "", reason)
        # a connection that got its hello and lasted resets the back-off; a flapping one does not
        failures = 0 if was_connected else failures + 1
        if not self.config.reconnect:
            self._stop(ConnectionLost(f"connection to {self.url.url} lost: {reason} (reconnect disabled)"))
            return None
        if self.config.backoff.gives_up(failures):
            self._stop(ConnectionLost(f"gave up on {self.url.url} after {failures} attempts: {reason}"))
            return None
        self._set_state(ConnectionState.RECONNECTING if self._connected_once else ConnectionState.CONNECTING)
        return failures

    def _set_state(self, state: ConnectionState) -> None:
        if state == self._state:
            return
        log.info("facerelay %s: %s -> %s", self.url.url, self._state.value, state.value)
        self._state = state
        if self._on_state is not None:
            try:
                self._on_state(state)
            except Exception:  # a broken callback must not kill the connection
                log.exception("on_state callback raised")

    def _handle(self, events: list[Event]) -> tuple[str | None, list[Frame]]:
        """Apply events (lock held); returns (reason to drop the connection or None, new frames).

        Raises the error of a :class:`Fatal` event.
        """
        end: str | None = None
        frames: list[Frame] = []
        for ev in events:
            if isinstance(ev, FrameReceived):
                self._latest = ev.frame
                self._conn.stats.buffer_dropped += self._buffer.push(ev.frame)
                frames.append(ev.frame)
                self._frame_pushed(ev.frame)
            elif isinstance(ev, StateReceived):
                if ev.state.state == "closing" and self.url.transport == "udp":
                    end = "the server is shutting down"
            elif isinstance(ev, ControlAnswered):
                self._resolve(ev)
            elif isinstance(ev, HelloReceived):
                if ev.session_changed:
                    log.info("facerelay %s: new server session %s", self.url.url, ev.layout.session)
                if ev.new_connection:
                    if self._connected_once:
                        self._conn.stats.reconnects += 1
                    self._connected_once = True
                    self._refusal = ""
                    self._set_state(ConnectionState.CONNECTED)
                    self._connected()
            elif isinstance(ev, ServerErrorReceived):
                log.warning("facerelay %s: %s", self.url.url, ev.error)
                if self._state != ConnectionState.CONNECTED:
                    # e.g. a full server refusing the subscription: the reason a start() that times
                    # out gives ("last error"), not only a log line
                    self._refusal = str(ev.error)
                    self._last_error = self._last_error or f"the server said: {self._refusal}"
                if ev.error.fatal:
                    end = str(ev.error)
            elif isinstance(ev, Stale):
                end = f"no message from the server for {ev.silent_for:.1f} s"
            elif isinstance(ev, Fatal):
                raise ev.error
        return end, frames
