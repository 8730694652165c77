"""Forward FaceRelay ARKit blendshapes to an OSC/VMC receiver (VSeeFace, Warudo, VNyan, ...).

Sends ``/VMC/Ext/Blend/Val <name> <float>`` for each ARKit shape, then ``/VMC/Ext/Blend/Apply``,
at a steady rate, sampled from a jitter buffer ("smooth latest") so network bursts do not stutter.
Uses python-osc when installed (``pip install facerelay[osc]``), else a tiny built-in OSC encoder.

ARKit names drive "Perfect Sync" avatars.  ``--vrm`` sends VRM 0.x preset clips instead, which
every VRM avatar has: ``A`` (mouth open), ``Blink_L`` / ``Blink_R`` (and ``Blink`` for both),
``Joy`` (smile), ``Sorrow`` (frown), ``LookLeft`` / ``LookRight`` (see :func:`vrm_clips`).

``python vmc_forward.py [--url ws://127.0.0.1:8765] [--to 127.0.0.1:39539] [--rate 60] [--vrm]``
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

        def send(address: str, args: list[object]) -> None:
            sock.sendto(osc_message(address, args), (host, port))
        return send
    client = SimpleUDPClient(host, port)
    return lambda address, args: client.send_message(address, args)


def vrm_clips(channels: dict[str, float | None]) -> dict[str, float]:
    """VRM 0.x preset blend-shape clips (0..1) from FaceRelay channels.  Left/right are the
    actor's own, as VRM's ``Blink_L`` / ``Blink_R`` are the avatar's own.  ``Blink`` carries the
    common part of both eyes' closing and ``Blink_L`` / ``Blink_R`` the rest, so a plain blink does
    not close each eye twice.  Channels that are None (a v1.0 server has no blink or smile) give no
    clip."""
    def get(name: str) -> float | None:
        v = channels.get(name)
        return None if v is None else float(v)

    def clamp(v: float) -> float:
        return min(1.0, max(0.0, v))

    out: dict[str, float] = {}
    opened = get("mouth_open")
    if opened is not None:
        out["A"] = clamp(opened)
    bl, br = get("eye_blink_l"), get("eye_blink_r")
    if bl is not None and br is not None:
        both = min(bl, br)
        out["Blink"] = clamp(both)
        out["Blink_L"], out["Blink_R"] = clamp(bl - both), clamp(br - both)
    sl, sr = get("mouth_smile_l"), get("mouth_smile_r")
    if sl is not None and sr is not None:
        smile = 0.5 * (sl + sr)
        out["Joy"], out["Sorrow"] = clamp(smile), clamp(-smile)
    gaze = get("gaze_x")
    if gaze is not None:  # + = towards the actor's left
        out["LookLeft"], out["LookRight"] = clamp(gaze), clamp(-gaze)
    return out


async def main(url: str, host: str, port: int, rate: float, vrm: bool = False) -> None:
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
                shapes = vrm_clips(dict(frame.channels)) if vrm else frame.arkit
                for name, value in shapes.items():
                    send("/VMC/Ext/Blend/Val", [name, value])
                send("/VMC/Ext/Blend/Apply", [])
        finally:
            task.cancel()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--url", default="ws://127.0.0.1:8765")
    parser.add_argument("--to", default="127.0.0.1:39539", help="VMC receiver HOST:PORT (VSeeFace default 39539)")
    parser.add_argument("--rate", type=float, default=60.0, help="messages per second")
    parser.add_argument("--vrm", action="store_true",
                        help="send VRM 0.x preset clips (A, Blink, Joy, ...) instead of ARKit names")
    a = parser.parse_args()
    h, _, p = a.to.rpartition(":")
    try:
        asyncio.run(main(a.url, h or "127.0.0.1", int(p), a.rate, a.vrm))
    except KeyboardInterrupt:
        pass
