"""Fan-out benchmark: the live server with many WebSocket and UDP subscribers on loopback.

Starts ``python -m server --source synthetic --fps FPS`` as a subprocess, then client worker
PROCESSES (each with an asyncio loop holding a share of the WS and UDP clients), measures for
DURATION seconds after a warm-up, and prints a table:

- frames received per client as a fraction of the frames the server sent in that client's window
  (min / median over clients, per transport),
- latency from the frame's capture time ``t_cap`` to receipt by the client (p50 / p99 / max),
- server CPU (% of one core) and RSS at the start and end of the measured window,
- with ``--slow N``: N extra WebSocket clients that subscribe and then never read; the time until
  the server dropped each of them (error too_slow), read from the server's status.

Example (the issue's targets: >= 99.9 % frames, p99 <= 10 ms, RSS growth < 5 MB):

    python bench/bench_fanout.py --ws 100 --udp 100 --fps 60 --duration 60 --tracker none
    python bench/bench_fanout.py --ws 100 --udp 100 --fps 60 --duration 60 --tracker none --slow 10

This is a benchmark (prints numbers); it is not a test.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import signal
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import msgpack

ROOT = Path(__file__).resolve().parent.parent
V = [1, 0]


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---------------------------------------------------------------- /proc helpers (Linux)
def proc_cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks  # utime + stime


def proc_rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return 0.0


def proc_fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def proc_threads(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("Threads:"):
                return int(line.split()[1])
    return 0


# ---------------------------------------------------------------- server
def start_server(fps: float, tracker: str, extra: list[str], ws_port: int = 0,
                 udp_port: int = 0) -> tuple[subprocess.Popen[bytes], int, int]:
    """The server on ``ws_port``/``udp_port`` (0: a free one each)."""
    ws_port = ws_port or free_port(socket.SOCK_STREAM)
    udp_port = udp_port or free_port(socket.SOCK_DGRAM)
    env = {k: v for k, v in os.environ.items() if not k.startswith("FACERELAY_")}
    cmd = [sys.executable, "-m", "server", "--source", "synthetic", "--fps", str(fps), "--tracker", tracker,
           "--ws-port", str(ws_port), "--udp-port", str(udp_port), "--status-interval", "0",
           "--log-level", "WARNING", "--ws-max-clients", "2000", "--udp-max-subscribers", "2000", *extra]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if proc.poll() is not None:  # e.g. a --ws-port/--udp-port already in use
            raise SystemExit(f"server did not start (exit code {proc.returncode})")
        try:
            with socket.create_connection(("127.0.0.1", ws_port), timeout=0.2):
                return proc, ws_port, udp_port
        except OSError:
            time.sleep(0.1)
    proc.kill()
    raise SystemExit("server did not start")


async def get_status(ws_port: int) -> dict[str, Any]:
    import websockets

    async with websockets.connect(f"ws://127.0.0.1:{ws_port}/") as ws:
        await ws.recv()
        await ws.send(msgpack.packb({"v": V, "type": "control", "id": 1, "op": "get_status", "args": {}}))
        while True:
            m = msgpack.unpackb(await ws.recv())
            if m["type"] == "ack":
                return m["result"]


# ---------------------------------------------------------------- client workers
class Stats:
    def __init__(self, kind: str) -> None:
        self.kind = kind
        self.seqs: list[int] = []
        self.lat_us: list[int] = []

    def frame(self, msg: dict[str, Any], t_rx: int, t_on: int, t_off: int) -> None:
        if t_on <= t_rx <= t_off:
            self.seqs.append(msg["seq"])
            self.lat_us.append(t_rx - msg["t_cap"])

    def summary(self) -> dict[str, Any]:
        uniq = sorted(set(self.seqs))
        expected = (uniq[-1] - uniq[0] + 1) if uniq else 0
        return {"kind": self.kind, "received": len(uniq), "expected": expected, "lat_us": self.lat_us}


async def ws_client(port: int, stats: Stats, t_on: int, t_off: int) -> None:
    import websockets

    async with websockets.connect(f"ws://127.0.0.1:{port}/", max_size=2 << 20, close_timeout=1) as ws:
        await ws.recv()
        await ws.send(msgpack.packb({"v": V, "type": "subscribe", "client": "bench-ws"}))
        while True:
            data = await ws.recv()
            t_rx = time.time_ns() // 1000
            msg = msgpack.unpackb(data)
            if msg["type"] == "frame":
                stats.frame(msg, t_rx, t_on, t_off)
            if t_rx > t_off:
                return


class UdpClient(asyncio.DatagramProtocol):
    def __init__(self, stats: Stats, t_on: int, t_off: int) -> None:
        self.stats, self.t_on, self.t_off = stats, t_on, t_off

    def datagram_received(self, data: bytes, addr: Any) -> None:
        t_rx = time.time_ns() // 1000
        msg = msgpack.unpackb(data)
        if msg["type"] == "frame":
            self.stats.frame(msg, t_rx, self.t_on, self.t_off)


async def udp_client(port: int, stats: Stats, t_on: int, t_off: int) -> None:
    loop = asyncio.get_running_loop()
    transport, _ = await loop.create_datagram_endpoint(lambda: UdpClient(stats, t_on, t_off),
                                                       remote_addr=("127.0.0.1", port))
    sock = transport.get_extra_info("socket")
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sub = msgpack.packb({"v": V, "type": "subscribe", "client": "bench-udp"})
    try:
        while time.time_ns() // 1000 < t_off:
            transport.sendto(sub)
            await asyncio.sleep(1.5)
    finally:
        transport.sendto(msgpack.packb({"v": V, "type": "unsubscribe"}))
        transport.close()


def worker(ws_port: int, udp_port: int, n_ws: int, n_udp: int, t_on: int, t_off: int, out: Any) -> None:
    async def main() -> list[dict[str, Any]]:
        stats = [Stats("ws") for _ in range(n_ws)] + [Stats("udp") for _ in range(n_udp)]
        tasks = [ws_client(ws_port, s, t_on, t_off) for s in stats[:n_ws]]
        tasks += [udp_client(udp_port, s, t_on, t_off) for s in stats[n_ws:]]
        results = await asyncio.gather(*tasks, return_exceptions=True)
        errors = [repr(r) for r in results if isinstance(r, BaseException)]
        out_list = [s.summary() for s in stats]
        if errors:
            out_list.append({"kind": "errors", "errors": errors[:5], "count": len(errors)})
        return out_list

    out.put(asyncio.run(main()))


def stalled_worker(ws_port: int, n: int, hold_s: float, out: Any) -> None:
    """n raw WebSocket clients that subscribe and then never read (tiny receive buffers)."""
    socks = []
    key = "dGhlIHNhbXBsZSBub25jZQ=="
    payload = msgpack.packb({"v": V, "type": "subscribe", "client": "stalled"})
    mask = b"\x01\x02\x03\x04"
    frame = bytes([0x82, 0x80 | len(payload)]) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
    for _ in range(n):
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        s.connect(("127.0.0.1", ws_port))
        s.sendall((f"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                   f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
        s.sendall(frame)
        socks.append(s)
    out.put(time.time())
    time.sleep(hold_s)
    for s in socks:
        s.close()


# ---------------------------------------------------------------- main
def pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    values = sorted(values)
    return values[min(len(values) - 1, int(round(q * (len(values) - 1))))]


def add_port_options(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--ws-port", type=int, default=0, metavar="PORT",
                    help="the server's WebSocket port (default 0: any free port)")
    ap.add_argument("--udp-port", type=int, default=0, metavar="PORT",
                    help="the server's UDP port (default 0: any free port)")


def check(ok: bool, msg: str) -> None:
    """A bad argument: one line on stderr, exit 2."""
    if not ok:
        print(f"{Path(sys.argv[0]).name}: error: {msg}", file=sys.stderr)
        raise SystemExit(2)


def check_ports(args: argparse.Namespace) -> None:
    for name in ("ws_port", "udp_port"):
        v = getattr(args, name)
        check(0 <= v <= 65535, f"--{name.replace('_', '-')} must be 0..65535, got {v}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ws", type=int, default=100, metavar="N", help="WebSocket subscribers (default 100)")
    ap.add_argument("--udp", type=int, default=100, metavar="N", help="UDP subscribers (default 100)")
    ap.add_argument("--fps", type=float, default=60.0, help="the synthetic source's frame rate (default 60)")
    ap.add_argument("--duration", type=float, default=60.0, metavar="S", help="measured seconds (default 60)")
    ap.add_argument("--warmup", type=float, default=3.0, metavar="S",
                    help="seconds the clients run before the measurement (default 3)")
    ap.add_argument("--procs", type=int, default=4, metavar="N", help="client processes (default 4)")
    ap.add_argument("--tracker", default="none", choices=["none", "pipeline"],
                    help="the server's --tracker (default none: fan-out alone)")
    ap.add_argument("--slow", type=int, default=0, metavar="N",
                    help="extra WebSocket clients that stop reading (default 0)")
    ap.add_argument("--max-behind", type=float, default=5.0, metavar="S",
                    help="the server's --ws-max-behind: seconds before a stalled client is dropped (default 5)")
    add_port_options(ap)
    ap.add_argument("--json", action="store_true", help="also print the raw numbers as JSON")
    args = ap.parse_args()
    check(args.ws >= 0 and args.udp >= 0 and args.slow >= 0, "--ws, --udp and --slow must be >= 0")
    check(args.ws + args.udp > 0, "no subscribers: --ws and --udp are both 0")
    check(args.procs >= 1, f"--procs must be >= 1, got {args.procs}")
    check(args.fps > 0, f"--fps must be > 0, got {args.fps:g}")
    check(args.duration > 0 and args.warmup >= 0, "--duration must be > 0 and --warmup >= 0")
    check(args.max_behind > 0, f"--max-behind must be > 0, got {args.max_behind:g}")
    check_ports(args)

    server, ws_port, udp_port = start_server(args.fps, args.tracker, ["--ws-max-behind", str(args.max_behind)],
                                             args.ws_port, args.udp_port)
    ctx = mp.get_context("fork")
    out: Any = ctx.Queue()
    try:
        time.sleep(1.0)
        now_us = time.time_ns() // 1000
        t_on = now_us + int(args.warmup * 1e6)
        t_off = t_on + int(args.duration * 1e6)
        procs = []
        for i in range(args.procs):
            n_ws = args.ws // args.procs + (1 if i < args.ws % args.procs else 0)
            n_udp = args.udp // args.procs + (1 if i < args.udp % args.procs else 0)
            p = ctx.Process(target=worker, args=(ws_port, udp_port, n_ws, n_udp, t_on, t_off, out))
            p.start()
            procs.append(p)
        stall_q: Any = ctx.Queue()
        stall_proc = None
        drop_times: list[float] = []
        # measurement window on the server
        while time.time_ns() // 1000 < t_on:
            time.sleep(0.01)
        if args.slow:
            stall_proc = ctx.Process(target=stalled_worker,
                                     args=(ws_port, args.slow, args.duration + args.warmup, stall_q))
            stall_proc.start()
        cpu0, wall0, rss0 = proc_cpu_seconds(server.pid), time.monotonic(), proc_rss_mb(server.pid)
        fds0, threads0 = proc_fds(server.pid), proc_threads(server.pid)
        status0 = asyncio.run(get_status(ws_port))
        stall_t0 = stall_q.get(timeout=30) if args.slow else None
        remaining = args.slow
        base_ws = None
        while time.time_ns() // 1000 < t_off - 500_000:  # sample the server before clients leave
            time.sleep(0.25)
            if args.slow and remaining > 0:
                st = asyncio.run(get_status(ws_port))
                ws_now = st["clients"]["ws"]  # subscribers (the status connection does not subscribe)
                if base_ws is None:
                    base_ws = args.ws + args.slow
                gone = base_ws - ws_now
                while gone > len(drop_times) and remaining > 0:
                    drop_times.append(time.time() - stall_t0)
                    remaining -= 1
        cpu1, wall1, rss1 = proc_cpu_seconds(server.pid), time.monotonic(), proc_rss_mb(server.pid)
        fds1, threads1 = proc_fds(server.pid), proc_threads(server.pid)
        status1 = asyncio.run(get_status(ws_port))
        results: list[dict[str, Any]] = []
        for _ in procs:
            results.extend(out.get(timeout=60))
        for p in procs:
            p.join(10)
        if stall_proc is not None:
            stall_proc.terminate()
            stall_proc.join(5)
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            code = server.wait(15)
        except subprocess.TimeoutExpired:
            server.kill()
            code = -9

    errors = [r for r in results if r["kind"] == "errors"]
    rows = [r for r in results if r["kind"] != "errors"]
    print(f"\nfan-out: synthetic {args.fps:g} fps, tracker={args.tracker}, {args.ws} WS + {args.udp} UDP "
          f"subscribers in {args.procs} client processes, {args.duration:g} s measured"
          + (f", +{args.slow} stalled WS clients" if args.slow else ""))
    print(f"{'transport':<10}{'clients':>8}{'frames min %':>14}{'median %':>10}{'lat p50 ms':>12}"
          f"{'p99 ms':>9}{'max ms':>9}")
    summary: dict[str, Any] = {}
    for kind in ("ws", "udp"):
        rs = [r for r in rows if r["kind"] == kind]
        if not rs:
            continue
        ratios = [100.0 * r["received"] / r["expected"] if r["expected"] else 0.0 for r in rs]
        lats = [x / 1000.0 for r in rs for x in r["lat_us"]]
        summary[kind] = {"clients": len(rs), "min_pct": min(ratios), "median_pct": statistics.median(ratios),
                         "p50": pct(lats, 0.5), "p99": pct(lats, 0.99), "max": max(lats) if lats else float("nan"),
                         "frames_expected_median": statistics.median(r["expected"] for r in rs)}
        s = summary[kind]
        print(f"{kind:<10}{len(rs):>8}{s['min_pct']:>14.3f}{s['median_pct']:>10.3f}{s['p50']:>12.2f}"
              f"{s['p99']:>9.2f}{s['max']:>9.2f}")
    cpu_pct = 100.0 * (cpu1 - cpu0) / (wall1 - wall0)
    print(f"server: CPU {cpu_pct:.1f}% of one core | RSS {rss0:.1f} -> {rss1:.1f} MB ({rss1 - rss0:+.1f} MB) | "
          f"fds {fds0} -> {fds1} | threads {threads0} -> {threads1} | frames sent "
          f"{status1['frames'] - status0['frames']} | dropped ws {status1['dropped']['ws']} "
          f"udp {status1['dropped']['udp']} capture {status1['dropped']['capture'] - status0['dropped']['capture']}")
    print(f"server fan-out per frame (encode + hand to every subscriber): mean {status1['fanout_ms']:.2f} ms, "
          f"worst {status1['fanout_max_ms']:.2f} ms | source fps {status1['fps']:.1f} | track {status1['track_ms']:.2f} ms")
    if args.slow:
        print(f"stalled clients dropped: {len(drop_times)}/{args.slow}; seconds after they stopped reading: "
              + ", ".join(f"{t:.1f}" for t in drop_times) + f" (--ws-max-behind {args.max_behind:g})")
    if errors:
        print("client errors:", errors)
    print(f"server exit code {code}")
    if args.json:
        print(json.dumps({"summary": summary, "cpu_pct": cpu_pct, "rss": [rss0, rss1], "drop_times": drop_times}))


if __name__ == "__main__":
    main()
