"""Sequence numbers: serial-number arithmetic modulo 2^32 (PROTOCOL.md section 6), dedupe and gaps."""

from __future__ import annotations

from dataclasses import dataclass

SEQ_MOD = 1 << 32
_HALF = 1 << 31


def seq_diff(a: int, b: int) -> int:
    """Signed distance from ``b`` to ``a`` in serial-number arithmetic: > 0 when ``a`` is newer.

    The result is in ``-2^31 .. 2^31 - 1``; ``-2^31`` (exactly half the circle) counts as older.
    """
    d = (a - b) % SEQ_MOD
    return d - SEQ_MOD if d >= _HALF else d


def seq_newer(a: int, b: int) -> bool:
    """True when ``a`` is newer than ``b``: ``(a - b) mod 2^32`` in ``1 .. 2^31 - 1``."""
    return 0 < (a - b) % SEQ_MOD < _HALF


@dataclass
class SeqTracker:
    """Keeps the newest ``seq`` of one stream; drops duplicates and older frames, counts gaps.

    ``lost`` counts sequence numbers skipped over (frames never received before a newer one);
    ``duplicates`` and ``late`` count frames dropped because their seq equals or is older than
    the newest accepted one.
    """

    last: int | None = None
    accepted: int = 0
    duplicates: int = 0
    late: int = 0
    lost: int = 0

    def accept(self, seq: int) -> bool:
        """Whether a frame with ``seq`` is new (and becomes the newest); updates the counters."""
        if self.last is None:
            self.last = seq
            self.accepted += 1
            return True
        d = (seq - self.last) % SEQ_MOD
        if d == 0:
            self.duplicates += 1
            return False
        if d >= _HALF:
            self.late += 1
            return False
        self.lost += d - 1
        self.last = seq
        self.accepted += 1
        return True

    def reset(self) -> None:
        """Forget the newest seq (a new server session numbers frames from 0 again); counters stay."""
        self.last = None
