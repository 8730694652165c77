"""What the hub needs from a subscriber; each transport implements it (WebSocket, UDP)."""

from __future__ import annotations

import time
from typing import ClassVar


class Subscriber:
    """One receiver of the frame stream.

    The hub calls ``offer_frame`` with the frame's wire bytes (encoded once for everyone);
    a subscriber that cannot take it now keeps only the newest one or skips it, counting
    ``dropped``.  ``send`` is for hello/state/ack/error, which must not be skipped.
    ``poll`` runs a few times a second: flush, watchdog, expiry; False = remove me.
    """

    transport: ClassVar[str] = "?"

    def __init__(self, key: str, client: str = "", streams: list[int] | None = None) -> None:
        self.key = key
        self.client = client
        self.streams = streams
        self.dropped = 0
        self.frames_sent = 0
        #: preview images skipped because the client could not take them (WebSocket only)
        self.preview_dropped = 0
        #: the part of ``dropped`` / ``preview_dropped`` already added to the hub's totals of gone
        #: subscribers (a WebSocket client may unsubscribe and subscribe again)
        self.dropped_banked = 0
        self.preview_dropped_banked = 0
        self.last_state = 0.0
        self.created = time.monotonic()
        # preview (WebSocket only)
        self.preview_on = False
        self.preview_fps = 10.0
        self.preview_width = 480
        self.preview_due = 0.0  # when the next preview image is due (monotonic s; hub._due)
        #: also send the tracker's marker mask with preview images (control ``preview {mask: true}``)
        self.preview_mask = False

    def wants(self, stream: int) -> bool:
        return self.streams is None or stream in self.streams

    def offer_frame(self, data: bytes) -> None:
        raise NotImplementedError

    def send(self, data: bytes) -> None:
        raise NotImplementedError

    def offer_preview(self, data: bytes) -> None:
        """Preview images are WebSocket only; others ignore them."""

    def poll(self, now: float) -> bool:
        return True

    def close(self, reason: str = "") -> None:
        """Drop the subscriber (the transport closes its side)."""

    def describe(self) -> str:
        return f"{self.transport}:{self.key}" + (f" ({self.client})" if self.client else "")
