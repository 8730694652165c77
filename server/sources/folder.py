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
        #: unreadable images skipped so far (all passes)
        self.skipped = 0
        self._pass_skipped = 0
        self._bad: set[Path] = set()
        #: why the last pass was incomplete ("" = every image read), which the capture thread
        #: reports (``source_ended`` "... ended incomplete: ...", as for a damaged video)
        self.end_problem = ""

    def open(self) -> None:
        if not self.path.is_dir():
            raise SourceError(f"image folder {str(self.path)!r} not found")
        self._files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self._files:
            raise SourceError(f"image folder {str(self.path)!r} holds no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
        self._index = 0
        self._pass_skipped = 0
        if not any(p not in self._bad and cv2.haveImageReader(str(p)) for p in self._files):
            raise SourceError(f"image folder {str(self.path)!r}: none of its {len(self._files)} images can be read")

    def read(self) -> SourceFrame | None:
        while self._index < len(self._files):
            path = self._files[self._index]
            t = self._index / self._fps
            self._index += 1
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is None:
                self.skipped += 1
                self._pass_skipped += 1
                # once per file: a looping folder meets the same file on every pass
                log.log(logging.DEBUG if path in self._bad else logging.WARNING, "skipping unreadable image %s",
                        path.name)
                self._bad.add(path)
                continue
            self._size = (image.shape[1], image.shape[0])
            return SourceFrame(image, t)
        if self._pass_skipped:
            self.end_problem = f"{self._pass_skipped} of {len(self._files)} images unreadable (skipped)"
        return None

    @property
    def frames_lost(self) -> int:
        """Frames lost: the unreadable images skipped (the capture thread's ``lost``, status ``dropped.source``)."""
        return self.skipped

    def close(self) -> None:
        pass

    def rewind(self) -> bool:
        self._index = 0
        self._pass_skipped = 0
        self.end_problem = ""
        return True
