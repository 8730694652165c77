"""A video file through OpenCV (time = media position)."""

from __future__ import annotations

from pathlib import Path

import cv2

from .base import SourceBase, SourceError, SourceFrame


class VideoSource(SourceBase):
    live = False
    self_paced = False

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self.description = f"video:{self.path.name}"
        self._cap: cv2.VideoCapture | None = None
        self._fps = 0.0
        self._size = (0, 0)
        self._index = 0

    def open(self) -> None:
        self.close()
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"cannot open video {str(self.path)!r} (missing, or a format OpenCV cannot read)")
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self._fps = fps if 0.5 <= fps <= 1000.0 else 30.0
        self._size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        self._cap = cap
        self._index = 0

    def read(self) -> SourceFrame | None:
        if self._cap is None:
            raise SourceError(f"{self.description} is not open")
        ok, image = self._cap.read()
        if not ok or image is None:
            return None
        t = self._index / self._fps
        self._index += 1
        self._size = (image.shape[1], image.shape[0])
        return SourceFrame(image, t)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def rewind(self) -> bool:
        if self._cap is None:
            return False
        if not self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0):
            self.open()  # some backends cannot seek: re-open instead
        self._index = 0
        return True
