"""The server features the preview page uses (issue 8): sample_marker, the preview marker mask,
the marker profile in get_status, and truthful mode bookkeeping after set_markers.

In-process servers (server.hub.testing.running_server) on the synthetic actor with the real
tracking pipeline; ``--mode markers`` makes the synthetic source draw blue stickers.
"""

from __future__ import annotations

import asyncio
from typing import Any

import cv2
import numpy as np
import pytest
import websockets

from protocol.messages import Control
from server.config import load_settings
from server.hub.engine import TrackingEngine
from server.hub.hub import Hub, Peer
from server.hub.preview import mask_image
from server.hub.testing import FakeTracker, running_server
from server.tracking.markers.profile import PRESETS

from _wire import V, pk, up
from _wire import recv_until as _recv_until

pytestmark = pytest.mark.timeout(90)


async def recv_until(ws: Any, pred: Any, timeout: float = 15.0) -> dict[str, Any]:
    return await _recv_until(ws, pred, timeout)


class Client:
    def __init__(self, ws: Any, hello: dict[str, Any]) -> None:
        self.ws, self.hello, self.next_id = ws, hello, 1

    async def ctl(self, op: str, **args: Any) -> dict[str, Any]:
        i = self.next_id
        self.next_id += 1
        await self.ws.send(pk({"v": V, "type": "control", "id": i, "op": op, "args": args}))
        return await recv_until(self.ws, lambda m: m.get("type") in ("ack", "error") and m.get("id") == i)


async def connect(server: Any, preview: bool = False) -> Client:
    ws = await websockets.connect(f"ws://127.0.0.1:{server.ws_port}/", max_size=4 << 20, close_timeout=0.5)
    hello = up(await ws.recv())
    await ws.send(pk({"v": V, "type": "subscribe", "client": "test-preview-features", "preview": preview}))
    return Client(ws, hello)


async def marker_frame(c: Client, n: int = 3) -> dict[str, Any]:
    """A tracked marker-mode frame with at least ``n`` markers."""
    return await recv_until(c.ws, lambda m: m.get("type") == "frame" and m.get("state") == "tracking"
                            and len(m.get("markers") or []) >= n, timeout=30.0)


def in_hue_range(h: int, lo: list[int], hi: list[int]) -> bool:
    return lo[0] <= h <= hi[0] if lo[0] <= hi[0] else (h >= lo[0] or h <= hi[0])


def test_marker_mode_status_sample_and_mask() -> None:
    async def main() -> None:
        async with running_server(source="synthetic", mode="markers", markers="blue", preview_fps=30.0) as server:
            c = await connect(server)
            assert c.hello["streams"][0]["mode"] == "markers"
            # 3. get_status carries the active profile (the --markers preset) and the mode
            st = (await c.ctl("get_status"))["result"]
            assert st["mode"] == "markers"
            blue = PRESETS["blue"]
            assert [col["name"] for col in st["markers"]["colors"]] == [col.name for col in blue.colors]
            assert st["markers"]["colors"][0]["lo"] == list(blue.colors[0].lo)
            assert st["markers"]["colors"][0]["hi"] == list(blue.colors[0].hi)
            assert st["markers"]["layout"] == blue.layout

            # 1. sample_marker on a tracked sticker gives a range that contains the preset's hue
            fr = await marker_frame(c)
            _, mx, my = fr["markers"][0]
            ack = await c.ctl("sample_marker", x=mx, y=my, name="lips", role="mouth")
            assert ack["type"] == "ack", ack
            col = ack["result"]["color"]
            assert col["name"] == "lips" and col["role"] == "mouth"
            blue_hue = (blue.colors[0].lo[0] + blue.colors[0].hi[0]) // 2
            assert in_hue_range(blue_hue, col["lo"], col["hi"]), col
            assert col["lo"][1] >= 50 and col["hi"][1] == 255
            # the sampled colour is accepted by set_markers as it is
            ok = await c.ctl("set_markers", colors=[col])
            assert ok["type"] == "ack" and ok["result"] == {"colors": 1}
            st = (await c.ctl("get_status"))["result"]
            assert st["markers"]["colors"] == [col] and st["markers"]["layout"] == blue.layout

            # outside the frame -> bad_request; on skin -> failed; bad args -> bad_request
            w, h = fr["size"]
            err = await c.ctl("sample_marker", x=w + 5, y=10)
            assert err["type"] == "error" and err["code"] == "bad_request" and "outside" in err["message"]
            fx, fy, fw, fh = fr["face"]
            err = await c.ctl("sample_marker", x=fx + 0.5 * fw, y=fy + 0.45 * fh)  # the nose: skin
            assert err["type"] == "error" and err["code"] == "failed", err
            assert "saturated" in err["message"]
            err = await c.ctl("sample_marker", x="left", y=3)
            assert err["type"] == "error" and err["code"] == "bad_request"
            err = await c.ctl("sample_marker", x=3, y=3, role="nose")
            assert err["type"] == "error" and err["code"] == "bad_request"
            await c.ctl("set_markers", colors=[{"name": c0.name, "lo": list(c0.lo), "hi": list(c0.hi),
                                                "role": c0.role} for c0 in blue.colors])
            await c.ws.close()

            # 2. the preview mask: only when asked for, PNG at the preview's size
            p = await connect(server, preview=True)
            plain = await recv_until(p.ws, lambda m: m.get("type") == "preview")
            assert "mask" not in plain and "mask_roi" not in plain
            r = await p.ctl("preview", mask=True, width=320)
            assert r["type"] == "ack" and r["result"]["mask"] is True and r["result"]["width"] == 320
            frames: dict[int, dict[str, Any]] = {}

            def mask_preview(m: dict[str, Any]) -> bool:
                if m.get("type") == "frame":
                    frames[m["seq"]] = m
                return (m.get("type") == "preview" and "mask" in m and m["width"] == 320
                        and len(frames.get(m["seq"], {}).get("markers") or []) >= 3)

            pv = await recv_until(p.ws, mask_preview)
            mask = cv2.imdecode(np.frombuffer(pv["mask"], np.uint8), cv2.IMREAD_UNCHANGED)
            assert mask is not None and mask.shape == (pv["height"], pv["width"])
            assert set(np.unique(mask)) <= {0, 255} and (mask == 255).sum() > 0
            rx, ry, rw, rh = pv["mask_roi"]
            assert 0 <= rx < w and 0 <= ry < h and rx + rw <= w and ry + rh <= h
            scale = pv["width"] / float(w)
            ys, xs = np.nonzero(mask)
            assert xs.min() >= int(rx * scale) - 1 and xs.max() <= int((rx + rw) * scale) + 1
            assert ys.min() >= int(ry * scale) - 1 and ys.max() <= int((ry + rh) * scale) + 1
            # the mask is white on its frame's markers (within two pixels of their centres)
            fr = frames[pv["seq"]]
            near = 0
            for _, x, y in fr["markers"]:
                px, py = int(round(x * scale)), int(round(y * scale))
                near += int(mask[max(0, py - 2):py + 3, max(0, px - 2):px + 3].max() == 255)
            assert near >= len(fr["markers"]) // 2, (near, len(fr["markers"]))
            # sample_marker {seq}: the frame of a recent preview image, else the newest frame
            _, mx, my = frames[pv["seq"]]["markers"][0]  # a sticker of the preview's own frame
            ack = await p.ctl("sample_marker", x=mx, y=my, seq=pv["seq"])
            assert ack["type"] == "ack" and ack["result"]["seq"] == pv["seq"], ack
            err = await p.ctl("sample_marker", x=-1, y=my, seq=0xFFFFFFF0)  # unknown seq: the newest frame
            assert err["type"] == "error" and err["code"] == "bad_request", err
            # switched off again: no mask
            r = await p.ctl("preview", mask=False)
            assert r["result"]["mask"] is False
            await recv_until(p.ws, lambda m: m.get("type") == "preview" and "mask" not in m)
            await p.ws.close()

    asyncio.run(main())


def test_set_markers_switches_the_reported_mode() -> None:
    async def main() -> None:
        async with running_server(source="synthetic", mode="markerless") as server:
            c = await connect(server, preview=True)
            assert c.hello["streams"][0]["mode"] == "markerless"
            st = (await c.ctl("get_status"))["result"]
            assert st["mode"] == "markerless" and st["markers"]["colors"][0]["name"] == "blue"
            # in markerless mode, a mask is never sent even when asked for
            await c.ctl("preview", mask=True)
            pv = await recv_until(c.ws, lambda m: m.get("type") == "preview")
            pv = await recv_until(c.ws, lambda m: m.get("type") == "preview")
            assert "mask" not in pv
            colors = [{"name": "green", "lo": [45, 100, 60], "hi": [80, 255, 255], "role": "all"}]
            ack = await c.ctl("set_markers", colors=colors)
            assert ack["type"] == "ack"
            st = (await c.ctl("get_status"))["result"]
            assert st["mode"] == "markers" and st["markers"]["colors"] == colors
            # frames and a new client's hello say so too
            await recv_until(c.ws, lambda m: m.get("type") == "frame" and m.get("mode") == "markers")
            c2 = await connect(server)
            assert c2.hello["streams"][0]["mode"] == "markers"
            await c2.ws.close()
            # and back
            ack = await c.ctl("set_mode", mode="markerless")
            assert ack["type"] == "ack"
            c3 = await connect(server)
            assert c3.hello["streams"][0]["mode"] == "markerless"
            assert (await c.ctl("get_status"))["result"]["mode"] == "markerless"
            await c3.ws.close()
            await c.ws.close()

    asyncio.run(main())


def test_sample_marker_before_any_frame_fails_clearly() -> None:
    async def main() -> None:
        engine = TrackingEngine(lambda: FakeTracker())
        await engine.start()
        try:
            hub = Hub(load_settings({"source": "synthetic", "ws_port": 0, "udp_port": 0}), engine)
            out = await hub.control(Control(id=1, op="sample_marker", args={"x": 1, "y": 1}), Peer("ws", "k"))
            assert out.type == "error" and out.code == "failed" and "no frame" in out.message
            out = await hub.control(Control(id=2, op="sample_marker", args={"y": 1}), Peer("ws", "k"))
            assert out.type == "error" and out.code == "bad_request" and "x" in out.message
        finally:
            engine.shutdown()

    asyncio.run(main())


def test_mask_image_places_and_scales_the_roi_mask() -> None:
    m = np.zeros((40, 60), np.uint8)
    m[10:20, 30:50] = 1
    png = mask_image(m, (100, 50, 60, 40), (640, 480), (320, 240))
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img.shape == (240, 320)
    ys, xs = np.nonzero(img)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (65, 74, 30, 34)
    # an ROI partly outside the frame is clipped, not an error
    png = mask_image(np.ones((40, 60), np.uint8), (620, 460, 60, 40), (640, 480), (320, 240))
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img[230:, 310:].min() == 255 and img[:229].max() == 0
    with pytest.raises(ValueError):
        mask_image(np.zeros((3,), np.uint8), (0, 0, 3, 1), (640, 480), (320, 240))


def test_preview_images_come_at_the_chosen_rate_on_a_source_of_another():
    """The hub took an image when a whole interval had passed since the last: at 10 /s of a 25 fps
    source that is every third frame, 8.3 /s (QA measured 4.2 for 5 /s, 8.3 for 10, 12.5 for 15).  On a
    schedule, every second or third: the chosen rate on average, for the hub and for each watcher."""
    from types import SimpleNamespace

    from server.hub.hub import PREVIEW_EARLY, _due

    for fps, want in ((5.0, 5), (10.0, 10), (15.0, 15)):
        hub, sub = SimpleNamespace(due=0.0), SimpleNamespace(due=0.0)
        made = taken = 0
        for k in range(250):                                   # 10 s of a 25 fps source
            now = 100.0 + k / 25.0
            if _due(hub, "due", now, fps):
                made += 1
                taken += _due(sub, "due", now + 0.003, fps, early=PREVIEW_EARLY)  # (encoded a few ms later)
        assert abs(made / 10.0 - want) <= 0.2 and abs(taken / 10.0 - want) <= 0.2, (fps, made, taken)
    # a watcher at half the hub's rate gets half of its images
    hub, slow = SimpleNamespace(due=0.0), SimpleNamespace(due=0.0)
    got = sum(_due(slow, "due", 100.0 + k / 25.0, 5.0, early=PREVIEW_EARLY)
              for k in range(250) if _due(hub, "due", 100.0 + k / 25.0, 10.0))
    assert abs(got / 10.0 - 5.0) <= 0.2
