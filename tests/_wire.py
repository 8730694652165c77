"""Small protocol helpers shared by the server tests: pack, unpack, wait for a message."""

from __future__ import annotations

import asyncio
import time
from typing import Any

import msgpack

V = [1, 0]


def pk(obj: dict[str, Any]) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def up(data: bytes) -> dict[str, Any]:
    return msgpack.unpackb(data, raw=False)


async def recv_until(ws: Any, pred: Any, timeout: float = 5.0) -> dict[str, Any]:
    """The first message for which pred(msg) is true (others are skipped)."""
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError("expected message did not arrive")
        msg = up(await asyncio.wait_for(ws.recv(), left))
        if pred(msg):
            return msg


async def subscribe_ws(server: Any, **sub: Any) -> Any:
    """A WebSocket to ``server``, past its hello, subscribed (``sub``: extra subscribe keys)."""
    import websockets

    ws = await websockets.connect(f"ws://127.0.0.1:{server.ws_port}/", max_size=2 << 20, close_timeout=0.5)
    up(await ws.recv())  # hello
    await ws.send(pk({"v": V, "type": "subscribe", "client": "test", **sub}))
    return ws
