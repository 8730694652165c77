"""Sequence numbers mod 2^32 (PROTOCOL.md section 6) and a tracker that keeps only newer frames."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Set

MOD = 1 << 32
HALF = 1 << 31
#: at most this many rejected-but-seen sequence numbers are remembered ahead of the highest one
MAX_EXCUSED = 1024


def seq_newer(a: int, b: int) -> bool:
    """True when ``a`` is newer than ``b``: ``(a - b) mod 2^32`` in ``1 .. 2^31 - 1``."""
    d = (a - b) % MOD
    return 0 < d < HALF


def seq_diff(a: int, b: int) -> int:
    """Signed distance from ``b`` to ``a`` in serial arithmetic (positive when ``a`` is newer)."""
    d = (a - b) % MOD
    return d - MOD if d >= HALF else d


@dataclass
class SeqTracker:
    """Keeps the highest ``seq`` seen; drops duplicates and older frames; counts gaps as lost.

    ``reset_after`` consecutive "old" frames far behind the highest one mean the server restarted
    without a new ``hello`` reaching us (its counter started again from 0): the tracker then
    follows the new numbering instead of dropping everything forever.

    A frame that arrived but was rejected (malformed, another protocol major, a channel out of range)
    is counted as a bad message by the receiver, which ``excuse``s its ``seq``: when the numbering
    passes it, it is not counted again as lost.
    """

    highest: int = -1
    accepted: int = 0
    duplicates: int = 0
    out_of_order: int = 0
    lost: int = 0
    resets: int = 0
    reset_after: int = 30
    _behind_run: int = 0
    _excused: Set[int] = field(default_factory=set, repr=False)
    #: the recent gaps' sequence numbers (counted as lost): one that arrives late after all is
    #: then counted as out of order instead, so an unused frame is counted once
    _missing: Set[int] = field(default_factory=set, repr=False)

    def excuse(self, seq: int) -> None:
        """A frame ``seq`` arrived but was rejected (and counted elsewhere): not a gap when passed."""
        if self.highest >= 0 and not seq_newer(seq, self.highest):
            return  # behind the numbering: no gap will be counted for it any more
        if len(self._excused) < MAX_EXCUSED:
            self._excused.add(seq)

    def accept(self, seq: int) -> bool:
        """True when a frame with ``seq`` should be used (it is newer than all before it)."""
        if self.highest < 0:
            self.highest = seq
            self.accepted += 1
            self._drop_passed_excuses()
            return True
        d = seq_diff(seq, self.highest)
        if d > 0:
            gap = d - 1
            if self._excused:
                gap -= sum(1 for s in self._excused if s != seq and 0 < seq_diff(s, self.highest) < d)
            self.lost += gap
            if 0 < d - 1 <= MAX_EXCUSED:
                if len(self._missing) > MAX_EXCUSED:
                    self._missing.clear()  # (bounded: only recent gaps can still arrive late)
                self._missing.update((self.highest + k) % MOD for k in range(1, d)
                                     if (self.highest + k) % MOD not in self._excused)
            self.highest = seq
            self.accepted += 1
            self._behind_run = 0
            self._drop_passed_excuses()
            return True
        if d == 0:
            self.duplicates += 1
        else:
            self.out_of_order += 1
            if seq in self._missing:  # it was counted as lost when the numbering passed it
                self._missing.discard(seq)
                self.lost -= 1
            self._behind_run += 1
            if self._behind_run >= self.reset_after and d < -1000:
                self.resets += 1
                self._behind_run = 0
                self._excused.clear()
                self.highest = seq
                self.accepted += 1
                return True
        return False

    def reset(self) -> None:
        """Forget the numbering (a new server session); counters are kept."""
        self.highest = -1
        self._behind_run = 0
        self._excused.clear()
        self._missing.clear()

    def _drop_passed_excuses(self) -> None:
        if self._excused:
            self._excused = {s for s in self._excused if seq_newer(s, self.highest)}


class Backoff:
    """Reconnection delays: ``initial``, then times ``factor`` up to ``maximum``; ``reset`` on success."""

    def __init__(self, initial: float = 0.25, factor: float = 2.0, maximum: float = 5.0) -> None:
        if initial <= 0 or factor < 1 or maximum < initial:
            raise ValueError("need 0 < initial <= maximum and factor >= 1")
        self.initial = initial
        self.factor = factor
        self.maximum = maximum
        self._next = initial
        self.attempts = 0

    def next_delay(self) -> float:
        d = self._next
        self._next = min(self.maximum, self._next * self.factor)
        self.attempts += 1
        return d

    def reset(self) -> None:
        self._next = self.initial
        self.attempts = 0
