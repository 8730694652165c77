"""Reconnection back-off policy."""

from __future__ import annotations

import random
from dataclasses import dataclass


@dataclass(frozen=True)
class Backoff:
    """Exponential back-off between reconnection attempts.

    Attempt ``n`` (0-based) waits ``min(maximum, initial * factor**n)`` seconds, randomised by
    ``± jitter`` (a fraction) so many clients do not reconnect in lock-step.  ``max_attempts``
    None retries forever; otherwise the client gives up (raising ``ConnectionLost``) after that
    many failed attempts in a row.
    """

    initial: float = 0.1
    factor: float = 2.0
    maximum: float = 5.0
    jitter: float = 0.1
    max_attempts: int | None = None

    def __post_init__(self) -> None:
        if self.initial < 0 or self.maximum < 0 or self.factor < 1 or not 0 <= self.jitter < 1:
            raise ValueError(f"invalid back-off {self!r}: need initial, maximum >= 0, factor >= 1, 0 <= jitter < 1")
        if self.max_attempts is not None and self.max_attempts < 1:
            raise ValueError("max_attempts must be None or >= 1")

    def delay(self, attempt: int, rng: random.Random | None = None) -> float:
        """Seconds to wait before attempt number ``attempt`` (0 = first retry)."""
        base = min(self.maximum, self.initial * self.factor ** min(attempt, 64))
        if self.jitter:
            r = (rng or random).uniform(-self.jitter, self.jitter)
            base *= 1.0 + r
        return max(0.0, base)

    def gives_up(self, failures: int) -> bool:
        """Whether to stop after ``failures`` consecutive failed attempts."""
        return self.max_attempts is not None and failures >= self.max_attempts
