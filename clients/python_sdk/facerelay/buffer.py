"""The frame buffer between the network and the application (not thread-safe; the I/O layers lock)."""

from __future__ import annotations

from collections import deque
from typing import Generic, TypeVar

T = TypeVar("T")


class DropBuffer(Generic[T]):
    """A bounded FIFO that drops its oldest item when full and counts the drops.

    ``maxlen=1`` gives latest-frame semantics: a slow reader always gets the newest frame and
    memory stays bounded however far behind it falls.
    """

    def __init__(self, maxlen: int = 1) -> None:
        if not isinstance(maxlen, int) or maxlen < 1:
            raise ValueError(f"buffer size must be an int >= 1, got {maxlen!r}")
        self._items: deque[T] = deque()
        self.maxlen = maxlen
        self.dropped = 0

    def push(self, item: T) -> int:
        """Add an item; returns how many old items were dropped to make room (0 or 1)."""
        dropped = 0
        if len(self._items) >= self.maxlen:
            self._items.popleft()
            dropped = 1
            self.dropped += 1
        self._items.append(item)
        return dropped

    def pop(self) -> T | None:
        """The oldest buffered item, or None when empty."""
        return self._items.popleft() if self._items else None

    def clear(self) -> None:
        self._items.clear()

    def __len__(self) -> int:
        return len(self._items)
