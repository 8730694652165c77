"""A take file on a disk that fills up: what a full tmpfs does, without mounting one.

``room`` bytes are accepted (the last write short, as the kernel does), then every write fails with
ENOSPC.  ``patch_open_new_take(monkeypatch, room)`` makes the takes engine create its takes so.
"""

from __future__ import annotations

import errno
import io
import os
from pathlib import Path
from typing import Any

import pytest


class DiskWithRoom(io.RawIOBase):
    """An unbuffered file with ``room`` bytes left on its disk."""

    def __init__(self, path: Path, room: int) -> None:
        super().__init__()
        self._f = open(path, "xb", buffering=0)  # noqa: SIM115
        self.room = room
        self.refused = 0

    def writable(self) -> bool:
        return True

    def write(self, b: Any) -> int:
        data = bytes(b)
        if self.room <= 0:
            self.refused += 1
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = self._f.write(data[: self.room]) or 0
        self.room -= n
        return n

    def fileno(self) -> int:
        return self._f.fileno()

    def close(self) -> None:
        if not self.closed:
            self._f.close()
        super().close()


def patch_open_new_take(monkeypatch: pytest.MonkeyPatch, room: int) -> list[DiskWithRoom]:
    """New takes (``TakeWriter.create``) land on a disk with ``room`` bytes left; returns the files made."""
    import server.takes.writer as writer

    made: list[DiskWithRoom] = []

    def open_new_take(directory: Any, name: str | None = None) -> tuple[Path, io.BufferedWriter]:
        path = Path(directory) / f"{writer.safe_take_name(name)}.frtake"
        raw = DiskWithRoom(path, room)
        made.append(raw)
        return path, io.BufferedWriter(raw)

    monkeypatch.setattr(writer, "open_new_take", open_new_take)
    return made
