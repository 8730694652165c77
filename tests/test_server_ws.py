"""The WebSocket transport against an in-process server (fake source + fake tracker, free ports)."""

from __future__ import annotations

import asyncio
import logging
import socket
import time
import urllib.request
from typing import Any

import cv2
import numpy as np
import pytest
import websockets
from websockets.exceptions import ConnectionClosed, InvalidStatus

from protocol.codec import decode
from protocol.names import CHANNEL_NAMES, POINT_NAMES
from server.hub.testing import FakeRecorder, FakeTracker, running_server
from server.sources.fake import FakeSource

from _wire import V, pk, recv_until, up

pytestmark = pytest.mark.timeout(60)


def url(server: Any) -> str:
    return f"ws://127.0.0.1:{server.ws_port}/"


async def subscribed(server: Any, **sub: Any) -> tuple[Any, dict[str, Any]]:
    ws = await websockets.connect(url(server), max_size=2 << 20, close_timeout=0.5)
    hello = up(await ws.recv())
    await ws.send(pk({"v": V, "type": "subscribe", "client": "test", **sub}))
    return ws, hello


def run(coro: Any) -> Any:
    return asyncio.run(coro)


def test_hello_subscribe_frames_state() -> None:
    async def main() -> None:
        async with running_server(source=FakeSource(fps=60), tracker=FakeTracker()) as server:
            ws, hello = await subscribed(server)
            # hello is a valid protocol message that names the arrays
            assert decode(pk(hello)).type == "hello"
            assert hello["points"] == list(POINT_NAMES) and hello["channels"] == list(CHANNEL_NAMES)
            assert hello["streams"][0]["width"] == 160 and hello["control_token_required"] is False
            state = await recv_until(ws, lambda m: m["type"] == "state")
            assert state["dropped"] == 0
            frames = []
            while len(frames) < 10:
                m = up(await asyncio.wait_for(ws.recv(), 5))
                if m["type"] == "frame":
                    decode(pk(m))  # every frame validates
                    frames.append(m)
            seqs = [f["seq"] for f in frames]
            assert seqs == list(range(seqs[0], seqs[0] + 10))
            f = frames[-1]
            assert f["state"] == "tracking" and f["size"] == [160, 120]
            assert len(f["points"]) == len(POINT_NAMES) and len(f["channels"]) == len(CHANNEL_NAMES)
            # mouth_open is the fake tracker's grey level = frame index / 255
            assert f["channels"][CHANNEL_NAMES.index("mouth_open")] == pytest.approx(
                (f["t"] * 60) % 256 / 255.0, abs=1e-3)
            assert f["t_send"] >= f["t_cap"]
            await ws.close()
    run(main())


def test_heartbeat_without_frames() -> None:
    """A source that ended: no frames, yet state arrives every heartbeat."""
    async def main() -> None:
        src = FakeSource(n_frames=3, live=False)
        async with running_server(source=src, tracker=FakeTracker(), heartbeat=0.2) as server:
            ws, _ = await subscribed(server)
            await recv_until(ws, lambda m: m["type"] == "state" and m["state"] == "source_ended")
            stamps = []
            while len(stamps) < 4:
                m = await recv_until(ws, lambda m: True)
                if m["type"] == "frame":  # captured before the end, tracked after it
                    assert m["seq"] < 3
                    continue
                assert m["type"] == "state"
                assert m["state"] == "source_ended" and "ended" in m["text"]
                stamps.append(m["t_send"])
            await ws.close()
    run(main())


def test_bad_messages_answered_and_connection_kept() -> None:
    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker()) as server:
            ws, _ = await subscribed(server)
            cases = [
                (b"\xc1", "malformed"),                                   # never-used msgpack byte
                (pk({"v": V, "type": "subscribe"})[:-3], "malformed"),   # truncated
                (pk([1, 2, 3]), "malformed"),                             # not a map
                (pk({"v": V, "type": "subscribe"}) + b"\x00", "malformed"),  # trailing bytes
                (pk({"v": V, "type": "dance"}), "unknown_type"),
                (pk({"type": "subscribe"}), "bad_message"),               # no version
                (pk({"v": V, "type": "control", "op": "get_status"}), "bad_message"),  # no id
                (pk({"v": V, "type": "frame", "seq": 1, "t_cap": 1, "t_send": 1, "size": [1, 1]}), "bad_message"),
            ]
            for data, code in cases:
                await ws.send(data)
                err = await recv_until(ws, lambda m: m["type"] == "error")
                assert err["code"] == code and err["fatal"] is False, (data, err)
            await ws.send("hello?")  # a text frame
            err = await recv_until(ws, lambda m: m["type"] == "error")
            assert err["code"] == "malformed" and "binary" in err["message"]
            # still served
            await recv_until(ws, lambda m: m["type"] == "frame")
            await ws.close()
    run(main())


def test_oversized_message_too_large_then_closed() -> None:
    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker()) as server:
            ws, _ = await subscribed(server)
            other, _ = await subscribed(server)
            await ws.send(pk({"v": V, "type": "subscribe", "client": "x" * 20000}))
            err = await recv_until(ws, lambda m: m["type"] == "error")
            assert err["code"] == "too_large" and err["fatal"] is True
            with pytest.raises(ConnectionClosed):
                for _ in range(200):
                    await asyncio.wait_for(ws.recv(), 5)
            assert ws.close_code == 1009
            # a huge one is refused by the library's limit (close 1009) without a reply
            ws2, _ = await subscribed(server)
            await ws2.send(b"\x00" * (200 * 1024))
            with pytest.raises(ConnectionClosed):
                for _ in range(200):
                    await asyncio.wait_for(ws2.recv(), 5)
            assert ws2.close_code == 1009
            await recv_until(other, lambda m: m["type"] == "frame")  # others unaffected
            await other.close()
    run(main())


def test_wrong_major_version_mismatch_then_close() -> None:
    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker()) as server:
            ws = await websockets.connect(url(server))
            await ws.recv()
            await ws.send(pk({"v": [2, 0], "type": "subscribe", "client": "future"}))
            err = await recv_until(ws, lambda m: m["type"] == "error")
            assert err["code"] == "version_mismatch" and err["fatal"] is True
            with pytest.raises(ConnectionClosed):
                await asyncio.wait_for(ws.recv(), 5)
            assert ws.close_code == 1002
            # a newer MINOR is accepted
            ws, _ = await subscribed(server, v=[1, 7], future_key=True)
            await recv_until(ws, lambda m: m["type"] == "frame")
            await ws.close()
    run(main())


def test_control_ops_and_errors() -> None:
    async def main() -> None:
        tracker = FakeTracker()
        recorder = FakeRecorder()
        async with running_server(source=FakeSource(), tracker=tracker, recorder=recorder) as server:
            ws, _ = await subscribed(server)

            async def ctl(i: int, op: str, **args: Any) -> dict[str, Any]:
                await ws.send(pk({"v": V, "type": "control", "id": i, "op": op, "args": args}))
                return await recv_until(ws, lambda m: m["type"] in ("ack", "error") and m.get("id") == i)

            a = await ctl(1, "set_option", name="smoothing", value="buffer")
            assert a["type"] == "ack" and a["result"] == {"name": "smoothing", "value": "buffer"}
            e = await ctl(2, "set_option", name="smoothing", value="wobbly")
            assert e["type"] == "error" and e["code"] == "bad_request" and "smoothing" in e["message"]
            a = await ctl(3, "calibrate_neutral", frames=20)
            assert a["result"] == {"frames": 20} and ("calibrate_neutral", (20,)) in tracker.calls
            st = await ctl(30, "get_status")                  # the calibration's progress is in the status
            assert st["result"]["calibration"] == {"state": "calibrating", "frames": 0, "of": 20}
            a = await ctl(4, "set_mode", mode="markers")
            assert a["result"] == {"mode": "markers"}
            f = await recv_until(ws, lambda m: m["type"] == "frame" and m["mode"] == "markers")
            assert f["mode"] == "markers"
            e = await ctl(5, "set_mode", mode="telepathy")
            assert e["code"] == "bad_request"
            a = await ctl(6, "set_markers", colors=[{"name": "blue", "lo": [100, 120, 60], "hi": [130, 255, 255]}])
            assert a["result"] == {"colors": 1}
            e = await ctl(7, "set_markers", colors=[{"name": "x", "lo": [200, 0, 0], "hi": [10, 255, 255]}])
            assert e["code"] == "bad_request"
            a = await ctl(8, "get_status")
            assert a["result"]["clients"]["ws"] == 1 and a["result"]["state"] == "tracking"
            a = await ctl(9, "record_start", name="take_a")
            assert a["result"] == {"take": "take_a"}
            st = await recv_until(ws, lambda m: m["type"] == "state" and m["recording"])
            assert st["recording"] is True
            await recv_until(ws, lambda m: m["type"] == "frame")
            a = await ctl(10, "record_stop")
            assert a["result"]["take"] == "take1" and a["result"]["frames"] >= 1
            e = await ctl(11, "record_stop")
            assert e["code"] == "failed" and "not recording" in e["message"]
            e = await ctl(12, "teleport")
            assert e["code"] == "unknown_op"
            e = await ctl(13, "calibrate_neutral", frames=-1)
            assert e["code"] == "bad_request"
            await ws.close()
    run(main())


def test_record_without_takes_engine_fails_clearly() -> None:
    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker()) as server:
            server.hub.recorder = None  # as in a build without the takes engine
            ws, _ = await subscribed(server)
            await ws.send(pk({"v": V, "type": "control", "id": 1, "op": "record_start", "args": {}}))
            e = await recv_until(ws, lambda m: m["type"] == "error")
            assert e["code"] == "failed" and "not available" in e["message"] and e["id"] == 1
            await ws.close()
    run(main())


def test_token_required_for_control_and_optionally_read() -> None:
    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker(), token="s3cret") as server:
            ws, hello = await subscribed(server)  # anonymous read allowed by default
            assert hello["control_token_required"] is True
            await recv_until(ws, lambda m: m["type"] == "frame")
            await ws.send(pk({"v": V, "type": "control", "id": 1, "op": "calibrate_neutral", "args": {}}))
            e = await recv_until(ws, lambda m: m["type"] == "error")
            assert e["code"] == "unauthorized" and e["id"] == 1
            # read-only ops need the token only when reading does (the status; the caller's own images)
            await ws.send(pk({"v": V, "type": "control", "id": 11, "op": "get_status", "args": {}}))
            assert (await recv_until(ws, lambda m: m["type"] in ("ack", "error")))["type"] == "ack"
            await ws.send(pk({"v": V, "type": "control", "id": 12, "op": "preview", "args": {"on": False}}))
            answer = await recv_until(ws, lambda m: m["type"] in ("ack", "error") and m.get("id") == 12)
            assert answer["type"] == "ack" or answer["code"] != "unauthorized", answer
            await ws.send(pk({"v": V, "type": "control", "id": 2, "op": "get_status", "args": {}, "token": "nope"}))
            e = await recv_until(ws, lambda m: m["type"] == "error")
            assert e["code"] == "unauthorized"
            await ws.send(pk({"v": V, "type": "control", "id": 3, "op": "get_status", "args": {}, "token": "s3cret"}))
            a = await recv_until(ws, lambda m: m["type"] == "ack")
            assert a["id"] == 3
            await ws.close()
        async with running_server(source=FakeSource(), tracker=FakeTracker(), token="s3cret",
                                  allow_anonymous_read=False) as server:
            ws, _ = await subscribed(server)
            e = await recv_until(ws, lambda m: m["type"] == "error")
            assert e["code"] == "unauthorized" and e["fatal"] is True
            with pytest.raises(ConnectionClosed):
                await asyncio.wait_for(ws.recv(), 5)
            ws, _ = await subscribed(server, token="s3cret")
            await recv_until(ws, lambda m: m["type"] == "frame")
            await ws.close()
    run(main())


def test_client_that_never_reads_is_dropped_others_keep_up() -> None:
    async def main() -> None:
        # big frames (many markers would be more realistic; a big source makes the same point)
        async with running_server(source=FakeSource(fps=100), tracker=FakeTracker(), ws_max_behind=0.5,
                                  ws_sndbuf=4096) as server:
            # a raw TCP client that handshakes, subscribes, then never reads
            sock = socket.create_connection(("127.0.0.1", server.ws_port))
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            key = "dGhlIHNhbXBsZSBub25jZQ=="
            sock.sendall((f"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                          f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
            payload = pk({"v": V, "type": "subscribe", "client": "stalled"})
            mask = b"\x01\x02\x03\x04"
            masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
            sock.sendall(bytes([0x82, 0x80 | len(payload)]) + mask + masked)
            good, _ = await subscribed(server)
            t0 = time.monotonic()
            got = 0
            max_buffered = 0
            while time.monotonic() - t0 < 6.0:
                m = up(await asyncio.wait_for(good.recv(), 5))
                if m["type"] == "frame":
                    got += 1
                stalled = [c for c in server.ws.clients if c.client == "stalled"]
                for c in stalled:
                    if c.ws.transport is not None:
                        max_buffered = max(max_buffered, c.ws.transport.get_write_buffer_size())
                if got > 50 and not stalled:
                    break
            # memory stays bounded while it is stalled: the write buffer never grows past the
            # high-water mark plus one frame and a state message
            from server.transports.websocket import FRAME_HIGH_WATER
            assert max_buffered <= FRAME_HIGH_WATER + 4096
            assert not [c for c in server.ws.clients if c.client == "stalled"], "stalled client not dropped"
            assert got > 50
            st = server.hub.status()
            assert st["dropped"]["ws"] > 0  # the stalled one skipped frames before it was dropped
            sock.close()
            await good.close()
    run(main())


def test_client_disconnecting_mid_message() -> None:
    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker()) as server:
            good, _ = await subscribed(server)
            for _ in range(3):
                r, w = await asyncio.open_connection("127.0.0.1", server.ws_port)
                w.write(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                        b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")
                assert b"101" in await asyncio.wait_for(r.readline(), 5)
                # a binary frame announcing 100 bytes, of which only 5 are sent
                w.write(bytes([0x82, 0x80 | 100]) + b"\x00\x00\x00\x00" + b"\x85\xa1v\x92\x01")
                await w.drain()
                w.close()
                # and one that drops in the middle of the handshake
                r, w = await asyncio.open_connection("127.0.0.1", server.ws_port)
                w.write(b"GET / HTTP/1.1\r\nHost: x\r\nUpg")
                await w.drain()
                w.close()
            await asyncio.sleep(0.3)
            await recv_until(good, lambda m: m["type"] == "frame")
            # the broken connections are gone
            assert [c.client for c in server.ws.clients] == ["test"]
            await good.close()
    run(main())


def test_tracker_exception_is_state_error_not_fatal() -> None:
    async def main() -> None:
        tracker = FakeTracker(fail_on={5, 6, 7})
        async with running_server(source=FakeSource(fps=60), tracker=tracker) as server:
            ws, _ = await subscribed(server)
            err = await recv_until(ws, lambda m: m["type"] == "state" and m["state"] == "error")
            assert "fake tracker failure" in err["text"]
            await recv_until(ws, lambda m: m["type"] == "state" and m["state"] == "tracking")
            f = await recv_until(ws, lambda m: m["type"] == "frame")
            assert f["state"] == "tracking"
            await ws.close()
    run(main())


def test_preview_images_only_for_watchers() -> None:
    async def main() -> None:
        async with running_server(source=FakeSource(320, 240, fps=30), tracker=FakeTracker()) as server:
            plain, _ = await subscribed(server)
            watcher, _ = await subscribed(server, preview=True)
            p = await recv_until(watcher, lambda m: m["type"] == "preview")
            img = cv2.imdecode(np.frombuffer(p["jpeg"], np.uint8), cv2.IMREAD_COLOR)
            assert img is not None and img.shape[1] == p["width"] == 320 and img.shape[0] == p["height"]
            # change rate/size through the control op
            await watcher.send(pk({"v": V, "type": "control", "id": 1, "op": "preview",
                                   "args": {"on": True, "fps": 5, "width": 160}}))
            a = await recv_until(watcher, lambda m: m["type"] == "ack")
            assert a["result"] == {"on": True, "fps": 5.0, "width": 160}
            p = await recv_until(watcher, lambda m: m["type"] == "preview" and m["width"] == 160)
            assert p["height"] == 120
            # the plain subscriber never gets previews
            for _ in range(30):
                m = up(await asyncio.wait_for(plain.recv(), 5))
                assert m["type"] != "preview"
            await plain.close()
            await watcher.close()
    run(main())


def test_http_static_and_traversal() -> None:
    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker()) as server:
            base = f"http://127.0.0.1:{server.ws_port}"

            def get(path: str) -> tuple[int, bytes, str]:
                try:
                    with urllib.request.urlopen(base + path, timeout=5) as r:
                        return r.status, r.read(), r.headers.get("Content-Type", "")
                except urllib.error.HTTPError as e:
                    return e.code, b"", ""

            loop = asyncio.get_running_loop()
            status, body, ctype = await loop.run_in_executor(None, get, "/")
            assert status == 200 and b"<html" in body.lower() and ctype.startswith("text/html")
            status, body, ctype = await loop.run_in_executor(None, get, "/status.json")
            assert status == 200 and b'"clients"' in body
            for bad in ("/../pyproject.toml", "/%2e%2e/pyproject.toml", "/..%2fpyproject.toml",
                        "//etc/passwd", "/.hidden", "/nope.html"):
                status, _, _ = await loop.run_in_executor(None, get, bad)
                assert status == 404, bad
            # raw request with a literal ../ that urllib would normalise
            r, w = await asyncio.open_connection("127.0.0.1", server.ws_port)
            w.write(b"GET /../../etc/passwd HTTP/1.1\r\nHost: x\r\n\r\n")
            line = await asyncio.wait_for(r.readline(), 5)
            assert b"404" in line
            w.close()
    run(main())


def test_subscriber_to_other_streams_gets_state_but_no_frames() -> None:
    async def main() -> None:
        async with running_server(source=FakeSource(fps=60), tracker=FakeTracker(), heartbeat=0.2) as server:
            ws, _ = await subscribed(server, streams=[3])
            msgs = []
            deadline = time.monotonic() + 0.8
            while time.monotonic() < deadline:
                try:
                    msgs.append(up(await asyncio.wait_for(ws.recv(), 0.5)))
                except asyncio.TimeoutError:
                    break
            assert {m["type"] for m in msgs} == {"state", "error"}  # heartbeats, and one word why no frames
            errors = [m for m in msgs if m["type"] == "error"]
            assert len(errors) == 1 and "no stream 3" in errors[0]["message"] and not errors[0].get("fatal")
            await ws.close()
    run(main())


def test_set_option_with_the_real_tracker() -> None:
    async def main() -> None:
        async with running_server(source="synthetic", width=320, height=240) as server:  # settings tracker "auto"
            ws, _ = await subscribed(server)

            async def ctl(i: int, op: str, **args: Any) -> dict[str, Any]:
                await ws.send(pk({"v": V, "type": "control", "id": i, "op": op, "args": args}))
                return await recv_until(ws, lambda m: m["type"] in ("ack", "error") and m.get("id") == i, 20.0)

            a = await ctl(1, "set_option", name="min_cutoff", value=1.25)
            assert a["type"] == "ack" and a["result"] == {"name": "min_cutoff", "value": 1.25}
            e = await ctl(2, "set_option", name="no_such_option", value=1)
            assert e["type"] == "error" and e["code"] == "bad_request" and "unknown processing option" in e["message"]
            e = await ctl(3, "set_option", name="min_cutof", value=1)     # a typo: the nearest names, whole
            assert "did you mean min_cutoff" in e["message"] and len(e["message"]) < 512
            # values of another type are refused, not coerced (True was a cut-off of 1.0, "2" was 2.0)
            for i, (op, args) in enumerate([("set_option", {"name": "min_cutoff", "value": True}),
                                            ("set_option", {"name": "min_cutoff", "value": "2"}),
                                            ("calibrate_neutral", {"frames": True}),
                                            ("set_mode", {"mode": 1})], start=4):
                e = await ctl(i, op, **args)
                assert e["type"] == "error" and e["code"] == "bad_request", (op, args, e)
            a = await ctl(9, "set_option", name="min_cutoff", value=2)     # an int for a float is fine
            assert a["type"] == "ack" and a["result"]["value"] == 2
            await ws.close()
    run(main())


# ---- reporting: every drop / refusal / client error is in the status and the log, without floods ----

def freeze_logs(server: Any, t: float = 1000.0) -> None:
    """Every log limiter of the server on one frozen clock: one window, so what is logged one by one
    and what is summarised does not depend on timing (the summaries come at disconnect / shutdown)."""
    for part in (server.hub, server.ws, server.udp):
        part.log_clock = lambda: t


async def control(ws: Any, i: int, op: str, **args: Any) -> dict[str, Any]:
    await ws.send(pk({"v": V, "type": "control", "id": i, "op": op, "args": args}))
    return await recv_until(ws, lambda m: m["type"] in ("ack", "error") and m.get("id") == i)


async def status_json(server: Any) -> dict[str, Any]:
    import json

    def get() -> dict[str, Any]:
        with urllib.request.urlopen(f"http://127.0.0.1:{server.ws_port}/status.json", timeout=5) as r:
            return json.loads(r.read())
    return await asyncio.get_running_loop().run_in_executor(None, get)


def logged(caplog: Any, text: str) -> list[str]:
    return [m for m in caplog.messages if text in m]


def starting(caplog: Any, text: str) -> list[str]:
    return [m for m in caplog.messages if m.startswith(text)]


def test_refused_connections_are_in_the_status_and_logged_once_with_a_count(caplog: Any) -> None:
    """Before: the 503 beyond --ws-max-clients was counted (``rejected``) but in no status and no log."""
    caplog.set_level(logging.DEBUG, logger="server")

    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker(), ws_max_clients=1) as server:
            freeze_logs(server)
            ws, _ = await subscribed(server)
            assert " | refused" not in server.status_line()  # nothing refused yet: not mentioned
            for _ in range(3):
                with pytest.raises(InvalidStatus) as refused:
                    await websockets.connect(url(server), open_timeout=5)
                assert refused.value.response.status_code == 503
            ack = await control(ws, 1, "get_status")
            for st in (ack["result"], await status_json(server), server.hub.status()):
                assert st["refused"]["ws_max_clients"] == 3
                assert st["dropped"]["capture"] >= 0 and "ws" in st["dropped"]  # the old fields stay
            assert "refused ws_max_clients 3" in server.status_line()
            await ws.close()
    run(main())
    lines = logged(caplog, "refused a WebSocket connection")
    assert len(lines) == 1 and "--ws-max-clients" in lines[0]
    assert logged(caplog, "WebSocket connections refused (503, --ws-max-clients): 2 more")


def test_client_protocol_errors_logged_first_then_counted(caplog: Any) -> None:
    """Before: invalid messages left no log trace until the 100-in-a-row disconnect."""
    caplog.set_level(logging.DEBUG, logger="server")

    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker()) as server:
            freeze_logs(server)
            ws, _ = await subscribed(server, client="sloppy")
            for data in ["text", b"\xc1", b"\xc1", pk({"v": V, "type": "dance"}), "more text"]:
                await ws.send(data)
                await recv_until(ws, lambda m: m["type"] == "error")
            assert len(logged(caplog, "sent an invalid message")) == 1  # the first one, at once
            other, _ = await subscribed(server, client="other")
            await other.send(b"\xc1")
            await recv_until(other, lambda m: m["type"] == "error")
            st = server.hub.status()
            assert st["client_errors"]["ws"] == {"malformed": 5, "unknown_type": 1}
            assert (await status_json(server))["client_errors"]["ws"] == {"malformed": 5, "unknown_type": 1}
            assert "client errors ws (malformed 5, unknown_type 1)" in server.status_line()
            await ws.close()
            await other.close()
    run(main())
    first = logged(caplog, "sent an invalid message")
    assert len(first) == 2 and "(sloppy)" in first[0] and "malformed" in first[0] and "(other)" in first[1]
    (later,) = logged(caplog, "invalid messages: ")  # the rest of the first client's, at its disconnect
    assert "(sloppy)" in later and "4 more" in later and "malformed 3" in later and "unknown_type 1" in later


def test_read_only_control_at_debug_state_changes_at_info_errors_counted(caplog: Any) -> None:
    """Before: every get_status (the preview page polls every 2 s) was an INFO line."""
    caplog.set_level(logging.DEBUG, logger="server")

    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker()) as server:
            freeze_logs(server)
            ws, _ = await subscribed(server)
            for i in range(3):
                assert (await control(ws, i, "get_status"))["type"] == "ack"
            assert (await control(ws, 10, "calibrate_neutral", frames=3))["type"] == "ack"
            assert (await control(ws, 11, "teleport"))["code"] == "unknown_op"  # refused by the decoder
            assert (await control(ws, 12, "set_mode", mode="telepathy"))["code"] == "bad_request"
            assert (await control(ws, 13, "record_stop"))["code"] == "failed"
            st = (await control(ws, 14, "get_status"))["result"]
            assert st["client_errors"]["control"] == {"bad_request": 1, "failed": 1}
            assert st["client_errors"]["ws"] == {"unknown_op": 1}
            await ws.close()
    run(main())
    records = [r for r in caplog.records if r.getMessage().startswith("control ")]
    status = [r for r in records if r.getMessage().startswith("control get_status")]
    assert len(status) == 4 and {r.levelno for r in status} == {logging.DEBUG}
    (calibrate,) = [r for r in records if r.getMessage().startswith("control calibrate_neutral")]
    assert calibrate.levelno == logging.INFO
    errors = [r.getMessage() for r in records if "-> error" in r.getMessage()]
    assert len(errors) == 2 and "set_mode" in errors[0] and "bad_request" in errors[0] and "failed" in errors[1]
    assert len(logged(caplog, "sent an invalid message: unknown_op")) == 1


def test_connection_churn_is_summarised(caplog: Any) -> None:
    """Before: every subscribe and unsubscribe was an INFO line (a 10-connection flood wrote 40,000)."""
    caplog.set_level(logging.INFO, logger="server")

    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker()) as server:
            freeze_logs(server)
            for _ in range(25):
                ws, _ = await subscribed(server)
                await recv_until(ws, lambda m: m["type"] == "state")
                await ws.close()
            await asyncio.wait_for(_until(lambda: server.hub.count("ws") == 0), 10)
    run(main())
    assert len(starting(caplog, "subscribed: ws:")) == 10
    assert len(starting(caplog, "unsubscribed: ws:")) == 10
    assert starting(caplog, "subscribed: 15 more") == ["subscribed: 15 more in the last 0 s (ws 15)"]
    assert starting(caplog, "unsubscribed: 15 more") == ["unsubscribed: 15 more in the last 0 s (ws 15)"]


async def _until(pred: Any) -> None:
    while not pred():
        await asyncio.sleep(0.02)


async def _raw_http(port: int, request: bytes) -> bytes:
    r, w = await asyncio.open_connection("127.0.0.1", port)
    w.write(request)
    await w.drain()
    data = await asyncio.wait_for(r.read(), 10)  # the server closes after its answer
    w.close()
    return data


def test_non_get_requests_get_405_with_allow(caplog: Any) -> None:
    """Before: a POST (with a body) was closed without any response; a PUT got the page."""
    caplog.set_level(logging.INFO, logger="server")

    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker()) as server:
            freeze_logs(server)
            for request in (b"POST / HTTP/1.1\r\nHost: x\r\nContent-Length: 5\r\n\r\nhello",
                            b"POST /status.json HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\n",
                            b"PUT /index.html HTTP/1.1\r\nHost: x\r\nContent-Length: 0\r\n\r\n",
                            b"DELETE / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\r\n"):
                answer = await _raw_http(server.ws_port, request)
                head = answer.split(b"\r\n\r\n", 1)[0].decode()
                assert head.startswith("HTTP/1.1 405 Method Not Allowed"), (request, answer)
                assert "\r\nAllow: GET" in head, head
            assert (await status_json(server))["refused"]["http_method"] == 4  # GET still works
            ws, _ = await subscribed(server)  # and so does the WebSocket
            await recv_until(ws, lambda m: m["type"] == "frame")
            await ws.close()
    run(main())
    assert len(logged(caplog, "refused an HTTP POST request")) == 1
    assert logged(caplog, "HTTP requests refused (405, not GET): 3 more")


def test_preview_and_frame_drops_of_gone_subscribers_counted_once() -> None:
    """preview_dropped was in no status; a client that unsubscribed and subscribed again had its
    skipped frames added to the totals twice."""
    from server.hub.subscriber import Subscriber

    class Quiet(Subscriber):
        transport = "ws"

        def offer_frame(self, data: bytes) -> None:
            pass

        def send(self, data: bytes) -> None:
            pass

    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker()) as server:
            hub = server.hub
            sub = Quiet("quiet")
            hub.add(sub)
            sub.dropped, sub.preview_dropped = 2, 3
            assert (hub.status()["dropped"]["ws"], hub.status()["dropped"]["preview"]) == (2, 3)
            hub.remove(sub)
            assert (hub.status()["dropped"]["ws"], hub.status()["dropped"]["preview"]) == (2, 3)
            hub.add(sub)  # the same client subscribes again
            sub.dropped, sub.preview_dropped = 5, 4
            assert (hub.status()["dropped"]["ws"], hub.status()["dropped"]["preview"]) == (5, 4)
            hub.remove(sub)
            assert (hub.status()["dropped"]["ws"], hub.status()["dropped"]["preview"]) == (5, 4)
            hub.stats.udp_oversize = 2
            st = await status_json(server)
            assert st["dropped"]["udp_oversize"] == 2 and st["dropped"]["preview"] == 4
            assert "also dropped udp_oversize 2, preview 4" in server.status_line()
    run(main())


def test_status_has_every_counter_even_when_zero() -> None:
    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker()) as server:
            st = await status_json(server)
            assert {"capture", "ws", "udp", "udp_oversize", "preview", "ws_too_slow", "udp_error_replies",
                    "udp_answers_too_large"} <= set(st["dropped"])
            assert st["refused"] == {"ws_max_clients": 0, "ws_unauthorized": 0, "http_method": 0,
                                     "udp_max_subscribers": 0, "udp_rate_limited": 0, "udp_unauthorized": 0}
            assert st["client_errors"] == {"ws": {}, "udp": {}, "control": {}, "udp_rejected": 0,
                                           "http_not_found": 0}
            assert server.status_line().endswith(f"errors {st['errors']}")  # zeros are not mentioned
    run(main())


def test_status_json_needs_the_token_when_readers_do() -> None:
    """QA: /status.json (source path, session, marker profile) was served to anyone even with
    --no-allow-anonymous-read."""
    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker(), token="tok",
                                  allow_anonymous_read=False) as server:
            base = f"http://127.0.0.1:{server.ws_port}/status.json"

            def get(url: str, headers: dict[str, str] | None = None) -> tuple[int, bytes]:
                try:
                    with urllib.request.urlopen(urllib.request.Request(url, headers=headers or {}), timeout=5) as r:
                        return r.status, r.read()
                except urllib.error.HTTPError as e:
                    return e.code, e.read()

            loop = asyncio.get_running_loop()
            code, body = await loop.run_in_executor(None, get, base)
            assert code == 401 and b"unauthorized" in body and b"clients" not in body
            code, _ = await loop.run_in_executor(None, get, base + "?token=wrong")
            assert code == 401
            code, body = await loop.run_in_executor(None, get, base + "?token=tok")
            assert code == 200 and b'"clients"' in body
            code, body = await loop.run_in_executor(None, lambda: get(base, {"Authorization": "Bearer tok"}))
            assert code == 200 and b'"clients"' in body
    run(main())
