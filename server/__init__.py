"""FaceRelay server: sources -> tracking -> hub -> transports."""

import os as _os

__version__ = "0.1.0"

# FFmpeg (inside OpenCV) writes every decoding error of a damaged video straight to stderr: a
# looping damaged file wrote ~1,700 "[h264 @ ...]" lines per 30 s, and with stderr on a pipe that
# nobody reads the decoder blocked on it.  Our sources report damage themselves (counted, and
# logged once: docs/server.md, "Damaged videos"), so FFmpeg is kept quiet unless the user sets
# OPENCV_FFMPEG_LOGLEVEL (read when OpenCV first opens a video, which is after this import).
_os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
