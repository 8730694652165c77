"""Annotated, reduced JPEG preview images, encoded off the event loop and only on demand.

The annotation is the tracking core's drawer ``server.tracking.draw.draw_annotations(image,
result)`` (shared with ``track --annotate``); until it is installed, a minimal drawing of the
face box and the points is used.  Encoding runs on its own single worker thread and a new
image is skipped while the previous one is still being encoded, so preview never delays
tracking or fan-out.
"""

from __future__ import annotations

import asyncio
import logging
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import cv2
import numpy as np

from server.tracking.result import TrackResult

log = logging.getLogger(__name__)

MAX_JPEG = 1 << 20

DrawFn = Callable[[np.ndarray, TrackResult], "np.ndarray | None"]


def _basic_draw(image: np.ndarray, result: TrackResult) -> np.ndarray:
    if result.face is not None:
        x, y, w, h = (int(round(v)) for v in result.face)
        cv2.rectangle(image, (x, y), (x + w, y + h), (0, 255, 0), 2)
    for p in result.points.values():
        colour = (0, 255, 255) if p.valid else (0, 128, 255)
        cv2.circle(image, (int(round(p.x)), int(round(p.y))), 3, colour, -1)
    for m in result.markers:
        cv2.drawMarker(image, (int(round(m.x)), int(round(m.y))), (255, 0, 255), cv2.MARKER_CROSS, 8, 1)
    return image


def resolve_drawer() -> tuple[DrawFn, str]:
    try:
        from server.tracking.draw import draw_annotations
    except ImportError as exc:
        if not (getattr(exc, "name", "") or "").startswith("server.tracking"):
            raise
        return _basic_draw, "basic"
    return draw_annotations, "tracking.draw"


def mask_image(mask: np.ndarray, roi: tuple[int, int, int, int], source_size: tuple[int, int],
               out_size: tuple[int, int]) -> bytes:
    """The ROI-sized binary ``mask`` (at ``roi`` = x, y, w, h in a ``source_size`` frame) placed
    on a black grey image of ``out_size`` (the preview's size), 255 where set, as PNG bytes."""
    sw, sh = source_size
    ow, oh = out_size
    out = np.zeros((oh, ow), np.uint8)
    x, y, w, h = (int(v) for v in roi)
    m = np.asarray(mask)
    if m.ndim != 2 or m.size == 0 or w <= 0 or h <= 0:
        raise ValueError(f"mask of shape {m.shape} for ROI {roi} is not a 2-D ROI mask")
    sx, sy = ow / float(sw), oh / float(sh)
    x0, y0 = int(round(x * sx)), int(round(y * sy))
    x1, y1 = int(round((x + w) * sx)), int(round((y + h) * sy))
    x0c, y0c, x1c, y1c = max(0, x0), max(0, y0), min(ow, x1), min(oh, y1)
    if x1c > x0c and y1c > y0c:
        scaled = cv2.resize((m > 0).astype(np.uint8) * 255, (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST)
        out[y0c:y1c, x0c:x1c] = scaled[y0c - y0:y1c - y0, x0c - x0:x1c - x0]
    ok, buf = cv2.imencode(".png", out)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


class PreviewEncoder:
    def __init__(self, quality: int = 70, draw: DrawFn | None = None) -> None:
        self.quality = int(quality)
        if draw is None:
            draw, name = resolve_drawer()
            log.debug("preview drawer: %s", name)
        self._draw = draw
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="preview")
        self.busy = False
        self.encoded = 0
        self.failures = 0

    def encode(self, image: np.ndarray, result: TrackResult | None, width: int,
               with_mask: bool = False) -> tuple[bytes, int, int, bytes | None]:
        """(jpeg, width, height, mask_png): the image annotated, scaled to ``width`` (never up),
        JPEG-coded; with ``with_mask`` and a result carrying a marker mask, also that mask placed
        at its ROI on a black image of the preview's size, PNG-coded (else None)."""
        h, w = image.shape[:2]
        scale = min(1.0, width / float(w))
        canvas = image.copy()
        if result is not None:
            try:
                out = self._draw(canvas, result)
                if isinstance(out, np.ndarray):
                    canvas = out
            except Exception:
                self.failures += 1
                log.debug("preview drawing failed", exc_info=True)
        if scale < 1.0:
            canvas = cv2.resize(canvas, (max(1, int(w * scale)), max(1, int(h * scale))),
                                interpolation=cv2.INTER_AREA)
        quality = self.quality
        while True:
            ok, buf = cv2.imencode(".jpg", canvas, [cv2.IMWRITE_JPEG_QUALITY, quality])
            if not ok:
                raise RuntimeError("JPEG encoding failed")
            if buf.nbytes <= MAX_JPEG or quality <= 10:
                break
            quality = max(10, quality - 20)
        if buf.nbytes > MAX_JPEG:
            raise RuntimeError("preview image too large even at the lowest quality")
        pw, ph = canvas.shape[1], canvas.shape[0]
        mask_png = None
        if with_mask and result is not None and result.mask is not None and result.mask_roi is not None:
            try:
                mask_png = mask_image(result.mask, result.mask_roi, (w, h), (pw, ph))
            except Exception:
                self.failures += 1
                log.debug("preview mask failed", exc_info=True)
        return buf.tobytes(), pw, ph, mask_png

    async def submit(self, image: np.ndarray, result: TrackResult | None, width: int,
                     with_mask: bool = False) -> tuple[bytes, int, int, bytes | None] | None:
        """Encode on the preview thread; None (skipped) when the previous image is still encoding."""
        if self.busy:
            return None
        self.busy = True
        try:
            loop = asyncio.get_running_loop()
            out = await loop.run_in_executor(self._executor, self.encode, image, result, width, with_mask)
            self.encoded += 1
            return out
        finally:
            self.busy = False

    def shutdown(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)
