"""Server URLs: ``ws://HOST:PORT/`` (WebSocket) and ``udp://HOST:PORT`` (UDP)."""

from __future__ import annotations

from dataclasses import dataclass
from urllib.parse import urlsplit

DEFAULT_WS_PORT = 8765
DEFAULT_UDP_PORT = 8766


@dataclass(frozen=True)
class ServerURL:
    """A parsed server address."""

    transport: str  # "ws" or "udp"
    host: str
    port: int
    #: the URL to give to the WebSocket library (``ws://host:port/path``); for UDP the input URL
    url: str


def parse_url(url: str) -> ServerURL:
    """Parse ``ws://``, ``wss://`` or ``udp://`` URLs; raises ValueError with a clear message."""
    if not isinstance(url, str) or "://" not in url:
        raise ValueError(f"expected a URL like ws://127.0.0.1:{DEFAULT_WS_PORT} or "
                         f"udp://127.0.0.1:{DEFAULT_UDP_PORT}, got {url!r}")
    parts = urlsplit(url)
    scheme = parts.scheme.lower()
    if scheme not in ("ws", "wss", "udp"):
        raise ValueError(f"unsupported URL scheme {parts.scheme!r} in {url!r} (use ws://, wss:// or udp://)")
    try:
        port = parts.port
    except ValueError as exc:
        raise ValueError(f"bad port in {url!r}: {exc}") from None
    host = parts.hostname or "127.0.0.1"
    if scheme == "udp":
        return ServerURL("udp", host, port or DEFAULT_UDP_PORT, url)
    port = port or (443 if scheme == "wss" else DEFAULT_WS_PORT)
    netloc = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    path = parts.path or "/"
    if parts.query:
        path += "?" + parts.query
    return ServerURL("ws", host, port, f"{scheme}://{netloc}{path}")
