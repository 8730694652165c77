"""A video file through OpenCV (time = media position).

A failed ``cap.read()`` is not taken for the end of the file when the container says more
frames follow (``CAP_PROP_FRAME_COUNT``, with :data:`COUNT_TOLERANCE`): the source retries
the read (OpenCV's FFmpeg backend moves on past a packet it cannot decode), then seeks past
the bad spot a few times, and gives up only when nothing decodes.  Frames lost on the way are
counted (``frames_lost``, from the timestamps of the frames that decode after a bad spot, and
the frames after the point where decoding stopped), and ``end_problem`` says why a pass ended
incomplete ("" for a file read to its end with every frame), which the capture thread reports.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from .base import SourceBase, SourceError, SourceFrame

log = logging.getLogger(__name__)

#: CAP_PROP_FRAME_COUNT can be off by a few frames (edit lists, estimated counts): an end this
#: close to it (frames, or COUNT_TOLERANCE_FRACTION of the count if more) is a normal end
COUNT_TOLERANCE = 3
COUNT_TOLERANCE_FRACTION = 0.005
#: failed reads in a row at a bad spot before seeking past it (measured: FFmpeg needed up to
#: 24 on an MPEG-4 part 2 file with a fifth of its bytes overwritten)
READ_RETRIES = 32
#: seeks past a bad spot (0, 1, 3, 7, ... frames beyond it) before giving up on the rest of the
#: file: enough to reach the end of any file (the doubling stops there), so a decodable tail is
#: found however long the damage (8 gave up 128 frames past it); the first seek that decodes is
#: then bisected back to the earliest frame that does
SEEK_RETRIES = 24


class VideoSource(SourceBase):
    live = False
    self_paced = False

    def __init__(self, path: Path | str, *, log_damage: bool = True) -> None:
        """``log_damage`` False: the damaged spots are logged at DEBUG only (a second decode of a
        file whose damage was already reported, e.g. ``track --annotate``'s)."""
        self.path = Path(path)
        self.description = f"video:{self.path.name}"
        self._cap: cv2.VideoCapture | None = None
        self._fps = 0.0
        self._size = (0, 0)
        #: frames the container says it holds (CAP_PROP_FRAME_COUNT; 0 = unknown)
        self.frame_count = 0
        #: frames lost to decoding errors so far, over every pass (loop): frames skipped at bad
        #: spots and the frames after a point where decoding stopped
        self.frames_lost = 0
        #: failed reads inside the file (not at its end) so far, over every pass
        self.read_errors = 0
        #: frames a damaged stream decoded out of order (timestamp behind what was delivered), skipped
        self.stale_frames = 0
        #: why the last pass ended incomplete ("" = read to the end, every frame decoded)
        self.end_problem = ""
        #: the first damaged spot is logged as a warning, the others (and later passes) at DEBUG
        self._warned = not log_damage
        #: the pass began with a seek to frame 0 (rewind), not with an open
        self._seeked = False
        self._reset_pass()

    def _open_capture(self) -> cv2.VideoCapture:
        """The OpenCV capture (tests put a scripted one in its place)."""
        return cv2.VideoCapture(str(self.path))

    def _reset_pass(self) -> None:
        #: media index of the next frame (frame i has t = i / fps)
        self._index = 0
        self._decoded = 0
        self._lost = 0
        #: a read failed inside the file this pass: the frames' timestamps place what follows
        self._damaged = False
        self._pts_base: int | None = None
        #: the timestamps move (some backends give 0 for every frame: then only the count counts)
        self._pts_moving = False
        self._pts_last = -1
        self._bad_spots = 0
        #: (frame, failed reads, how) of the bad spot just got past, logged with the next frame
        self._recovery: tuple[int, int, str] | None = None

    def open(self) -> None:
        self.close()
        cap = self._open_capture()
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"cannot open video {str(self.path)!r} (missing, or a format OpenCV cannot read)")
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self._fps = fps if 0.5 <= fps <= 1000.0 else 30.0
        self._size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        count = cap.get(cv2.CAP_PROP_FRAME_COUNT)
        self.frame_count = int(count) if count and 0 < count < 1e9 else 0
        self._cap = cap
        self._reset_pass()
        self.end_problem = ""

    @property
    def tolerance(self) -> int:
        """Frames the container's frame count may be off by."""
        return max(COUNT_TOLERANCE, int(self.frame_count * COUNT_TOLERANCE_FRACTION))

    # ---- reading -------------------------------------------------------------------------------
    def read(self) -> SourceFrame | None:
        if self._cap is None:
            raise SourceError(f"{self.description} is not open")
        for _ in range(READ_RETRIES):
            ok, image = self._cap.read()
            if not (ok and image is not None) and self._seeked and self._decoded == 0 and self._index == 0:
                # a seek to frame 0 that the backend acked but cannot serve (a one-frame file):
                # re-open instead, once
                self._seeked = False
                self.open()
                assert self._cap is not None
                ok, image = self._cap.read()
            self._seeked = False
            if not (ok and image is not None):
                image = self._recover()
                if image is None:  # the end (normal, or decoding gave up)
                    return None
            frame = self._deliver(image)
            if self._recovery is not None:
                self._log_recovery()
            if frame is not None:
                return frame
        # nothing but stale frames (timestamps behind what was delivered) for a while
        return self._finish(gave_up=True)

    def _pts_index(self) -> int | None:
        """The media index of the frame just decoded, from its timestamp (None when unknown)."""
        assert self._cap is not None
        try:
            ms = float(self._cap.get(cv2.CAP_PROP_POS_MSEC))
        except cv2.error:
            return None
        if not ms >= 0.0:  # NaN
            return None
        raw = int(round(ms * self._fps / 1000.0))
        if self._pts_base is None:
            # the first frame's timestamp is frame 0's, whatever the container's start offset; but
            # when reads failed before any frame decoded, the frames before it were lost: its
            # timestamp is then taken as it is (a file whose first 7 frames are damaged starts at 7)
            self._pts_base = 0 if (self._damaged and self._decoded == 0 and raw >= self._index) else raw - self._index
        pts = raw - self._pts_base
        if pts > 0:
            self._pts_moving = True
        return pts if self._pts_moving else None  # a backend without timestamps says 0 throughout

    def _deliver(self, image: np.ndarray) -> SourceFrame | None:
        """The decoded ``image`` as the next frame; None for a stale one (a damaged stream's)."""
        index = self._index
        pts = self._pts_index()
        if pts is not None:
            # only once a read failed: an intact file keeps t = frame count / fps exactly
            if self._damaged and pts < index:  # behind what was delivered: skip it
                self.stale_frames += 1
                return None
            self._pts_last = max(self._pts_last, pts)
            if self._damaged and pts > index:
                self._lose(pts - index)
                index = pts
        self._index = index + 1
        self._decoded += 1
        self._size = (image.shape[1], image.shape[0])
        return SourceFrame(image, index / self._fps)

    def _lose(self, n: int) -> None:
        if n > 0:
            self._lost += n
            self.frames_lost += n

    def _position(self) -> int:
        """How far into the file this pass got (frames), by count or by timestamp."""
        return max(self._index, self._pts_last + 1)

    def _near_end(self) -> bool:
        return self.frame_count <= 0 or self._position() >= self.frame_count - self.tolerance

    def _recover(self) -> np.ndarray | None:
        """A read failed: the end of the file (None), or a bad spot to get past (retry, then seek)."""
        assert self._cap is not None
        cap = self._cap
        if self._near_end():
            if self.frame_count > 0:  # at the container's end: a normal end
                return self._finish(gave_up=False)
            retries = 2  # length unknown: one more read tells a bad spot from the end
        else:
            retries = READ_RETRIES
        start, errors = self._index, 1
        for _ in range(retries - 1):
            ok, image = cap.read()
            if ok and image is not None:
                return self._recovered(start, errors, image, "retrying")
            errors += 1
        if self.frame_count <= 0:  # nothing to seek towards: the end
            return self._finish(gave_up=False)
        step = 1
        last_fail: int | None = None
        for _ in range(SEEK_RETRIES):
            target = self._position() + step - 1  # the frame that failed, then 1, 3, 7, ... past it
            step *= 2
            if target >= self.frame_count:
                break
            moved, image = self._probe(target)
            if not moved:
                break
            if image is None:
                errors += 1
                last_fail = target
                continue
            if last_fail is not None and target - last_fail > 1:
                # the doubling overshoots the first decodable frame by up to half its step: bisect back
                lo, hi, best, at_hi = last_fail, target, image, True
                while hi - lo > 1:
                    mid = (lo + hi) // 2
                    moved, found = self._probe(mid)
                    if not moved:
                        break
                    if found is None:
                        lo, at_hi = mid, False
                        errors += 1
                    else:
                        hi, best, at_hi = mid, found, True
                if not at_hi:  # the reader sits after a failed probe: read the chosen frame again
                    moved, found = self._probe(hi)
                    if found is None and hi != target:
                        hi = target
                        moved, found = self._probe(target)
                    if found is None:
                        errors += 1
                        continue
                    best = found
                target, image = hi, best
            pts = self._pts_index()
            if pts is None:  # no timestamps: trust the seek
                self._lose(target - self._index)
                self._index = max(self._index, target)
            return self._recovered(start, errors, image, f"seeking to frame {target}")
        self.read_errors += errors
        return self._finish(gave_up=True)

    def _probe(self, target: int) -> tuple[bool, np.ndarray | None]:
        """Seek to frame ``target`` and read it: (the seek worked, the image or None when it does not
        decode or lands before the bad spot)."""
        assert self._cap is not None
        try:
            moved = bool(self._cap.set(cv2.CAP_PROP_POS_FRAMES, target))
        except cv2.error:
            moved = False
        if not moved:
            return False, None
        ok, image = self._cap.read()
        if not (ok and image is not None):
            return True, None
        pts = self._pts_index()
        if pts is not None and pts < self._index:  # landed before the bad spot
            return True, None
        return True, image

    def _recovered(self, start: int, errors: int, image: np.ndarray, how: str) -> np.ndarray:
        self._damaged = True
        self._bad_spots += 1
        self.read_errors += errors
        self._recovery = (start, errors, how)
        return image

    def _log_recovery(self) -> None:
        assert self._recovery is not None
        start, errors, how = self._recovery
        self._recovery = None
        first = not self._warned
        self._warned = True
        log.log(logging.WARNING if first else logging.DEBUG,
                "%s: %d failed read%s at frame %d%s; decoding resumed at frame %d by %s (%d frames lost so far "
                "in this pass)%s", self.description, errors, "" if errors == 1 else "s", start,
                f" of {self.frame_count}" if self.frame_count else "", self._index - 1, how, self._lost,
                "; further damaged spots are logged at DEBUG" if first else "")

    def _finish(self, *, gave_up: bool) -> None:
        """The pass ended: count the frames it lost, say why it was incomplete."""
        count, position = self.frame_count, self._position()
        stopped_early = gave_up or (count > 0 and count - position > self.tolerance)
        # the exact loss: the frames up to where the pass got (or up to the container's end, when
        # it stopped short of it) that were not delivered.  The running count (_lose, from the
        # timestamps) may differ by the out-of-order frames of a damaged stream: it is set right here
        end_at = count if stopped_early and count > 0 else position
        lost = max(0, end_at - self._decoded)
        if not (self._damaged or stopped_early) and lost <= self.tolerance:
            lost = 0  # an intact file whose timestamps or count are a little off
        self.frames_lost += lost - self._lost
        self._lost = lost
        of = f" of {count}" if count > 0 else ""
        if stopped_early:
            self.end_problem = f"decoding stopped at frame {position}{of} ({self._decoded} frames decoded, {lost} lost)"
        elif lost > 0:
            self.end_problem = f"{lost}{of} frames lost to decoding errors ({self._decoded} decoded)"
        else:
            self.end_problem = ""
        return None

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def rewind(self) -> bool:
        if self._cap is None:
            return False
        if not self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0):
            self.open()  # some backends cannot seek: re-open instead
        else:
            self._seeked = True  # read() re-opens if the seek does not deliver (a one-frame file)
        self._reset_pass()
        return True
