"""A camera through OpenCV's VideoCapture (``camera:N`` or a device path)."""

from __future__ import annotations

import logging
import time

import cv2

from .base import SourceBase, SourceError, SourceFrame

log = logging.getLogger(__name__)


def _quiet_open(device: int | str) -> cv2.VideoCapture:
    """``cv2.VideoCapture(device)`` without OpenCV's own "can't open camera by index" warning on
    stderr: the capture thread retries a missing camera every few seconds, and says so itself
    (once, then a reminder a minute; server/capture.py)."""
    logging_mod = getattr(getattr(cv2, "utils", None), "logging", None)
    if logging_mod is None:  # pragma: no cover - an OpenCV build without its logging module
        return cv2.VideoCapture(device)
    old = logging_mod.getLogLevel()
    logging_mod.setLogLevel(logging_mod.LOG_LEVEL_ERROR)
    try:
        return cv2.VideoCapture(device)
    finally:
        logging_mod.setLogLevel(old)


class CameraSource(SourceBase):
    """A live camera.  ``read`` blocks until the camera delivers (it paces itself)."""

    live = True
    self_paced = True

    def __init__(self, device: int | str, width: int = 640, height: int = 480, fps: float = 30.0) -> None:
        self.device = device
        self.description = f"camera:{device}"
        self._want = (width, height, fps)
        self._cap: cv2.VideoCapture | None = None
        self._t0 = 0.0
        self._size = (0, 0)
        self._fps = 0.0

    def open(self) -> None:
        self.close()
        cap = _quiet_open(self.device)
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"cannot open {self.description}")
        width, height, fps = self._want
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        cap.set(cv2.CAP_PROP_FPS, fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # we want the newest frame, not a queue
        self._size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        self._fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self._cap = cap
        if not self._t0:
            self._t0 = time.monotonic()
        log.info("opened %s at %dx%d, %.1f fps", self.description, *self._size, self._fps)

    def read(self) -> SourceFrame | None:
        if self._cap is None:
            raise SourceError(f"{self.description} is not open")
        ok, image = self._cap.read()
        if not ok or image is None:
            raise SourceError(f"{self.description} stopped delivering frames")
        self._size = (image.shape[1], image.shape[0])
        return SourceFrame(image, time.monotonic() - self._t0)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def rewind(self) -> bool:
        return False
