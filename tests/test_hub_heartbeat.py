"""Heartbeats: PROTOCOL.md 4.3 promises a ``state`` at least once per ``hello.heartbeat`` seconds.

The hub's periodic tick (50 ms, later on a busy loop) made them 3-50 ms late when it sent them
only once a full heartbeat had passed; a client that alarms after exactly one heartbeat saw
false alarms.  The hub's clock is replaced here, so no wall-clock timing is asserted."""

from __future__ import annotations

import asyncio
import time
from types import SimpleNamespace

import pytest

import server.hub.hub as hub_module
from server.hub.subscriber import Subscriber
from server.hub.testing import FakeTracker, running_server
from server.sources.fake import FakeSource


class Recording(Subscriber):
    transport = "ws"

    def __init__(self) -> None:
        super().__init__("heartbeat-test")
        self.states = 0

    def send(self, data: bytes) -> None:
        self.states += 1

    def offer_frame(self, data: bytes) -> None:
        pass


def test_heartbeats_come_before_the_interval_is_up(monkeypatch: pytest.MonkeyPatch) -> None:
    now = [1000.0]
    monkeypatch.setattr(hub_module, "time", SimpleNamespace(monotonic=lambda: now[0], perf_counter=time.perf_counter))

    async def main() -> None:
        async with running_server(source=FakeSource(fps=0.5), tracker=FakeTracker()) as server:
            hub = server.hub
            for _ in range(500):  # the first frame (and its state change) is behind us
                if hub.stats.frames:
                    break
                await asyncio.sleep(0.01)
            beat = hub.settings.heartbeat
            sub = Recording()
            hub.add(sub)  # the current state at once
            first = sub.states
            now[0] += 0.5 * beat
            hub.tick()
            assert sub.states == first  # not yet
            now[0] += 0.45 * beat  # 0.95 of a heartbeat since the last state: a tick late would miss it
            hub.tick()
            assert sub.states == first + 1
            hub.remove(sub)

    asyncio.run(main())
