"""The one background receiver: reads the socket, keeps the latest frame, records, rings the doorbell.

One receiver serves the whole application (every FaceRelay tag reads from it).  Its thread does all
network I/O; other threads only call the cheap, non-blocking accessors (``latest``, ``status``,
``request_control``, ``record``, ...).  The doorbell (``wake``) is called only when no wake-up is
pending; the main thread calls ``ack_wake`` when it handles one.

Reconnection: a failed connect or a lost WebSocket is retried with back-off; over UDP the
subscription is renewed every ``udp_ttl / 3`` seconds and re-sent (with back-off) while the server
is silent, so a restarted server picks the client up again by itself.

Control requests (``request_control``) always end with an answer in ``control_answer``: the server's
``ack`` or ``error``, or a local :class:`~facerelay_c4d_core.messages.Error` (``local`` True) with
code ``timeout`` (no answer within ``CONTROL_TIMEOUT`` s; over UDP the request is re-sent with the
same id until then, also on a new socket), ``connection_lost`` (the WebSocket it was sent on closed
first) or ``stopped`` (the receiver stopped first) -- as the Python SDK's ControlTimeout and
ConnectionLost.

Protocol versions (PROTOCOL.md 1): a message with another major is dropped and counted as bad.  Only
the server's handshake says the *server* is incompatible: a ``hello`` with another major (or the
server's ``version_mismatch`` error) sets the "incompatible server" status, the next compatible
``hello`` clears it.  A stray datagram tagged with another major does not change the status.

Counting: every dropped message is counted once -- as a duplicate, out-of-order, lost (a gap in
``seq``) or bad message; a rejected frame's ``seq`` is not counted again as a gap.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, replace
from typing import Any, Callable, Deque, Dict, Optional, Tuple

from . import CLIENT_NAME
from .frames import FaceFrame, Schema
from .messages import PROTOCOL_VERSION, Ack, Error, Frame, Hello, IncompatibleVersion, State, encode_control, \
    encode_subscribe, encode_unsubscribe, parse_message
from .msgpack_lite import MAX_DATAGRAM, MAX_SERVER_MESSAGE, DecodeError
from .seqnum import Backoff, SeqTracker
from .status import CONNECTED, CONNECTING, INCOMPATIBLE, NO_DATA, RETRYING, STOPPED, WAITING, StatusInfo
from .store import LatestFrame, RangeAccumulator, RecentFrames, RecordBuffer
from .transport import TransportError, UdpConnection, WsConnection

log = logging.getLogger("facerelay_c4d")

DEFAULT_UDP_PORT = 8766
DEFAULT_WS_PORT = 8765

#: codes of the local answers to control requests that got none from the server
CONTROL_TIMEOUT_CODE = "timeout"
CONTROL_LOST_CODE = "connection_lost"
CONTROL_STOPPED_CODE = "stopped"
#: answers kept for ``control_answer``
MAX_ANSWERS = 64


@dataclass(frozen=True)
class ReceiverConfig:
    transport: str = "udp"  # "udp" or "ws"
    host: str = "127.0.0.1"
    port: int = DEFAULT_UDP_PORT
    stream: int = 0
    token: Optional[str] = None
    client: str = CLIENT_NAME
    path: str = "/"

    def validated(self) -> "ReceiverConfig":
        if self.transport not in ("udp", "ws"):
            raise ValueError("transport must be 'udp' or 'ws', not %r" % self.transport)
        if not 0 < int(self.port) < 65536:
            raise ValueError("port must be 1..65535")
        if not self.host:
            raise ValueError("server host is empty")
        return self

    @property
    def address(self) -> str:
        return "%s:%d" % (self.host, self.port)


def default_connect(config: ReceiverConfig) -> Any:
    if config.transport == "ws":
        return WsConnection(config.host, config.port, config.path)
    return UdpConnection(config.host, config.port)


@dataclass
class _Control:
    id: int
    op: str
    data: bytes
    deadline: float
    timeout: float
    sent_at: float = -1.0
    sent_on: int = 0  # number of the connection it was last sent on (0 = not sent yet)
    tries: int = 0


@dataclass(frozen=True)
class Snapshot:
    """What Execute reads: the latest frame and its version (increments per accepted frame)."""

    frame: Optional[FaceFrame]
    version: int
    session: str


class Receiver:
    #: seconds between re-sent control requests over UDP
    CONTROL_RETRY = 0.5
    #: seconds a control request waits for its answer (the SDK's control_timeout default)
    CONTROL_TIMEOUT = 5.0
    #: status refresh rate of the doorbell while nothing else rings it
    STATUS_TICK = 1.0

    def __init__(self, config: Optional[ReceiverConfig] = None, wake: Optional[Callable[[], None]] = None,
                 connect: Callable[[ReceiverConfig], Any] = default_connect,
                 clock: Callable[[], float] = time.monotonic, backoff: Optional[Backoff] = None,
                 record_capacity: int = 20000, poll_interval: float = 0.05) -> None:
        self.config = (config or ReceiverConfig()).validated()
        self.wake = wake
        self._connect = connect
        self.clock = clock
        self.backoff = backoff or Backoff()
        self.poll_interval = poll_interval
        self.latest_frame = LatestFrame()
        self.record = RecordBuffer(record_capacity)
        self.ranges = RangeAccumulator()
        self.recent = RecentFrames()
        self.tracker = SeqTracker()
        self._lock = threading.Lock()
        self._wake_lock = threading.Lock()
        self._wake_pending = False
        self._thread: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self._pending: Dict[int, _Control] = {}  # control requests waiting for an answer (under _lock)
        self._answers: Dict[int, Any] = {}
        self._next_id = 1
        self._arrivals: Deque[float] = deque(maxlen=64)
        # status fields (written by the receiver thread, read under _lock)
        self._phase = STOPPED
        self._detail = ""
        self._server = ""
        self._session = ""
        self._last_rx: Optional[float] = None
        self._last_state: Optional[State] = None
        self._bad = 0
        self._reconnects = 0
        self._control_text = ""
        self._session_rx: Optional[float] = None
        self.schema: Optional[Schema] = None
        self.incompatible: Optional[str] = None
        self.connections = 0

    # ------------------------------------------------------------------ lifecycle (any thread)

    @property
    def running(self) -> bool:
        t = self._thread
        return t is not None and t.is_alive()

    def start(self) -> None:
        """Start the thread (no-op when running)."""
        if self.running:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, name="facerelay-receiver", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> bool:
        """Ask the thread to stop and wait up to ``timeout`` s; True when it has ended."""
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout)
        ended = t is None or not t.is_alive()
        if ended:
            self._thread = None
        return ended

    def configure(self, config: ReceiverConfig) -> bool:
        """Use ``config``; restarts a running thread when it changed.  True when it changed."""
        config = config.validated()
        if config == self.config:
            return False
        was_running = self.running
        if was_running:
            self.stop()
        self.config = config
        self.schema = None
        self.incompatible = None  # another server now: its own hello tells
        self.tracker = SeqTracker()
        self.latest_frame.clear()
        if was_running:
            self.start()
        return True

    # --------------------------------------------------------------------- readers (any thread)

    def latest(self) -> Snapshot:
        frame, version = self.latest_frame.get()
        return Snapshot(frame, version, self._session)

    def ack_wake(self) -> None:
        """The main thread handled the doorbell: the next news may ring again."""
        with self._wake_lock:
            self._wake_pending = False

    def _ring(self) -> None:
        if self.wake is None:
            return
        with self._wake_lock:
            if self._wake_pending:
                return
            self._wake_pending = True
        try:
            self.wake()
        except Exception:  # the doorbell must never kill the receiver
            log.exception("facerelay: wake-up callback failed")

    def status(self) -> StatusInfo:
        now = self.clock()
        with self._lock:
            for c in [c for c in self._pending.values() if now >= c.deadline]:
                self._fail_control_locked(c, CONTROL_TIMEOUT_CODE)  # also while the thread waits to retry
            phase = self._phase
            since = None if self._last_rx is None else max(0.0, now - self._last_rx)
            st = self._last_state
            fps = self._fps(now)
            info = StatusInfo(
                phase=phase, transport=self.config.transport, address=self.config.address,
                detail=self._detail, server=self._server, seconds_since_data=since, fps=fps,
                server_fps=st.fps if st else 0.0,
                tracking_state=st.state if st else "",
                last_seq=self.tracker.highest, lost=self.tracker.lost,
                out_of_order=self.tracker.out_of_order, duplicates=self.tracker.duplicates,
                bad_messages=self._bad, server_dropped=st.dropped if st else 0,
                recording=len(self.record) if self.record.armed else -1,
                record_overflow=self.record.overflow, reconnects=self._reconnects,
                control=self._control_text,
            )
        return info

    def _fps(self, now: float) -> float:
        times = [t for t in self._arrivals if now - t <= 2.0]
        if len(times) < 2 or times[-1] <= times[0]:
            return 0.0
        return (len(times) - 1) / (times[-1] - times[0])

    def request_control(self, op: str, args: Optional[Dict[str, Any]] = None,
                        timeout: Optional[float] = None) -> int:
        """Queue a control request; returns its id (see ``control_answer``).

        ``timeout`` (default ``CONTROL_TIMEOUT``) seconds from now it is answered locally with a
        ``timeout`` error when the server has not answered.
        """
        wait = self.CONTROL_TIMEOUT if timeout is None else float(timeout)
        if not wait > 0.0:
            raise ValueError("control timeout must be > 0")
        with self._lock:
            rid = self._next_id
            self._next_id = (self._next_id + 1) & 0xFFFFFFFF or 1
        data = encode_control(rid, op, args, self.config.token)
        with self._lock:
            self._pending[rid] = _Control(rid, op, data, deadline=self.clock() + wait, timeout=wait)
        return rid

    def control_answer(self, rid: int) -> Any:
        """The answer to request ``rid``: the server's Ack or Error, a local Error (``timeout``,
        ``connection_lost``, ``stopped``; see the module doc), or None while it is still waiting
        (and for an unknown id)."""
        now = self.clock()
        with self._lock:
            answer = self._answers.get(rid)
            c = self._pending.get(rid)
            if answer is not None or c is None or now < c.deadline:
                return answer
            # the receiver thread is not running or not ticking (connect back-off): expire it here
            answer = self._fail_control_locked(c, CONTROL_TIMEOUT_CODE)
        self._ring()
        return answer

    @property
    def pending_controls(self) -> int:
        """How many control requests wait for an answer."""
        with self._lock:
            return len(self._pending)

    def _fail_control_locked(self, c: _Control, code: str) -> Error:
        """End request ``c`` with a local error answer (caller holds ``_lock``)."""
        if code == CONTROL_TIMEOUT_CODE:
            text = "%s: no answer from the server within %g s (%d attempt(s), id %d)" % (
                c.op, c.timeout, c.tries, c.id)
            note = "%s: no answer within %g s" % (c.op, c.timeout)
        elif code == CONTROL_LOST_CODE:
            text = "%s: the connection closed before the server answered (id %d)" % (c.op, c.id)
            note = "%s: connection lost before the answer" % c.op
        else:
            text = "%s: the receiver stopped before the server answered (id %d)" % (c.op, c.id)
            note = "%s: receiver stopped before the answer" % c.op
        answer = Error(version=PROTOCOL_VERSION, code=code, message=text, id=c.id, fatal=False, local=True)
        self._pending.pop(c.id, None)
        self._store_answer_locked(c.id, answer)
        self._control_text = note
        log.info("facerelay: %s", text)
        return answer

    def _store_answer_locked(self, rid: int, answer: Any) -> None:
        self._answers[rid] = answer
        if len(self._answers) > MAX_ANSWERS:
            for old in sorted(self._answers)[:-MAX_ANSWERS]:
                del self._answers[old]

    def _fail_controls(self, code: str, connection: Optional[int] = None, now: Optional[float] = None) -> None:
        """Fail pending requests: all of them, those sent on ``connection``, or (``now``) those past
        their deadline."""
        with self._lock:
            doomed = [c for c in self._pending.values()
                      if (connection is None or c.sent_on == connection) and (now is None or now >= c.deadline)]
            for c in doomed:
                self._fail_control_locked(c, code)
        if doomed:
            self._ring()

    # ---------------------------------------------------------------------------- the thread

    def run(self, should_stop: Optional[Callable[[], bool]] = None) -> None:
        """The receiver loop (the thread's target; a C4DThread may call it with its TestBreak)."""

        def stopping() -> bool:
            return self._stop.is_set() or bool(should_stop and should_stop())

        log.info("facerelay: receiver started (%s %s)", self.config.transport, self.config.address)
        try:
            while not stopping():
                self._set(CONNECTING, "")
                try:
                    conn = self._connect(self.config)
                except TransportError as exc:
                    self._set(RETRYING, str(exc))
                    self._fail_controls(CONTROL_TIMEOUT_CODE, now=self.clock())
                    self._ring()
                    self._stop.wait(self.backoff.next_delay())
                    continue
                self.connections += 1
                if self.connections > 1:
                    with self._lock:
                        self._reconnects += 1
                try:
                    self._session_loop(conn, stopping)
                except TransportError as exc:
                    self._set(RETRYING, str(exc))
                    self._ring()
                    if not stopping():
                        self._stop.wait(self.backoff.next_delay())
                finally:
                    self._goodbye(conn)
                    if conn.kind == "ws":  # requests sent on it will not be answered now
                        self._fail_controls(CONTROL_LOST_CODE, connection=self.connections)
        except Exception as exc:  # never die silently: report, the tag shows it
            log.exception("facerelay: receiver failed")
            self._set(STOPPED, "receiver failed: %s" % exc)
        else:
            self._set(STOPPED, "")
        finally:
            self._fail_controls(CONTROL_STOPPED_CODE)
            self._ring()
            log.info("facerelay: receiver stopped")

    def _goodbye(self, conn: Any) -> None:
        try:
            if conn.kind == "udp" and conn.sock is not None:
                conn.send(encode_unsubscribe())
            elif conn.kind == "ws" and hasattr(conn, "close_gracefully"):
                conn.close_gracefully()
        except (TransportError, OSError):
            pass
        conn.close()

    def _set(self, phase: str, detail: Optional[str] = None) -> None:
        with self._lock:
            if self.incompatible and phase in (CONNECTED, NO_DATA, RETRYING, WAITING, CONNECTING):
                phase, detail = INCOMPATIBLE, self.incompatible
            self._phase = phase
            if detail is not None:
                self._detail = detail

    def _subscribe_bytes(self) -> bytes:
        cfg = self.config
        return encode_subscribe(cfg.client, [cfg.stream], False, cfg.token)

    def _session_loop(self, conn: Any, stopping: Callable[[], bool]) -> None:
        udp = conn.kind == "udp"
        max_size = MAX_DATAGRAM if udp else MAX_SERVER_MESSAGE
        opened = self.clock()
        last_sub = -1e9
        silent_resend = Backoff(0.5, 2.0, 5.0)
        next_silent = 0.0
        last_tick = opened
        self._set(WAITING, "")
        self._session_rx = None
        subscribed_ws = False
        while not stopping():
            now = self.clock()
            hello = self.schema.hello if self.schema else None
            heartbeat = hello.heartbeat if hello else 1.0
            if udp:
                ttl = hello.udp_ttl if hello else 5.0
                rx = self._session_rx
                silent = rx is None or now - rx > max(3.0 * heartbeat, 1.5)
                if now - last_sub >= ttl / 3.0 or (silent and now >= next_silent) or \
                        (self.schema is None and now - last_sub >= 1.0):
                    self._send(conn, True, self._subscribe_bytes())
                    last_sub = now
                    if silent:
                        next_silent = now + silent_resend.next_delay()
                if not silent:
                    silent_resend.reset()
            else:
                if hello is not None and not subscribed_ws:
                    conn.send(self._subscribe_bytes())
                    subscribed_ws = True
                rx = self._session_rx if self._session_rx is not None else opened
                if now - rx > 3.0 * heartbeat + 2.0:
                    raise TransportError("server silent for %.0f s" % (now - rx))
            self._service_controls(conn, udp, now)
            try:
                messages = conn.poll(self.poll_interval)
            except TransportError as exc:
                if exc.fatal:
                    raise
                self._set(NO_DATA if self._last_rx is not None else WAITING, str(exc))
                self._stop.wait(self.poll_interval)
                messages = []
            now = self.clock()
            for data in messages:
                self._handle(data, max_size, now)
            # phase from silence
            rx = self._session_rx
            if rx is not None:
                if now - rx > max(3.0 * heartbeat, 1.5):
                    self._set(NO_DATA)
            if now - last_tick >= self.STATUS_TICK:
                last_tick = now
                self._ring()

    def _service_controls(self, conn: Any, udp: bool, now: float) -> None:
        """Expire overdue requests; send new ones (and, over UDP, re-send unanswered ones)."""
        self._fail_controls(CONTROL_TIMEOUT_CODE, now=now)
        number = self.connections
        with self._lock:
            due = [c for c in self._pending.values()
                   if c.sent_on != number or (udp and now - c.sent_at >= self.CONTROL_RETRY)]
        for c in due:
            self._send(conn, udp, c.data)  # (an unanswered UDP request is sent again later)
            with self._lock:
                c.tries += 1
                c.sent_at = now
                c.sent_on = number

    def _send(self, conn: Any, udp: bool, data: bytes) -> None:
        """Send ``data``.  Over UDP a datagram that could not go (nothing listens on the server's
        port: the ICMP answer to an earlier one) is lost like any datagram, and the phase says why;
        it used to end the session, which reconnected over and over while a request was pending."""
        try:
            conn.send(data)
        except TransportError as exc:
            if exc.fatal or not udp:
                raise
            self._set(NO_DATA if self._last_rx is not None else WAITING, str(exc))

    def _note_control(self, text: str) -> None:
        with self._lock:
            self._control_text = text
        self._ring()

    def _reject(self, exc: DecodeError) -> None:
        """Count a message that could not be used, once (a rejected frame is no gap later)."""
        with self._lock:
            self._bad += 1
            if exc.message_type == "frame" and exc.seq is not None and exc.stream == self.config.stream:
                self.tracker.excuse(exc.seq)

    def _handle(self, data: bytes, max_size: int, now: float) -> None:
        try:
            msg = parse_message(data, max_size=max_size)
        except IncompatibleVersion as exc:
            self._reject(exc)
            if exc.message_type == "hello" or (exc.message_type == "error" and exc.error_code == "version_mismatch"):
                self.incompatible = exc.message  # the server's handshake: the server is incompatible
                self._set(INCOMPATIBLE, exc.message)
                self._ring()
            else:  # one message tagged with another major says nothing about the server
                log.debug("facerelay: dropped a %s message: %s", exc.message_type or "", exc)
            return
        except DecodeError as exc:
            self._reject(exc)
            log.debug("facerelay: dropped a message: %s", exc)
            return
        self._session_rx = now
        with self._lock:
            self._last_rx = now
        kind = msg.type
        if kind == "frame":
            self._on_frame(msg, now)
        elif kind == "hello":
            self._on_hello(msg)
        elif kind == "state":
            if msg.stream == self.config.stream:
                with self._lock:
                    self._last_state = msg
                if msg.state == "closing":
                    self._set(NO_DATA, "server is shutting down")
                self._ring()
        elif kind in ("ack", "error"):
            self._on_answer(msg)

    def _on_hello(self, hello: Hello) -> None:
        old = self.schema
        if old is None or old.session != hello.session or old.hello.points != hello.points or \
                old.hello.channels != hello.channels or old.hello.arkit != hello.arkit:
            if old is not None and old.session != hello.session:
                self.tracker.reset()
            self.schema = Schema(hello)
        self.incompatible = None
        self.backoff.reset()
        with self._lock:
            self._server = "%s %s" % (hello.server, hello.server_version)
            self._session = hello.session
        self._set(CONNECTED, "")
        self._ring()

    def _on_frame(self, frame: Frame, now: float) -> None:
        if frame.stream != self.config.stream:
            return
        schema = self.schema
        try:
            if schema is None:  # cannot name the arrays yet; a subscribe brings a hello
                raise DecodeError("bad_message", "frame before the server's hello")
            ff = schema.named(frame, now)  # channels far outside their ranges reject the frame
        except DecodeError as exc:
            with self._lock:
                self._bad += 1
                self.tracker.excuse(frame.seq)
            log.debug("facerelay: dropped frame %d: %s", frame.seq, exc)
            return
        with self._lock:
            accepted = self.tracker.accept(frame.seq)
        if not accepted:
            return
        self.latest_frame.put(ff)
        with self._lock:
            self._arrivals.append(now)
        self.recent.add(ff)
        self.record.add(ff)
        self.ranges.add(ff)
        if self._phase != CONNECTED:
            self._set(CONNECTED, "")
        self._ring()

    def _on_answer(self, msg: Any) -> None:
        rid = msg.id
        if rid is None:
            if isinstance(msg, Error):
                if msg.code == "version_mismatch":
                    self.incompatible = msg.message
                    self._set(INCOMPATIBLE, msg.message)
                self._note_control("server error %s: %s" % (msg.code, msg.message))
            return
        with self._lock:
            c = self._pending.pop(rid, None)
            if c is not None:
                self._store_answer_locked(rid, msg)
        if c is None:  # a repeated answer to a UDP retry, or one after the request timed out
            return
        if isinstance(msg, Ack):
            self._note_control("%s: ok" % c.op)
        else:
            self._note_control("%s failed: %s %s" % (c.op, msg.code, msg.message))

    # ------------------------------------------------------------- helpers for the adapter

    def recent_channels_mean(self, seconds: float = 0.5) -> Tuple[Dict[str, float], int]:
        """Mean of each channel over tracked frames of the last ``seconds`` (local neutral)."""
        frames = [f for f in self.recent.last(seconds, self.clock()) if f.tracking]
        sums: Dict[str, float] = {}
        counts: Dict[str, int] = {}
        for f in frames:
            for k, v in f.channels.items():
                sums[k] = sums.get(k, 0.0) + v
                counts[k] = counts.get(k, 0) + 1
        return {k: sums[k] / counts[k] for k in sums}, len(frames)


def replace_config(config: ReceiverConfig, **changes: Any) -> ReceiverConfig:
    return replace(config, **changes)
