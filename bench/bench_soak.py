"""Soak benchmark: clients connect and disconnect at random for a long time; look for leaks.

Starts ``python -m server --source synthetic`` as a subprocess and, for DURATION seconds, keeps a
random population of clients (up to --max-clients at once) doing what real ones do:

- WebSocket: read normally, ask for preview images, send control requests or garbage, stop
  reading (stalled: the server must drop them as too_slow), vanish without a close (abort);
- UDP: subscribe and renew, then unsubscribe, or just stop renewing (expiry), send garbage.

Every --sample seconds it prints the server's asyncio task count, subscribers, open file
descriptors, threads and RSS.  At the end all clients go away; after the expiry/too-slow
timeouts the server must be back to its baseline (no subscriber, no extra task or socket).

    python bench/bench_soak.py --duration 600

This is a benchmark (prints numbers); it is not a test.
"""

from __future__ import annotations

import argparse
import asyncio
import random
import signal
import subprocess
import time
from typing import Any

import msgpack
import websockets

from bench_fanout import (add_port_options, check, check_ports, get_status, proc_fds, proc_rss_mb, proc_threads,
                          start_server)

V = [1, 0]
SUB = msgpack.packb({"v": V, "type": "subscribe", "client": "soak"})


class Counters:
    def __init__(self) -> None:
        self.started: dict[str, int] = {}
        self.errors: dict[str, int] = {}
        self.frames = 0

    def start(self, kind: str) -> None:
        self.started[kind] = self.started.get(kind, 0) + 1

    def error(self, kind: str) -> None:
        self.errors[kind] = self.errors.get(kind, 0) + 1


async def ws_life(port: int, life: float, behaviour: str, c: Counters) -> None:
    c.start(f"ws_{behaviour}")
    try:
        ws = await websockets.connect(f"ws://127.0.0.1:{port}/", max_size=2 << 20, close_timeout=1)
    except Exception:
        c.error("ws_connect")
        return
    try:
        await ws.recv()
        sub = {"v": V, "type": "subscribe", "client": f"soak-{behaviour}", "preview": behaviour == "preview"}
        await ws.send(msgpack.packb(sub))
        end = time.monotonic() + life
        n = 0
        while time.monotonic() < end:
            if behaviour == "stall":
                await asyncio.sleep(end - time.monotonic())  # never read again
                break
            try:
                await asyncio.wait_for(ws.recv(), max(0.01, end - time.monotonic()))
            except asyncio.TimeoutError:
                break
            n += 1
            c.frames += 1
            if behaviour == "control" and n % 20 == 0:
                await ws.send(msgpack.packb({"v": V, "type": "control", "id": n, "op": "get_status", "args": {}}))
            if behaviour == "garbage" and n % 10 == 0:
                await ws.send(random.choice([b"\xc1", b"\x81", "text", msgpack.packb({"v": V, "type": "x"})]))
        if behaviour == "abort":
            ws.transport.abort()
        else:
            await ws.close()
    except websockets.ConnectionClosed:
        pass  # dropped by the server (stalled ones) - expected
    except Exception:
        c.error(f"ws_{behaviour}")
        ws.transport.abort()


async def udp_life(port: int, life: float, behaviour: str, c: Counters) -> None:
    c.start(f"udp_{behaviour}")
    loop = asyncio.get_running_loop()

    class P(asyncio.DatagramProtocol):
        def datagram_received(self, data: bytes, addr: Any) -> None:
            c.frames += 1

    transport, _ = await loop.create_datagram_endpoint(P, remote_addr=("127.0.0.1", port))
    try:
        end = time.monotonic() + life
        while time.monotonic() < end:
            transport.sendto(SUB)
            if behaviour == "garbage":
                transport.sendto(random.choice([b"\xc1", b"\x00" * 1500, b"\x91\x01"]))
            await asyncio.sleep(min(1.5, max(0.0, end - time.monotonic())))
        if behaviour == "unsubscribe":
            transport.sendto(msgpack.packb({"v": V, "type": "unsubscribe"}))
    finally:
        transport.close()  # 'expire' just stops renewing


async def soak(args: argparse.Namespace, ws_port: int, udp_port: int, pid: int) -> None:
    c = Counters()
    tasks: set[asyncio.Task[Any]] = set()
    # warm-up: one of each kind, so lazily created worker threads/buffers are in the baseline
    await asyncio.gather(*(ws_life(ws_port, 2.0, b, c) for b in ("read", "preview", "control", "garbage")),
                         *(udp_life(udp_port, 1.0, b, c) for b in ("unsubscribe", "garbage")))
    await asyncio.sleep(args.settle)
    status = await get_status(ws_port)
    await asyncio.sleep(2.5)
    base = {"tasks": status["tasks"], "fds": proc_fds(pid), "threads": proc_threads(pid), "rss": proc_rss_mb(pid)}
    print(f"baseline: tasks {base['tasks']} fds {base['fds']} threads {base['threads']} RSS {base['rss']:.1f} MB",
          flush=True)
    t0 = time.monotonic()
    next_sample = t0 + args.sample
    rng = random.Random(args.seed)
    while time.monotonic() - t0 < args.duration:
        await asyncio.sleep(rng.uniform(0.02, 0.3))
        if len(tasks) < args.max_clients:
            life = rng.choice([0.05, 0.5, 2.0, 5.0, 15.0]) * rng.uniform(0.5, 1.5)
            if rng.random() < 0.6:
                behaviour = rng.choice(["read", "read", "read", "preview", "control", "garbage", "abort", "stall"])
                coro = ws_life(ws_port, life, behaviour, c)
            else:
                behaviour = rng.choice(["unsubscribe", "expire", "garbage"])
                coro = udp_life(udp_port, life, behaviour, c)
            task = asyncio.create_task(coro)
            tasks.add(task)
            task.add_done_callback(tasks.discard)
        if time.monotonic() >= next_sample:
            next_sample += args.sample
            st = await get_status(ws_port)
            print(f"t={time.monotonic() - t0:6.0f}s live clients {len(tasks):3d} | server: tasks {st['tasks']:4d} "
                  f"ws {st['clients']['ws']:3d} udp {st['clients']['udp']:3d} fds {proc_fds(pid):4d} "
                  f"threads {proc_threads(pid):3d} RSS {proc_rss_mb(pid):6.1f} MB | dropped ws "
                  f"{st['dropped']['ws']} udp {st['dropped']['udp']}", flush=True)
    print("stopping clients...", flush=True)
    await asyncio.gather(*tasks, return_exceptions=True)
    await asyncio.sleep(args.settle)
    st = await get_status(ws_port)
    fds = []
    for _ in range(5):  # the status connection itself may still be closing: take the least
        await asyncio.sleep(0.5)
        fds.append(proc_fds(pid))
    end = {"tasks": st["tasks"], "fds": min(fds), "threads": proc_threads(pid), "rss": proc_rss_mb(pid)}
    print(f"after settling {args.settle:g}s: tasks {end['tasks']} (baseline {base['tasks']}) | ws {st['clients']['ws']} "
          f"udp {st['clients']['udp']} | fds {end['fds']} (baseline {base['fds']}) | threads {end['threads']} "
          f"(baseline {base['threads']}) | RSS {end['rss']:.1f} MB ({end['rss'] - base['rss']:+.1f} MB)")
    print("client lives started:", dict(sorted(c.started.items())), "| client-side errors:", c.errors or "none",
          "| messages received:", c.frames)
    leak = (st["clients"]["ws"] or st["clients"]["udp"] or end["tasks"] > base["tasks"]
            or end["fds"] > base["fds"] or end["threads"] > base["threads"])
    print("RESULT:", "no task/socket/subscriber leak" if not leak else "LEAK SUSPECTED")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=600.0, metavar="S",
                    help="seconds of random client lives (default 600)")
    ap.add_argument("--max-clients", type=int, default=60, metavar="N",
                    help="clients alive at once, at most (default 60)")
    ap.add_argument("--fps", type=float, default=30.0, help="the synthetic source's frame rate (default 30)")
    ap.add_argument("--tracker", default="none", choices=["none", "pipeline"],
                    help="the server's --tracker (default none)")
    ap.add_argument("--sample", type=float, default=30.0, metavar="S",
                    help="seconds between the server samples printed (default 30)")
    ap.add_argument("--settle", type=float, default=8.0, metavar="S",
                    help="seconds to wait for expiry at the end (default 8)")
    ap.add_argument("--seed", type=int, default=1, help="random seed of the client lives (default 1)")
    add_port_options(ap)
    args = ap.parse_args()
    check(args.max_clients >= 1, f"--max-clients must be >= 1, got {args.max_clients}")
    check(args.duration >= 0 and args.settle >= 0, "--duration and --settle must be >= 0")
    check(args.sample > 0, f"--sample must be > 0, got {args.sample:g}")
    check(args.fps > 0, f"--fps must be > 0, got {args.fps:g}")
    check_ports(args)
    server, ws_port, udp_port = start_server(args.fps, args.tracker, ["--udp-ttl", "3", "--ws-max-behind", "2"],
                                             args.ws_port, args.udp_port)
    try:
        time.sleep(1.0)
        asyncio.run(soak(args, ws_port, udp_port, server.pid))
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            print("server exit code", server.wait(15))
        except subprocess.TimeoutExpired:
            server.kill()
            print("server did not exit in time")


if __name__ == "__main__":
    main()
