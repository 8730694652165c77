"""Forward FaceRelay ARKit blendshapes to an OSC/VMC receiver (VSeeFace, Warudo, VNyan, ...).

Sends ``/VMC/Ext/Blend/Val <name> <float>`` for each ARKit shape, then ``/VMC/Ext/Blend/Apply``,
at a steady rate, sampled from a jitter buffer ("smooth latest") so network bursts do not stutter.
Uses python-osc when installed (``pip install facerelay[osc]``), else a tiny built-in OSC encoder.

``python vmc_forward.py [--url ws://127.0.0.1:8765] [--to 127.0.0.1:39539] [--rate 60]``
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import struct
from collections.abc import Callable

import facerelay

Sender = Callable[[str, list[object]], None]


def _osc_string(s: str) -> bytes:
    b = s.encode() + b"\x00"
    return b + b"\x00" * (-len(b) % 4)


def osc_message(address: str, args: list[object]) -> bytes:
    """Encode one OSC 1.0 message with string and float32 arguments."""
    tags, payload = ",", b""
    for a in args:
        if isinstance(a, str):
            tags += "s"
            payload += _osc_string(a)
        elif isinstance(a, (int, float)):
            tags += "f"
            payload += struct.pack(">f", float(a))
        else:
            raise TypeError(f"unsupported OSC argument {a!r}")
    return _osc_string(address) + _osc_string(tags) + payload


def make_sender(host: str, port: int) -> Sender:
    try:
        from pythonosc.udp_client import SimpleUDPClient
    except ImportError:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        return lambda address, args: sock.sendto(osc_message(address, args), (host, port)) and None
    client = SimpleUDPClient(host, port)
    return lambda address, args: client.send_message(address, args)


async def main(url: str, host: str, port: int, rate: float) -> None:
    send = make_sender(host, port)
    jitter = facerelay.JitterBuffer()
    async with facerelay.connect(url, buffer=16) as client:
        async def pump() -> None:
            async for frame in client.frames():
                jitter.push(frame)

        task = asyncio.create_task(pump())
        try:
            while True:
                await asyncio.sleep(1.0 / rate)
                frame = jitter.sample()
                if frame is None or not frame.tracking:
                    continue  # hold the last pose while the face is lost
                for name, value in frame.arkit.items():
                    send("/VMC/Ext/Blend/Val", [name, value])
                send("/VMC/Ext/Blend/Apply", [])
        finally:
            task.cancel()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--url", default="ws://127.0.0.1:8765")
    parser.add_argument("--to", default="127.0.0.1:39539", help="VMC receiver HOST:PORT (VSeeFace default 39539)")
    parser.add_argument("--rate", type=float, default=60.0, help="messages per second")
    a = parser.parse_args()
    h, _, p = a.to.rpartition(":")
    try:
        asyncio.run(main(a.url, h or "127.0.0.1", int(p), a.rate))
    except KeyboardInterrupt:
        pass
