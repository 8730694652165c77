"""Forward FaceRelay ARKit blendshapes to an OSC/VMC receiver (VSeeFace, Warudo, VNyan, ...).

Sends ``/VMC/Ext/Blend/Val <name> <float>`` for each ARKit shape, then ``/VMC/Ext/Blend/Apply``,
at a steady rate, sampled from a jitter buffer ("smooth latest") so network bursts do not stutter.
Uses python-osc when installed (``pip install facerelay[osc]``), else a tiny built-in OSC encoder.

ARKit names drive "Perfect Sync" avatars.  ``--vrm`` sends VRM 0.x preset clips instead, which
every VRM avatar has: ``A`` (mouth open), ``Blink_L`` / ``Blink_R`` (and ``Blink`` for both),
``Joy`` (smile), ``Sorrow`` (frown), ``LookLeft`` / ``LookRight`` (see :func:`vrm_clips`).

``python vmc_forward.py [--url ws://127.0.0.1:8765] [--to 127.0.0.1:39539] [--rate 60] [--vrm]``

While no frames arrive (the server is down or restarting), nothing is sent, so the receiver's
own "no data" handling sees it; the stream resumes with the frames.  An error that stops the
client for good (an incompatible server version) ends the program with a one-line message.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import socket
import struct
import sys
import time
from collections.abc import Callable

import facerelay

Sender = Callable[[str, list[object]], None]
log = logging.getLogger("vmc_forward")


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
    """A function sending one OSC message to ``host:port`` (IPv4 or IPv6, resolved once)."""
    try:
        family, _, _, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
    except (socket.gaierror, UnicodeError) as exc:
        raise ValueError(f"cannot resolve the VMC receiver {host!r}: {exc}") from None
    try:
        from pythonosc.udp_client import SimpleUDPClient  # type: ignore[import-not-found, unused-ignore]
    except ImportError:
        sock = socket.socket(family, socket.SOCK_DGRAM)

        def send(address: str, args: list[object]) -> None:
            try:
                sock.sendto(osc_message(address, args), addr)
            except ConnectionRefusedError:  # the receiver is not up (yet): like any UDP loss
                pass
        return send
    client = SimpleUDPClient(str(addr[0]), int(addr[1]))

    def send_osc(address: str, args: list[object]) -> None:
        try:
            client.send_message(address, args)
        except (ConnectionRefusedError, BlockingIOError):  # receiver not up, or a full socket buffer
            pass
    return send_osc


def parse_target(text: str) -> tuple[str, int]:
    """``HOST:PORT`` or ``[IPv6]:PORT`` -> (host, port); ValueError with a readable message."""
    host, sep, port = text.strip().rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"--to must be HOST:PORT (e.g. 127.0.0.1:39539), got {text!r}")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    number = int(port)
    if not 1 <= number <= 65535:
        raise ValueError(f"--to port must be 1..65535, got {number}")
    return host or "127.0.0.1", number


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


def check_rate(rate: float) -> float:
    """``rate`` if it is a usable frame rate, else ValueError."""
    if not (math.isfinite(rate) and 0.0 < rate <= 1000.0):
        raise ValueError(f"rate must be a number of frames per second in (0, 1000], got {rate!r}")
    return rate


#: the newest frame older than this (the server or the network is gone) stops the stream: a VMC
#: receiver holds its last pose, and a frozen pose re-sent at full rate would look live
STALE_SECONDS = 0.5


async def main(url: str, host: str, port: int, rate: float, vrm: bool = False) -> None:
    """Forward until cancelled; raises the error that stopped the client (e.g. VersionMismatch)."""
    check_rate(rate)
    send = make_sender(host, port)
    jitter = facerelay.JitterBuffer()
    period = 1.0 / rate
    async with facerelay.connect(url, buffer=16) as client:
        newest = [time.monotonic()]

        async def pump() -> None:
            async for frame in client.frames():
                jitter.push(frame)
                newest[0] = time.monotonic()

        task = asyncio.create_task(pump())
        stale = False
        try:
            deadline = time.monotonic()
            while True:
                # a fixed schedule: the work and the sleep's overshoot do not lower the rate
                deadline += period
                delay = deadline - time.monotonic()
                if delay < -period:  # fell far behind (a stalled machine): restart the schedule
                    deadline, delay = time.monotonic(), 0.0
                await asyncio.sleep(max(0.0, delay))
                if task.done():  # the client stopped for good (VersionMismatch, gave up reconnecting)
                    task.result()
                    return
                if time.monotonic() - newest[0] > STALE_SECONDS:
                    if not stale:
                        log.warning("no frames from %s: pausing the VMC stream (the receiver holds its pose)",
                                    url)
                        stale = True
                    continue
                if stale:
                    log.warning("frames again from %s: VMC stream resumed", url)
                    stale = False
                frame = jitter.sample()
                if frame is None or not frame.tracking:
                    continue  # hold the last pose while the face is lost
                shapes = vrm_clips(dict(frame.channels)) if vrm else frame.arkit
                for name, value in shapes.items():
                    send("/VMC/Ext/Blend/Val", [name, value])
                send("/VMC/Ext/Blend/Apply", [])
        finally:
            task.cancel()


def _target(text: str) -> tuple[str, int]:
    try:
        return parse_target(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _rate(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    try:
        return check_rate(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--url", default="ws://127.0.0.1:8765", help="FaceRelay server (ws://... or udp://...)")
    parser.add_argument("--to", type=_target, default="127.0.0.1:39539",
                        help="VMC receiver HOST:PORT or [IPv6]:PORT (VSeeFace default 39539)")
    parser.add_argument("--rate", type=_rate, default=60.0,
                        help="frames per second sent to the receiver (each: the Val messages, then Apply)")
    parser.add_argument("--vrm", action="store_true",
                        help="send VRM 0.x preset clips (A, Blink, Joy, ...) instead of ARKit names")
    a = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    try:
        asyncio.run(main(a.url, a.to[0], a.to[1], a.rate, a.vrm))
    except KeyboardInterrupt:
        sys.exit(130)
    except (ValueError, facerelay.FaceRelayError) as exc:
        print(f"vmc_forward: {exc}", file=sys.stderr)
        sys.exit(1)
