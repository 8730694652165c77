"""server.logutil.LogLimiter: at most N lines per window per kind, the rest summarised with a count.

Driven by a fake clock: no sleeping, no timing.
"""

from __future__ import annotations

import logging

import pytest

from server.logutil import LogLimiter


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def limiter(caplog: pytest.LogCaptureFixture) -> tuple[LogLimiter, Clock, pytest.LogCaptureFixture]:
    caplog.set_level(logging.DEBUG, logger="test.logutil")
    clock = Clock()
    lim = LogLimiter(logging.getLogger("test.logutil"), interval=10.0, burst=2, clock=clock,
                     labels={"conn": "connections"})
    return lim, clock, caplog


def test_burst_then_counted_then_one_summary(limiter: tuple[LogLimiter, Clock, pytest.LogCaptureFixture]) -> None:
    lim, clock, caplog = limiter
    written = [lim.log("conn", "connection %d", i, detail="ws" if i % 2 else "udp") for i in range(7)]
    assert written == [True, True, False, False, False, False, False]
    assert caplog.messages == ["connection 0", "connection 1"]
    assert lim.pending() == 5
    lim.flush()  # the window has not ended: nothing yet
    assert len(caplog.messages) == 2
    clock.t += 10.0
    lim.flush()
    assert caplog.messages[2] == "connections: 5 more in the last 10 s (udp 3, ws 2)"
    assert lim.pending() == 0


def test_a_continuing_flood_gets_only_summaries_then_lines_again(
        limiter: tuple[LogLimiter, Clock, pytest.LogCaptureFixture]) -> None:
    lim, clock, caplog = limiter
    for i in range(5):
        lim.log("conn", "connection %d", i)
    clock.t += 10.0
    for i in range(5, 9):  # still flooding: the summary of the first window, these counted
        lim.log("conn", "connection %d", i)
    assert caplog.messages == ["connection 0", "connection 1", "connections: 3 more in the last 10 s"]
    clock.t += 10.0
    lim.flush()
    assert caplog.messages[-1] == "connections: 4 more in the last 10 s"
    clock.t += 10.0
    lim.flush()  # a quiet window: the kind is forgotten, the next event is a line of its own
    lim.log("conn", "connection %d", 9)
    assert caplog.messages[-1] == "connection 9" and len(caplog.messages) == 5


def test_kinds_are_independent_and_force_flush_reports_everything(
        limiter: tuple[LogLimiter, Clock, pytest.LogCaptureFixture]) -> None:
    lim, clock, caplog = limiter
    for i in range(3):
        lim.log("conn", "c %d", i)
        lim.log("other", "o %d", i)
    assert caplog.messages == ["c 0", "o 0", "c 1", "o 1"]
    lim.flush(force=True)
    assert sorted(caplog.messages[4:]) == ["connections: 1 more in the last 0 s", "other: 1 more in the last 0 s"]
    assert lim.pending() == 0


def test_zero_burst_counts_everything_and_details_are_bounded(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="test.logutil")
    clock = Clock()
    lim = LogLimiter(logging.getLogger("test.logutil"), interval=10.0, burst=0, clock=clock)
    for i in range(20):
        assert not lim.log("e", "never written", detail=f"code{i}")
    assert caplog.messages == []
    lim.flush(force=True)
    (line,) = caplog.messages
    assert line.startswith("e: 20 more in the last 0 s (") and "other 12" in line
