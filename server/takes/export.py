"""Exporting takes to CSV and JSON Lines (streams; no whole-take buffering)."""

from __future__ import annotations

import csv
import json
import sys
import time
from typing import Any, TextIO

from .convert import csv_columns, frame_to_csv_row, frame_to_track_dict
from .reader import TakeReader

FORMATS = ("csv", "jsonl")


class Progress:
    """A one-line progress bar on a text stream (stderr), redrawn at most 10 times a second."""

    def __init__(self, total: int, *, stream: TextIO | None = None, label: str = "export", width: int = 30) -> None:
        self.total = max(1, total)
        self.stream = stream if stream is not None else sys.stderr
        self.label = label
        self.width = width
        self._last = 0.0
        self.frames = 0

    def __call__(self, done: int) -> None:
        now = time.monotonic()
        if now - self._last < 0.1 and done < self.total:
            return
        self._last = now
        frac = min(1.0, done / self.total)
        filled = int(frac * self.width)
        bar = "#" * filled + "-" * (self.width - filled)
        self.stream.write(f"\r{self.label} [{bar}] {frac * 100:5.1f}% {self.frames} frames")
        self.stream.flush()

    def finish(self) -> None:
        self(self.total)
        self.stream.write("\n")
        self.stream.flush()


def export(reader: TakeReader, fmt: str, out: TextIO, *, progress: Progress | None = None) -> int:
    """Write every frame of the take to ``out`` as ``csv`` or ``jsonl``; returns the frame count.

    Raises TakeError when the take turns out corrupt partway (what was written stays written).
    """
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r}; use one of {FORMATS}")
    points, channels = reader.header.points, reader.header.channels
    n = 0
    writer: Any = None
    if fmt == "csv":
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(csv_columns(points, channels))
    for frame in reader.frames(progress=progress):
        if fmt == "csv":
            writer.writerow(frame_to_csv_row(n, frame, points, channels))
        else:
            out.write(json.dumps(frame_to_track_dict(n, frame, points, channels), separators=(",", ":")))
            out.write("\n")
        n += 1
        if progress is not None:
            progress.frames = n
    return n
