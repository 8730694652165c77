"""Plain HTTP on the WebSocket port: the preview page's static files and a status JSON.

Files come from the package data folder ``server/web/``.  Only simple names are served
(letters, digits, ``._-`` and ``/``), resolved inside that folder: ``..``, absolute paths,
hidden files and anything outside are refused with 404.  ``GET /status.json`` gives the
server status (the same map as the ``get_status`` control).
"""

from __future__ import annotations

import json
import urllib.parse
import mimetypes
import re
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from websockets.datastructures import Headers
from websockets.http11 import Response

if TYPE_CHECKING:
    from server.hub.hub import Hub

_SAFE = re.compile(r"^[A-Za-z0-9_\-][A-Za-z0-9_.\-]*(/[A-Za-z0-9_\-][A-Za-z0-9_.\-]*)*$")
MAX_FILE = 8 << 20

TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".mjs": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".json": "application/json",
    ".svg": "image/svg+xml",
    ".png": "image/png",
    ".ico": "image/x-icon",
    ".txt": "text/plain; charset=utf-8",
}


def _response(status: int, reason: str, body: bytes, content_type: str) -> Response:
    headers = Headers()
    headers["Content-Type"] = content_type
    headers["Content-Length"] = str(len(body))
    headers["Cache-Control"] = "no-cache"
    headers["X-Content-Type-Options"] = "nosniff"
    headers["Connection"] = "close"
    return Response(status, reason, headers, body)


def _request_token(request: Any) -> str | None:
    """The token a request carries: ``Authorization: Bearer T`` or the query's ``token=T``."""
    auth = request.headers.get("Authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    query = request.path.split("?", 1)[1] if "?" in request.path else ""
    values = urllib.parse.parse_qs(query.split("#", 1)[0]).get("token")
    return values[0] if values else None


def not_found() -> Response:
    return _response(404, "Not Found", b"not found\n", "text/plain; charset=utf-8")


class StaticSite:
    def __init__(self, root: Path | None = None) -> None:
        if root is None:
            root = Path(str(resources.files("server") / "web"))
        self.root = root.resolve()
        self.served = 0
        self.refused = 0

    def resolve(self, url_path: str) -> Path | None:
        """The file for ``url_path`` (without query), or None when refused/absent."""
        path = url_path.split("?", 1)[0].split("#", 1)[0]
        if path in ("", "/"):
            path = "/index.html"
        rel = path.lstrip("/")
        if not _SAFE.match(rel) or ".." in rel.split("/"):
            return None
        candidate = (self.root / rel).resolve()
        try:
            candidate.relative_to(self.root)
        except ValueError:
            return None
        if not candidate.is_file():
            return None
        return candidate

    def respond(self, connection: Any, request: Any, hub: "Hub | None" = None) -> Response:
        path = request.path.split("?", 1)[0]
        if path == "/status.json" and hub is not None:
            if hub.settings.read_token_required and not hub.token_ok(_request_token(request)):
                # (the status names the source, e.g. a file path, and the marker profile)
                self.refused += 1
                return _response(401, "Unauthorized", b'{"error": "unauthorized: this server requires its token '
                                 b'(?token=... or Authorization: Bearer ...)"}\n', "application/json")
            body = json.dumps(hub.status()).encode()
            return _response(200, "OK", body, "application/json")
        file = self.resolve(request.path)
        if file is None:
            self.refused += 1
            return not_found()
        size = file.stat().st_size
        if size > MAX_FILE:
            self.refused += 1
            return not_found()
        self.served += 1
        ctype = TYPES.get(file.suffix.lower()) or mimetypes.guess_type(file.name)[0] or "application/octet-stream"
        return _response(200, "OK", file.read_bytes(), ctype)
