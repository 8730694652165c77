"""Wiring the takes engine into the live server: ``install()`` registers the recorder factory
(server.hub.recorder) and the ``replay:`` source scheme (server.sources.registry).

The server calls ``server.takes.integration.install()`` once at start-up, before it builds its
source and recorder.  Settings read (with ``getattr`` so older settings models still work):
``record`` (directory; default ``$FACERELAY_TAKES`` or ``./takes``), ``record_video`` (bool),
``speed`` (replay speed factor), ``realtime`` (False: replay as fast as the hub takes frames).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

from protocol.messages import Frame

from .format import TakeError
from .recorder import TakeRecorder
from .replay import ReplaySource, open_replay_source  # noqa: F401 - re-exported for the server

log = logging.getLogger(__name__)

DEFAULT_DIR = os.environ.get("FACERELAY_TAKES", "takes")
#: longest ``stop`` waits for the writer thread to drain (it is normally a few ms)
STOP_WAIT = 2.0


def _recorder_error(exc: Exception) -> Exception:
    try:
        from server.hub.recorder import RecorderError
    except ImportError:  # pragma: no cover - the hub is part of the server
        return exc
    return RecorderError(str(exc))


class HubRecorder:
    """The hub's ``Recorder`` protocol over a :class:`TakeRecorder` (errors as RecorderError)."""

    def __init__(self, recorder: TakeRecorder) -> None:
        self.takes = recorder

    @property
    def recording(self) -> bool:
        return self.takes.recording

    def start(self, name: str | None = None) -> str:
        try:
            return self.takes.start(name)
        except TakeError as exc:
            raise _recorder_error(exc) from None

    def stop(self) -> dict[str, Any]:
        """Ends the take; waits at most STOP_WAIT s for the writer (``complete`` False if it is still
        draining: it finishes in the background).  Call via ``asyncio.to_thread`` to never block the loop."""
        try:
            return self.takes.stop(timeout=STOP_WAIT)
        except TakeError as exc:
            raise _recorder_error(exc) from None

    def stats(self) -> dict[str, Any]:
        """The take being recorded: ``take``, ``frames`` (queued), ``written``, ``dropped``,
        ``backlog``, ``error`` ("" until a write fails), ...; empty when not recording."""
        return self.takes.stats()

    def write(self, frame_bytes: bytes, frame: Frame | None = None) -> None:
        self.takes.write(frame_bytes, frame)

    def write_state(self, state_bytes: bytes) -> None:
        self.takes.write_state(state_bytes)

    def write_video(self, image: Any, t: float) -> None:
        self.takes.write_video(image, t)

    def update_source(self, **kwargs: Any) -> None:
        self.takes.update_source(**kwargs)

    def close(self) -> None:
        self.takes.close()


def make_recorder(settings: Any, info: Any) -> HubRecorder:
    """Recorder factory for server.hub.recorder: ``(ServerSettings, StreamDescription) -> Recorder``."""
    directory = getattr(settings, "record", None) or DEFAULT_DIR
    rec = TakeRecorder(Path(directory), stream=int(getattr(info, "stream", 0)),
                       source=str(getattr(info, "source", "")), width=int(getattr(info, "width", 0)),
                       height=int(getattr(info, "height", 0)), fps=float(getattr(info, "fps", 0.0)),
                       mode=str(getattr(info, "mode", "markerless")),
                       record_video=bool(getattr(settings, "record_video", False)))
    return HubRecorder(rec)


def make_replay_source(arg: str, settings: Any) -> ReplaySource:
    """Source factory for ``--source replay:ARG`` (server.sources.registry signature)."""
    from .replay import resolve_take

    speed = float(getattr(settings, "speed", 1.0) or 1.0)
    try:
        if not arg.strip():  # it played the newest take of the current folder, unasked
            raise TakeError("replay: needs a take: --source replay:TAKE (a .frtake file, or a folder for its "
                            "newest take, e.g. replay:. or replay:takes)")
        return ReplaySource(resolve_take(arg), speed=speed, pace=bool(getattr(settings, "realtime", True)))
    except TakeError as exc:
        try:
            from server.sources.base import SourceError
        except ImportError:  # pragma: no cover
            raise
        raise SourceError(str(exc)) from None


_installed = False


def install() -> None:
    """Register the recorder factory and the ``replay`` source scheme (idempotent)."""
    global _installed
    if _installed:
        return
    from server.hub.recorder import register_recorder_factory
    from server.sources.registry import register_source_scheme

    register_recorder_factory(make_recorder)
    register_source_scheme("replay", make_replay_source)
    _installed = True
