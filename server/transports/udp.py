"""UDP transport (asyncio datagram endpoint), PROTOCOL.md 3.2.

- ``subscribe`` from an address starts or renews its subscription (answered by ``hello``
  every time); it expires after ``udp_ttl`` seconds without renewal; ``unsubscribe`` ends it.
- Every datagram either way is <= 1200 bytes; longer ones are answered with ``too_large``.
- Floods: subscribes are rate-limited per source address (token bucket, ``rate_limited``)
  and per IP; error replies are rate-limited too (no amplification); the subscriber count is
  capped; all per-address tables are bounded (LRU).
- ``control`` is answered by datagram and idempotent per (address, id): a retry of a request
  gets the first answer again (or nothing while the first is still running); the same id with
  another op or args is a new request.  A ``get_status`` answer too big for a datagram is cut to
  fit (``truncated``); any other is replaced by ``error too_large`` saying that the operation ran.
- Everything refused or rejected is counted (``hub.status()``) and logged without flooding: at
  most one line per 10 s per kind of refusal, invalid datagrams 10 lines per 10 s, with counts.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import os
import socket
import time
from collections import Counter, OrderedDict
from typing import TYPE_CHECKING, Any

from protocol.codec import MAX_DATAGRAM, ProtocolError, VersionError, decode, encode
from protocol.messages import Ack, Control, Error, Message, Subscribe, Unsubscribe

from server.hub.hub import Hub, Peer
from server.hub.subscriber import Subscriber
from server.logutil import LogLimiter

if TYPE_CHECKING:
    from server.config import ServerSettings

log = logging.getLogger(__name__)

Addr = tuple[str, int]

#: the socket's receive buffer asked for (the kernel caps it at net.core.rmem_max).  Linux's default,
#: about 208 KiB, holds a fifth of a second of a 100 000 datagram/s garbage flood, and the real
#: subscribers' renewals were dropped with it: QA saw every one of 3 subscribers expire
RCVBUF_BYTES = 4 * 1024 * 1024

#: frames are skipped for everyone's sake while this much waits in the socket's user-space buffer
UDP_HIGH_WATER = 256 * 1024
#: bounded tables
MAX_TRACKED_ADDRESSES = 4096
MAX_CONTROL_CACHE = 1024
CONTROL_CACHE_TTL = 60.0


#: status keys a compacted UDP status keeps even when zero or empty
_STATUS_KEEP = frozenset({"state", "session", "server_version", "mode", "lookahead", "recording", "clients", "fps",
                          "frames", "seq", "tracker", "source"})


def _prune(value: Any) -> Any:
    """Maps without their zero / empty / None entries (recursively)."""
    if isinstance(value, dict):
        out = {k: _prune(v) for k, v in value.items()}
        return {k: v for k, v in out.items() if v not in (0, 0.0, None, "", {}, [])}
    return value


def _compact_status(answer: Ack) -> bytes | None:
    """A ``get_status`` answer too big for a datagram (long source path, many marker colours, a
    take being recorded), made to fit: zero counters and empty maps left out, then the marker
    colours and long texts cut; ``truncated: true`` says so (the whole map: WebSocket or
    /status.json).  None when even that does not fit."""
    full = dict(answer.result or {})
    result = _prune(full)
    for k in _STATUS_KEEP & full.keys():
        result.setdefault(k, full[k])
    result["truncated"] = True
    for step in range(3):
        try:
            return encode(answer.model_copy(update={"result": result}), max_size=MAX_DATAGRAM)
        except ProtocolError:
            if step == 0 and isinstance(result.get("markers"), dict):
                result["markers"] = {"name": str(result["markers"].get("name", ""))[:64]}
            elif step == 1:
                result = {k: (v[:120] if isinstance(v, str) else v) for k, v in result.items()
                          if k in _STATUS_KEEP or k in ("truncated", "dropped", "record")}
    return None


def _request_digest(msg: Control) -> bytes:
    """What a retry repeats: the op and its args (a reused id with another request is no retry)."""
    return hashlib.blake2b(repr((msg.op, msg.args)).encode(), digest_size=8).digest()


class TokenBucket:
    __slots__ = ("rate", "burst", "tokens", "stamp")

    def __init__(self, rate: float, burst: float, now: float) -> None:
        self.rate, self.burst, self.tokens, self.stamp = rate, burst, burst, now

    def take(self, now: float) -> bool:
        self.tokens = min(self.burst, self.tokens + (now - self.stamp) * self.rate)
        self.stamp = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class BucketTable:
    """Token buckets per key, LRU-bounded."""

    def __init__(self, rate: float, burst: float, size: int = MAX_TRACKED_ADDRESSES) -> None:
        self.rate, self.burst, self.size = rate, burst, size
        self._buckets: OrderedDict[Any, TokenBucket] = OrderedDict()

    def allow(self, key: Any, now: float) -> bool:
        # forget buckets idle long enough to be full again (same as a new one): the table holds
        # only recently active addresses; it is kept in last-use order, so this stops at once
        refill = self.burst / self.rate
        while self._buckets:
            oldest_key, oldest = next(iter(self._buckets.items()))
            if now - oldest.stamp <= refill:
                break
            del self._buckets[oldest_key]
        bucket = self._buckets.get(key)
        if bucket is None:
            bucket = TokenBucket(self.rate, self.burst, now)
            self._buckets[key] = bucket
            if len(self._buckets) > self.size:
                self._buckets.popitem(last=False)
        else:
            self._buckets.move_to_end(key)
        return bucket.take(now)

    def __len__(self) -> int:
        return len(self._buckets)


class UdpSubscriber(Subscriber):
    transport = "udp"

    def __init__(self, addr: Addr, owner: "UdpTransport", client: str, streams: list[int] | None) -> None:
        super().__init__(key=f"{addr[0]}:{addr[1]}", client=client, streams=streams)
        self.addr = addr
        self.owner = owner
        self.expires = time.monotonic() + owner.settings.udp_ttl

    def renew(self, client: str, streams: list[int] | None) -> None:
        self.client, self.streams = client, streams
        self.expires = time.monotonic() + self.owner.settings.udp_ttl

    def offer_frame(self, data: bytes) -> None:
        if self.owner.buffered() > UDP_HIGH_WATER:
            self.dropped += 1
            return
        self.owner.sendto(data, self.addr)
        self.frames_sent += 1

    def send(self, data: bytes) -> None:
        self.owner.sendto(data, self.addr)

    def poll(self, now: float) -> bool:
        if now >= self.expires:
            self.owner.stats["expired"] += 1
            self.owner.event_log.log("expired", "UDP subscription %s expired (not renewed for %g s)", self.describe(),
                                     self.owner.settings.udp_ttl)
            self.owner.subscribers.pop(self.addr, None)
            return False
        return True


class UdpTransport(asyncio.DatagramProtocol):
    def __init__(self, hub: Hub, settings: "ServerSettings") -> None:
        self.hub = hub
        self.settings = settings
        self.transport: asyncio.DatagramTransport | None = None
        self.subscribers: dict[Addr, UdpSubscriber] = {}
        now = time.monotonic()
        self._sub_rate = BucketTable(settings.udp_subscribe_rate, settings.udp_subscribe_burst)
        self._ip_rate = BucketTable(settings.udp_subscribe_rate * 20, settings.udp_subscribe_burst * 20)
        self._err_rate = BucketTable(5.0, 10.0)
        #: (address, id) -> (time, answer or None while running, the request's digest)
        self._control: OrderedDict[tuple[Addr, int], tuple[float, bytes | None, bytes]] = OrderedDict()
        self._tasks: set[asyncio.Task[Any]] = set()
        self.port = 0
        self.stats = {"received": 0, "rejected": 0, "rate_limited": 0, "full": 0, "errors_suppressed": 0,
                      "unauthorized": 0, "answers_too_large": 0, "expired": 0}
        #: the receive buffer the kernel gave (bytes; 0 before start)
        self.rcvbuf = 0
        self._inode: int | None = None  # the socket's, for its kernel drop count (/proc/net/udp)
        #: invalid datagrams, by the error code they got (or would have got: replies are rate-limited)
        self.client_errors: Counter[str] = Counter()
        self._started = now
        self.refusal_log = LogLimiter(log, level=logging.WARNING, labels={
            "full": "UDP subscribers refused (--udp-max-subscribers)",
            "rate_limited": "UDP subscribe datagrams rate-limited (--udp-subscribe-rate)",
            "unauthorized": "UDP subscribers refused (no or wrong token)",
            "answer_too_large": "UDP control answers too big for a datagram"})
        self.error_log = LogLimiter(log, burst=10, labels={"invalid": "invalid UDP datagrams",
                                                          "reported": "errors reported by UDP clients"})
        self.event_log = LogLimiter(log, burst=10, labels={"expired": "UDP subscriptions expired"})
        #: the log limiters' clock (tests replace it)
        self.log_clock = time.monotonic
        for limiter in self._limiters():
            limiter.clock = lambda: self.log_clock()
        hub.add_status_provider(self.fill_status)
        hub.add_housekeeping(self.housekeeping)

    # ---- counting and logging --------------------------------------------------------------------
    def fill_status(self, status: dict[str, Any]) -> None:
        st = self.stats
        status["dropped"]["udp_error_replies"] = st["errors_suppressed"]
        status["dropped"]["udp_answers_too_large"] = st["answers_too_large"]
        status["dropped"]["udp_subscriptions_expired"] = st["expired"]
        kernel = self.kernel_drops()
        if kernel is not None:
            status["dropped"]["udp_kernel"] = kernel
        refused = status["refused"]
        refused["udp_max_subscribers"] = st["full"]
        refused["udp_rate_limited"] = st["rate_limited"]
        refused["udp_unauthorized"] = st["unauthorized"]
        status["client_errors"]["udp"] = dict(self.client_errors)
        status["client_errors"]["udp_rejected"] = st["rejected"]

    def _limiters(self) -> tuple[LogLimiter, ...]:
        return (self.refusal_log, self.error_log, self.event_log)

    def housekeeping(self) -> None:
        for limiter in self._limiters():
            limiter.flush()

    def _invalid(self, addr: Addr, code: str, message: str) -> None:
        self.client_errors[code] += 1
        self.error_log.log("invalid", "invalid datagram from %s:%s: %s: %s", addr[0], addr[1], code, message[:200],
                           detail=f"{code} from {addr[0]}:{addr[1]}")

    # ---- lifecycle -----------------------------------------------------------------------------
    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: self, local_addr=(self.settings.host, self.settings.udp_port)
        )
        self.transport = transport  # type: ignore[assignment]
        self.port = transport.get_extra_info("sockname")[1]
        sock = transport.get_extra_info("socket")
        if sock is not None:
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
                self.rcvbuf = int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
                self._inode = os.fstat(sock.fileno()).st_ino
            except OSError as exc:  # pragma: no cover - a platform without these options
                log.debug("UDP receive buffer / inode not available: %s", exc)
            log.debug("UDP receive buffer %d bytes", self.rcvbuf)

    def kernel_drops(self) -> int | None:
        """Datagrams the kernel dropped on this socket because its receive buffer was full (Linux:
        the ``drops`` column of /proc/net/udp[6]); None where that is not available."""
        if self._inode is None:
            return None
        key = str(self._inode)
        for table in ("/proc/net/udp", "/proc/net/udp6"):
            try:
                with open(table, encoding="ascii") as fh:
                    next(fh, None)  # the header
                    for line in fh:
                        cols = line.split()
                        if len(cols) >= 13 and cols[9] == key:
                            return int(cols[12])
            except (OSError, ValueError):
                continue
        return None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def error_received(self, exc: Exception) -> None:
        # e.g. ICMP port unreachable from a client that went away: its subscription expires
        log.debug("UDP error: %s", exc)

    async def close(self) -> None:
        for limiter in self._limiters():
            limiter.flush(force=True)
        for task in list(self._tasks):
            task.cancel()
        if self.transport is not None:
            self.transport.close()
        self.subscribers.clear()

    # ---- sending -------------------------------------------------------------------------------
    def buffered(self) -> int:
        return self.transport.get_write_buffer_size() if self.transport is not None else 0

    def sendto(self, data: bytes, addr: Addr) -> None:
        if self.transport is None or self.transport.is_closing() or len(data) > MAX_DATAGRAM:
            return
        try:
            self.transport.sendto(data, addr)
        except OSError:
            log.debug("sendto %s failed", addr, exc_info=True)

    def _error(self, addr: Addr, code: str, message: str, request_id: int | None = None,
               fatal: bool = False) -> None:
        if not self._err_rate.allow(addr, time.monotonic()):
            self.stats["errors_suppressed"] += 1
            return
        self.sendto(encode(Error(code=code, message=message[:300], id=request_id, fatal=fatal)), addr)

    # ---- receiving -----------------------------------------------------------------------------
    def datagram_received(self, data: bytes, addr: Addr) -> None:  # type: ignore[override]
        self.stats["received"] += 1
        addr = (addr[0], addr[1])
        if self.hub.closing:
            return
        if len(data) > MAX_DATAGRAM:
            self.stats["rejected"] += 1
            message = f"{len(data)}-byte datagram exceeds the {MAX_DATAGRAM}-byte limit"
            self._invalid(addr, "too_large", message)
            self._error(addr, "too_large", message)
            return
        try:
            msg = decode(data, max_size=MAX_DATAGRAM)
        except VersionError as exc:
            self.stats["rejected"] += 1
            self._invalid(addr, "version_mismatch", exc.message)
            self._drop(addr)
            self._error(addr, "version_mismatch", exc.message, exc.request_id, fatal=True)
            return
        except ProtocolError as exc:
            self.stats["rejected"] += 1
            self._invalid(addr, exc.code, exc.message)
            self._error(addr, exc.code, exc.message, exc.request_id)
            return
        except Exception:  # decode promises ProtocolError only; never let a datagram kill us
            self.stats["rejected"] += 1
            self.client_errors["internal"] += 1
            log.exception("unexpected failure decoding a datagram from %s", addr)
            return
        if isinstance(msg, Subscribe):
            self._on_subscribe(msg, addr)
        elif isinstance(msg, Unsubscribe):
            self._drop(addr)
        elif isinstance(msg, Control):
            self._on_control(msg, addr)
        elif isinstance(msg, Error):
            self.error_log.log("reported", "UDP client %s:%s reported error %s: %s", addr[0], addr[1], msg.code,
                               msg.message, detail=msg.code)
        else:
            message = f"a client does not send {msg.type!r} messages"
            self._invalid(addr, "bad_message", message)
            self._error(addr, "bad_message", message)

    def _drop(self, addr: Addr) -> None:
        sub = self.subscribers.pop(addr, None)
        if sub is not None:
            self.hub.remove(sub)

    def _on_subscribe(self, msg: Subscribe, addr: Addr) -> None:
        now = time.monotonic()
        if not (self._sub_rate.allow(addr, now) and self._ip_rate.allow(addr[0], now)):
            self.stats["rate_limited"] += 1
            self.refusal_log.log("rate_limited", "UDP subscribe from %s:%s rate-limited (more than %g/s, burst %d; "
                                 "--udp-subscribe-rate)", addr[0], addr[1], self.settings.udp_subscribe_rate,
                                 self.settings.udp_subscribe_burst)
            self._error(addr, "rate_limited", "too many subscribe datagrams; renew every udp_ttl/3 seconds")
            return
        if self.settings.udp_read_token_required and not self.hub.token_ok(msg.token):
            self.stats["unauthorized"] += 1
            self.refusal_log.log("unauthorized", "refused UDP subscriber %s:%s: %s token", addr[0], addr[1],
                                 "no" if msg.token is None else "wrong")
            self._drop(addr)
            why = ("this server requires a token to subscribe" if self.settings.read_token_required else
                   "this server is open to the network: UDP subscribers must present its token (or use the "
                   "WebSocket)")
            self._error(addr, "unauthorized", why, fatal=True)
            return
        sub = self.subscribers.get(addr)
        if sub is None:
            if len(self.subscribers) >= self.settings.udp_max_subscribers:
                self.stats["full"] += 1
                self.refusal_log.log("full", "refused UDP subscriber %s:%s: %d subscribers is the maximum "
                                     "(--udp-max-subscribers)", addr[0], addr[1], self.settings.udp_max_subscribers)
                self._error(addr, "failed", f"the server has its maximum of {self.settings.udp_max_subscribers} "
                                            f"UDP subscribers")
                return
            sub = UdpSubscriber(addr, self, msg.client, msg.streams)
            self.subscribers[addr] = sub
            self.sendto(self.hub.hello_bytes(), addr)
            self.hub.add(sub)
        else:
            sub.renew(msg.client, msg.streams)
            self.sendto(self.hub.hello_bytes(), addr)

    def _on_control(self, msg: Control, addr: Addr) -> None:
        now = time.monotonic()
        key = (addr, msg.id)
        what = _request_digest(msg)
        cached = self._control.get(key)
        if cached is not None and now - cached[0] < CONTROL_CACHE_TTL and cached[2] == what:
            if cached[1] is not None:  # a retry: the same answer again
                self.sendto(cached[1], addr)
            return  # still running: the answer will come
        # (the same id with another op or args is a new request, not a retry: run it)
        self._control[key] = (now, None, what)
        self._control.move_to_end(key)
        while len(self._control) > MAX_CONTROL_CACHE:
            self._control.popitem(last=False)
        task = asyncio.ensure_future(self._run_control(msg, addr, key, what))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _run_control(self, msg: Control, addr: Addr, key: tuple[Addr, int], what: bytes) -> None:
        answer: Message = await self.hub.control(msg, Peer("udp", f"{addr[0]}:{addr[1]}", self.subscribers.get(addr)))
        try:
            data = encode(answer, max_size=MAX_DATAGRAM)
        except ProtocolError as exc:
            compact = _compact_status(answer) if msg.op == "get_status" and isinstance(answer, Ack) else None
            data = compact if compact is not None else self._unsendable_answer(msg, answer, exc, addr)
        entry = self._control.get(key)
        if entry is not None and entry[2] == what:  # (not since replaced by another request)
            self._control[key] = (time.monotonic(), data, what)
        self.sendto(data, addr)

    def _unsendable_answer(self, msg: Control, answer: Message, exc: ProtocolError, addr: Addr) -> bytes:
        """The error that replaces an answer that cannot go in a datagram; the operation ran (or failed)."""
        ran = isinstance(answer, Ack)
        what = f"{msg.op[:32]} ran" if ran else f"{msg.op[:32]} failed"
        if exc.code == "too_large":
            self.stats["answers_too_large"] += 1
            try:
                size = f"({len(encode(answer))} bytes) "
            except ProtocolError:
                size = ""
            code = "too_large"
            message = (f"{what}, but its answer {size}does not fit a {MAX_DATAGRAM}-byte datagram: "
                       f"send this request over the WebSocket to get the answer")
        else:  # content msgpack cannot carry (does not happen with the hub's answers)
            code, message = "failed", f"{what}, but its answer could not be encoded: {exc.message}"
        self.refusal_log.log("answer_too_large", "control %s from %s:%s: %s", msg.op[:32], addr[0], addr[1],
                             message, detail=msg.op[:32])
        return encode(Error(code=code, message=message[:512], id=msg.id))
