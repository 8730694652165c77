"""The recorder interface the hub writes takes through (implemented by the takes engine).

The hub calls ``write`` for every frame it broadcasts (on the event loop: it must not block,
so an implementation queues to its own writer thread).  Until a factory is registered,
``record_start`` answers error ``failed`` saying recording is not available.

The takes engine registers itself with::

    from server.hub.recorder import register_recorder_factory
    register_recorder_factory(lambda settings, info: TakeRecorder(settings, info))

``info`` is a :class:`StreamDescription` of the stream being recorded.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Protocol

from protocol.messages import Frame

if TYPE_CHECKING:
    from server.config import ServerSettings


class RecorderError(RuntimeError):
    """A take could not be started or stopped; the message is shown to the client."""


@dataclass(frozen=True)
class StreamDescription:
    """What a take's header needs to know about the stream."""

    stream: int
    source: str
    width: int
    height: int
    fps: float
    mode: str
    points: tuple[str, ...]
    channels: tuple[str, ...]
    extra: dict[str, Any] = field(default_factory=dict)


class Recorder(Protocol):
    """Records the broadcast frame stream as takes.

    ``start`` and ``stop`` are called on a worker thread (they touch the disk), ``write`` on the
    event loop while recording: an implementation must publish a new take atomically.  Optional
    methods the hub uses when present: ``stats() -> dict`` (counters of the take being recorded,
    shown in ``get_status``), ``update_source(source=, width=, height=, fps=, mode=)`` and
    ``write_video(frame_bgr, t)`` (``server.takes.recorder.TakeRecorder`` has all three).
    """

    @property
    def recording(self) -> bool:
        """A take is being written."""

    def start(self, name: str | None = None) -> str:
        """Start a new take (``name`` optional); returns its path or id.  Raises RecorderError."""

    def stop(self) -> dict[str, Any]:
        """Finish the take; returns at least ``{"take": str, "frames": int}``.  Raises RecorderError."""

    def write(self, frame_bytes: bytes, frame: Frame) -> None:
        """Append one broadcast frame (its wire bytes and its model).  Must not block."""

    def close(self) -> None:
        """Stop any take and release resources (server shutdown)."""


RecorderFactory = Callable[["ServerSettings", StreamDescription], Recorder]

_factory: RecorderFactory | None = None


def register_recorder_factory(factory: RecorderFactory | None) -> None:
    """Install (or with None remove) the factory the server builds its recorder with."""
    global _factory
    _factory = factory


def recorder_factory() -> RecorderFactory | None:
    return _factory
