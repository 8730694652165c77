"""The live server's ``--lookahead N``: every frame published N frames late, none lost.

In-process server (fake source, free ports) with the real tracking pipeline (the look-ahead
needs its post-processor); the fake source's grey frames have no face, which is enough for the
flow: order, delay, the flush when the source ends or is lost, the status.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

import pytest

from server.hub.testing import FakeTracker, running_server
from server.sources.fake import FakeSource

from _wire import V, pk, recv_until, subscribe_ws

pytestmark = pytest.mark.timeout(60)


async def _subscribe(server: Any) -> Any:
    return await subscribe_ws(server)


async def _status(ws: Any, rid: int) -> dict[str, Any]:
    await ws.send(pk({"v": V, "type": "control", "id": rid, "op": "get_status"}))
    return (await recv_until(ws, lambda m: m["type"] == "ack" and m.get("id") == rid, 10.0))["result"]


def test_every_frame_of_an_ending_source_is_published_in_order() -> None:
    async def main() -> None:
        src = FakeSource(n_frames=24, fps=15.0, live=False)
        async with running_server(source=src, lookahead=3) as server:
            ws = await _subscribe(server)
            assert (await _status(ws, 1))["lookahead"] == 3
            seqs, ts = [], []
            while True:
                m = await recv_until(ws, lambda m: m["type"] in ("frame", "state"), 20.0)
                if m["type"] == "frame":
                    seqs.append(m["seq"])
                    ts.append(m["t"])
                elif m["state"] == "source_ended" and server.engine.pending == 0 and \
                        server.hub.stats.frames == server.engine.frames:
                    break
            # drain what was sent before the end was seen
            try:
                while True:
                    m = await recv_until(ws, lambda m: m["type"] == "frame", 0.5)
                    seqs.append(m["seq"])
                    ts.append(m["t"])
            except asyncio.TimeoutError:
                pass
            tracked = server.engine.frames
            dropped = server.capture.dropped
            assert tracked + dropped == 24 and tracked >= 20            # paced: the capture keeps up
            assert server.hub.stats.frames == tracked                   # the 3 held back were flushed
            assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))    # consecutive
            assert seqs[-1] == tracked - 1
            assert ts == sorted(ts) and len(set(ts)) == len(ts)         # each frame once, in order
            await ws.close()
    asyncio.run(main())


def test_source_ended_comes_after_the_frames_the_look_ahead_held_back() -> None:
    """The end state is published once the held-back frames are out, not before them."""
    import threading

    class Gated(FakeSource):  # delivers nothing until the client is subscribed
        gate = threading.Event()

        def read(self) -> Any:
            self.gate.wait(10)
            return super().read()

    async def main() -> None:
        src = Gated(n_frames=20, fps=30.0, live=False)
        async with running_server(source=src, lookahead=3) as server:
            ws = await _subscribe(server)
            await asyncio.sleep(0.1)
            src.gate.set()
            seqs: list[int] = []
            while True:
                m = await recv_until(ws, lambda m: m["type"] == "frame" or
                                     (m["type"] == "state" and m["state"] == "source_ended"), 20.0)
                if m["type"] == "state":
                    ended = m
                    break
                seqs.append(m["seq"])
            late: list[int] = []
            try:
                while True:
                    late.append((await recv_until(ws, lambda m: m["type"] == "frame", 0.8))["seq"])
            except (asyncio.TimeoutError, AssertionError):
                pass
            assert late == []                                           # no frame after the end
            assert server.engine.pending == 0
            assert seqs == list(range(len(seqs))) and len(seqs) == server.engine.frames
            assert ended["seq"] == seqs[-1]                             # the end carries the last frame's seq
            await ws.close()
    asyncio.run(main())


def test_a_lost_camera_flushes_the_held_frames() -> None:
    async def main() -> None:
        src = FakeSource(fps=30.0, live=True)
        async with running_server(source=src, lookahead=4, camera_retry_max=0.2) as server:
            ws = await _subscribe(server)
            await recv_until(ws, lambda m: m["type"] == "frame" and m["seq"] >= 10, 20.0)
            src.vanish()
            await recv_until(ws, lambda m: m["type"] == "state" and m["state"] == "source_lost", 10.0)
            for _ in range(200):                                        # the flush follows the loss
                if server.engine.pending == 0 and server.hub.stats.frames == server.engine.frames:
                    break
                await asyncio.sleep(0.05)
            counts = (server.engine.pending, server.hub.stats.frames, server.engine.frames, server.hub.status())
            assert server.engine.pending == 0, counts
            assert server.hub.stats.frames == server.engine.frames, counts   # everything tracked is out
            await ws.close()
    asyncio.run(main())


def test_a_tracker_without_two_way_smoothing_runs_without_look_ahead(caplog) -> None:
    async def main() -> None:
        with caplog.at_level(logging.WARNING, logger="server.hub.engine"):
            async with running_server(source=FakeSource(fps=30.0), tracker=FakeTracker(), lookahead=3) as server:
                ws = await _subscribe(server)
                await recv_until(ws, lambda m: m["type"] == "frame" and m["seq"] >= 3, 10.0)
                assert (await _status(ws, 1))["lookahead"] == 0
                await ws.close()
        assert "look-ahead off" in caplog.text
    asyncio.run(main())


def test_lookahead_setting_is_validated() -> None:
    from server.config import load_settings

    assert load_settings({"lookahead": 30}).lookahead == 30
    with pytest.raises(Exception, match="lookahead"):
        load_settings({"lookahead": 31})


def test_a_take_holds_the_frames_captured_between_start_and_stop() -> None:
    # with a look-ahead the frames published after record_start were captured before it (they
    # are left out), and the frames captured up to record_stop are still held back (they are
    # published into the take before it closes)
    from protocol.codec import decode
    from server.hub.testing import FakeRecorder

    seen: dict[str, Any] = {}

    class Checking(FakeRecorder):
        def stop(self) -> dict[str, Any]:
            seen["pending"] = server.engine.pending
            seen["last_seq"] = server.hub.seq
            return super().stop()

    recorder = Checking()

    async def main() -> None:
        nonlocal server
        async with running_server(source=FakeSource(fps=30.0, live=True), recorder=recorder, lookahead=4) as srv:
            server = srv
            ws = await _subscribe(srv)
            await recv_until(ws, lambda m: m["type"] == "frame" and m["seq"] >= 8, 20.0)
            await ws.send(pk({"v": V, "type": "control", "id": 1, "op": "record_start", "args": {}}))
            await recv_until(ws, lambda m: m["type"] == "ack" and m["id"] == 1, 10.0)
            since = srv.hub._record_since_us
            await recv_until(ws, lambda m: m["type"] == "frame" and m["seq"] >= 30, 20.0)
            await ws.send(pk({"v": V, "type": "control", "id": 2, "op": "record_stop", "args": {}}))
            ack = await recv_until(ws, lambda m: m["type"] == "ack" and m["id"] == 2, 10.0)
            frames = [decode(b, max_size=1 << 20) for b in recorder.frames]
            assert ack["result"]["frames"] == len(frames) >= 10
            assert all(f.t_cap >= since for f in frames)                    # none from before the start
            seqs = [f.seq for f in frames]
            assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))         # consecutive
            assert seen["pending"] == 0 and seqs[-1] == seen["last_seq"]    # nothing held back at the stop
            await ws.close()

    server: Any = None
    asyncio.run(main())
