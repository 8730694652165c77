"""A tiny FaceRelay UDP server for the C4D plugin tests (loopback only, real msgpack package).

It answers ``subscribe`` with ``hello``, records what clients send, and sends frames the test asks
for (in any order, duplicated, or with gaps).  It is NOT the product server (server/cli/serve.py).
"""

from __future__ import annotations

import socket
import threading
import time
from typing import Any, Callable, Dict, List, Optional, Tuple

import msgpack

from protocol.names import ARKIT_MAP, CHANNEL_NAMES, POINT_NAMES

T0 = 1_765_000_000_000_000


def hello_map(session: str = "sess-1", version: Tuple[int, int] = (1, 0), channels: Optional[List[str]] = None,
              udp_ttl: float = 5.0) -> Dict[str, Any]:
    chans = list(channels or CHANNEL_NAMES)
    return {
        "v": list(version), "type": "hello", "server": "facerelay", "server_version": "test", "session": session,
        "streams": [{"id": 0, "kind": "face", "source": "fake", "mode": "markerless", "width": 640, "height": 480,
                     "fps": 30.0}],
        "points": list(POINT_NAMES), "channels": chans,
        "arkit": [[a, chans.index(c), g] for a, c, g in ARKIT_MAP if c in chans],
        "heartbeat": 1.0, "udp_ttl": udp_ttl, "control_token_required": False,
    }


def frame_map(seq: int, channels: Dict[str, float], t_cap: Optional[int] = None, state: str = "tracking",
              names: Optional[List[str]] = None, points: Optional[Dict[str, Tuple[float, float]]] = None,
              t: Optional[float] = None) -> Dict[str, Any]:
    names = list(names or CHANNEL_NAMES)
    t_cap = T0 + seq * 33_333 if t_cap is None else t_cap
    pts: List[Any] = []
    for n in POINT_NAMES:
        p = (points or {}).get(n)
        pts.append(None if p is None else [float(p[0]), float(p[1]), 0.9, True])
    return {
        "v": [1, 0], "type": "frame", "stream": 0, "seq": seq % (1 << 32), "t_cap": t_cap, "t_send": t_cap + 1000,
        "t": (seq / 30.0) if t is None else t, "state": state, "mode": "markerless", "size": [640, 480],
        "face": [220.0, 140.0, 200.0, 200.0] if state == "tracking" else None, "conf": 0.9, "points": pts,
        "channels": [channels.get(n) for n in names], "markers": [],
    }


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True, use_single_float=True)


class FakeUdpServer:
    """Loopback UDP server; ``on_control(msg) -> reply map or None`` decides control answers."""

    def __init__(self, session: str = "sess-1", version: Tuple[int, int] = (1, 0),
                 on_control: Optional[Callable[[Dict[str, Any]], Optional[Dict[str, Any]]]] = None,
                 port: int = 0, udp_ttl: float = 5.0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.session = session
        self.version = version
        self.udp_ttl = udp_ttl
        self.on_control = on_control
        self.received: List[Dict[str, Any]] = []
        self.clients: List[Tuple[str, int]] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(2048)
            except socket.timeout:
                continue
            except OSError:
                return
            try:
                msg = msgpack.unpackb(data, raw=False)
            except Exception:
                continue
            with self._lock:
                self.received.append(msg)
            kind = msg.get("type")
            if kind == "subscribe":
                with self._lock:
                    if addr not in self.clients:
                        self.clients.append(addr)
                self.sock.sendto(pack(hello_map(self.session, self.version, udp_ttl=self.udp_ttl)), addr)
            elif kind == "unsubscribe":
                with self._lock:
                    if addr in self.clients:
                        self.clients.remove(addr)
            elif kind == "control" and self.on_control is not None:
                reply = self.on_control(msg)
                if reply is not None:
                    self.sock.sendto(pack(reply), addr)

    def messages(self, kind: str) -> List[Dict[str, Any]]:
        with self._lock:
            return [m for m in self.received if m.get("type") == kind]

    def wait_client(self, timeout: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if self.clients:
                    return True
            time.sleep(0.01)
        return False

    def send(self, obj: Any) -> None:
        data = obj if isinstance(obj, bytes) else pack(obj)
        with self._lock:
            clients = list(self.clients)
        for addr in clients:
            self.sock.sendto(data, addr)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


def wait_for(cond: Callable[[], bool], timeout: float = 5.0, step: float = 0.01) -> bool:
    """Poll ``cond`` until true or ``timeout`` s pass (tests assert on the result, not on time)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step)
    return bool(cond())
