"""A requested mode switch is not undone by frames tracked before it (twenty-fifth session).

Before: ``set_markers`` (or ``set_mode``) set the hub's mode, and the next published frame, tracked
before the switch and still on its way, set it back; ``get_status`` and the hello then said the
old mode until the first frame of the new one (a loaded CI machine caught it in
``test_server_udp``)."""

from __future__ import annotations

import asyncio

import numpy as np

from protocol.messages import Control
from server.capture import Captured
from server.config import load_settings
from server.hub.engine import TrackingEngine
from server.hub.hub import MODE_SETTLE_FRAMES, Hub, Peer
from server.hub.testing import FakeTracker
from server.tracking.result import TrackResult

IMAGE = np.zeros((48, 64, 3), np.uint8)


def _frame(hub: Hub, i: int, mode: str) -> None:
    result = TrackResult(t=i / 30.0, width=64, height=48, face=(10.0, 10.0, 30.0, 30.0), state="tracking", mode=mode)
    assert hub.publish(result, Captured(IMAGE, i / 30.0, 0, i)) is not None


def _with_hub(body) -> None:
    """Run ``body(hub)`` against a hub on a fake tracker, the hub at markerless, one frame in."""
    async def main() -> None:
        engine = TrackingEngine(lambda: FakeTracker())
        await engine.start()
        try:
            hub = Hub(load_settings({"source": "synthetic", "ws_port": 0, "udp_port": 0}), engine)
            _frame(hub, 0, "markerless")
            assert hub.mode == "markerless"
            out = await hub.control(Control(id=1, op="set_mode", args={"mode": "markers"}), Peer("ws", "k"))
            assert out.type == "ack" and hub.mode == "markers"
            body(hub)
        finally:
            engine.shutdown()

    asyncio.run(main())


def test_frames_tracked_before_a_switch_do_not_undo_it() -> None:
    def body(hub: Hub) -> None:
        for i in range(1, 4):  # in flight: tracked before the switch
            _frame(hub, i, "markerless")
            assert hub.mode == "markers" and hub.status()["mode"] == "markers"
        _frame(hub, 4, "markers")  # the first frame of the new mode ends the wait
        for i in range(5, 5 + MODE_SETTLE_FRAMES):
            _frame(hub, i, "markerless")  # the tracker really switched back (e.g. itself)
        assert hub.mode == "markerless"

    _with_hub(body)


def test_a_switch_that_did_not_happen_is_followed_after_the_settle_frames() -> None:
    def body(hub: Hub) -> None:
        for i in range(1, 1 + MODE_SETTLE_FRAMES):
            _frame(hub, i, "markerless")
            assert hub.mode == "markers"
        _frame(hub, 1 + MODE_SETTLE_FRAMES, "markerless")
        assert hub.mode == "markerless"  # the frames win in the end

    _with_hub(body)
