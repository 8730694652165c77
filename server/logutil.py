"""Rate-limited logging: routine events stay visible without flooding the log under churn.

A :class:`LogLimiter` writes, per *kind* of event, at most ``burst`` lines per ``interval``
seconds.  Events beyond that are counted, never dropped silently: when the window ends (at the
next event of that kind or at :meth:`LogLimiter.flush`, which the hub calls about once a second)
one summary line says how many more there were, e.g.
``subscribed: 57 more in the last 10 s (ws 57)``.  While a kind keeps overflowing, every window
gets only its summary line; after a window without overflow, events are logged one by one again.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable

#: at most this many distinct details are tallied per summary line (the rest add to "other")
MAX_DETAILS = 8


@dataclass
class _Window:
    start: float
    logged: int = 0
    suppressed: int = 0
    details: Counter[str] = field(default_factory=Counter)


class LogLimiter:
    """At most ``burst`` lines per ``interval`` seconds for each kind; a summary line for the rest.

    ``label`` names a kind in its summary line (default: the kind itself); ``clock`` is for tests.
    """

    def __init__(self, logger: logging.Logger, *, level: int = logging.INFO, interval: float = 10.0,
                 burst: int = 1, labels: dict[str, str] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.logger = logger
        self.level = level
        self.interval = interval
        self.burst = burst
        self.labels = dict(labels or {})
        self.clock = clock
        self._windows: dict[str, _Window] = {}

    def log(self, kind: str, msg: str, *args: object, detail: str | None = None,
            level: int | None = None) -> bool:
        """Count one event of ``kind``; log ``msg % args`` unless this window's lines are used up.

        ``detail`` (e.g. an error code) is tallied in the summary line of suppressed events.
        Returns whether the line was written.
        """
        now = self.clock()
        w = self._windows.get(kind)
        if w is None:
            w = self._windows[kind] = _Window(start=now)
        elif now - w.start >= self.interval:
            self._roll(kind, w, now)
        if w.logged < self.burst:
            w.logged += 1
            self.logger.log(self.level if level is None else level, msg, *args)
            return True
        w.suppressed += 1
        if detail is not None:
            if detail in w.details or len(w.details) < MAX_DETAILS:
                w.details[detail] += 1
            else:
                w.details["other"] += 1
        return False

    def flush(self, force: bool = False) -> None:
        """Write the summary of every window that has ended (all of them with ``force``)."""
        now = self.clock()
        for kind, w in list(self._windows.items()):
            if now - w.start >= self.interval or (force and w.suppressed):
                if w.suppressed:
                    self._roll(kind, w, now)
                else:
                    del self._windows[kind]  # an idle kind: forget it (the table stays small)

    def pending(self) -> int:
        """Events counted but not yet reported by a summary line."""
        return sum(w.suppressed for w in self._windows.values())

    def _roll(self, kind: str, w: _Window, now: float) -> None:
        overflowed = w.suppressed > 0
        if overflowed:
            self.logger.log(self.level, "%s", self.summary(kind, w, now))
        w.start, w.suppressed, w.details = now, 0, Counter()
        # still flooding: the next window starts with its lines used up (summaries only)
        w.logged = self.burst if overflowed else 0

    def summary(self, kind: str, w: _Window, now: float) -> str:
        label = self.labels.get(kind, kind)
        text = f"{label}: {w.suppressed} more in the last {max(0.0, now - w.start):.0f} s"
        if w.details:
            text += " (" + ", ".join(f"{k} {n}" for k, n in w.details.most_common()) + ")"
        return text
