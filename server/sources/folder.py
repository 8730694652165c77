"""A folder of images, in name order, at a fixed frame rate (time = index / fps)."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2

from .base import SourceBase, SourceError, SourceFrame

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm"}


class FolderSource(SourceBase):
    live = False
    self_paced = False

    def __init__(self, path: Path | str, fps: float = 30.0) -> None:
        self.path = Path(path)
        self.description = f"folder:{self.path.name}"
        self._fps = fps
        self._files: list[Path] = []
        self._index = 0
        self._size = (0, 0)
        #: unreadable images skipped so far
        self.skipped = 0

    def open(self) -> None:
        if not self.path.is_dir():
            raise SourceError(f"image folder {str(self.path)!r} not found")
        self._files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self._files:
            raise SourceError(f"image folder {str(self.path)!r} holds no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
        self._index = 0

    def read(self) -> SourceFrame | None:
        while self._index < len(self._files):
            path = self._files[self._index]
            t = self._index / self._fps
            self._index += 1
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is None:
                self.skipped += 1
                log.warning("skipping unreadable image %s", path.name)
                continue
            self._size = (image.shape[1], image.shape[0])
            return SourceFrame(image, t)
        return None

    @property
    def frames_lost(self) -> int:
        """Frames lost: the unreadable images skipped (the capture thread's ``lost``, status ``dropped.source``)."""
        return self.skipped

    def close(self) -> None:
        pass

    def rewind(self) -> bool:
        self._index = 0
        return True
