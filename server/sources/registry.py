"""``--source`` spec -> a Source.  Other modules add schemes with ``register_source_scheme``.

Built in: ``camera:N``, device paths (``/dev/videoN``), video files, image folders,
``synthetic``.  ``auto`` (try camera 0, fall back to synthetic) is resolved by the server
because it has to try opening the camera.  A scheme registered later, e.g. by the takes engine::

    from server.sources.registry import register_source_scheme
    register_source_scheme("replay", lambda arg, settings: ReplaySource(arg, speed=...))

makes ``--source replay:TAKE`` work.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from .base import Source, SourceError

if TYPE_CHECKING:
    from server.config import ServerSettings

SourceFactory = Callable[[str, "ServerSettings"], Source]

_SCHEMES: dict[str, SourceFactory] = {}
_SCHEME_RE = re.compile(r"^([a-z][a-z0-9_+-]{1,31}):(.*)$", re.IGNORECASE)


def register_source_scheme(scheme: str, factory: SourceFactory) -> None:
    """Make ``--source SCHEME:ARG`` call ``factory(ARG, settings)``; replaces an earlier one."""
    if not re.fullmatch(r"[a-z][a-z0-9_+-]{1,31}", scheme):
        raise ValueError(f"invalid source scheme {scheme!r}")
    _SCHEMES[scheme.lower()] = factory


def source_schemes() -> list[str]:
    return sorted(_SCHEMES)


def _camera(arg: str, settings: "ServerSettings") -> Source:
    from .camera import CameraSource

    arg = arg.strip()
    device: int | str
    if arg == "":
        device = 0
    elif arg.isdigit():
        device = int(arg)
    elif re.fullmatch(r"/dev/video\d+", arg):
        device = arg  # may be unplugged now: the capture thread reopens it with back-off
    elif re.match(r"^[a-z][a-z0-9+.-]*://", arg, re.IGNORECASE):
        device = arg  # a network camera (rtsp://, http://): OpenCV opens the stream
    else:
        path = Path(arg).expanduser()
        if path.is_file():
            raise SourceError(f"camera:{arg} is a file: for a video file give its path alone (--source {arg})")
        if not path.exists():
            if arg.startswith("/") or arg.startswith("."):
                raise SourceError(f"camera device {arg!r} does not exist")
            raise SourceError(f"camera:{arg!r} is not a camera index (camera:0), a device path "
                              f"(camera:/dev/video0) or a stream URL (camera:rtsp://...)")
        device = str(path)
    return CameraSource(device, width=settings.width, height=settings.height,
                        fps=settings.fps)


_SYNTHETIC_ARG_RE = re.compile(r"^(\d{1,5})x(\d{1,5})(?:@(\d+(?:\.\d+)?))?$", re.IGNORECASE)


def _synthetic(arg: str, settings: "ServerSettings") -> Source:
    """``synthetic`` (size and rate from --width/--height/--fps) or ``synthetic:WxH[@FPS]``,
    the form the server logs, so a logged source spec can be pasted back."""
    from .synthetic_source import SyntheticSource

    width, height, fps = settings.width, settings.height, settings.fps
    arg = arg.strip()
    if arg:
        m = _SYNTHETIC_ARG_RE.match(arg)
        if m is None:
            raise SourceError(
                f"synthetic source: {arg!r} is not WIDTHxHEIGHT or WIDTHxHEIGHT@FPS "
                f"(e.g. synthetic:640x480@30)"
            )
        width, height = int(m.group(1)), int(m.group(2))
        if m.group(3) is not None:
            fps = float(m.group(3))
        if not (16 <= width <= 7680 and 16 <= height <= 4320):
            raise SourceError(
                f"synthetic source: size {width}x{height} is outside 16..7680 x 16..4320 px")
        if not 0.0 < fps <= 240.0:
            raise SourceError(f"synthetic source: rate {fps:g} fps is outside (0, 240]")
    return SyntheticSource(width, height, fps, settings.seed,
                           markers=settings.mode == "markers")


register_source_scheme("camera", _camera)
register_source_scheme("synthetic", _synthetic)


def make_source(spec: str, settings: "ServerSettings") -> Source:
    """The source for a ``--source`` spec; raises SourceError with a clear message."""
    spec = spec.strip()
    if spec.lower() == "synthetic":
        return _SCHEMES["synthetic"]("", settings)
    if re.fullmatch(r"/dev/video\d+", spec):
        return _camera(spec, settings)
    path = Path(spec).expanduser()
    if path.is_dir():
        from .folder import FolderSource

        return FolderSource(path, fps=settings.fps)
    if path.is_file():
        from .video import VideoSource

        return VideoSource(path)
    m = _SCHEME_RE.match(spec)
    if m and m.group(1).lower() in _SCHEMES:
        return _SCHEMES[m.group(1).lower()](m.group(2), settings)
    if m:
        raise SourceError(
            f"unknown source scheme {m.group(1)!r} in {spec!r} (known: {', '.join(source_schemes())})"
        )
    raise SourceError(
        f"source {spec!r} is not a camera (camera:N, /dev/videoN), an existing video file or image "
        f"folder, or 'synthetic'"
    )
