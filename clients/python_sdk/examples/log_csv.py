"""Log frames to CSV with the threaded client and a bounded buffer (no frame skipped unless the disk stalls).

``python log_csv.py out.csv [--url udp://127.0.0.1:8766] [--seconds 10]``
"""

from __future__ import annotations

import argparse
import csv
import time

import facerelay


def main(path: str, url: str, seconds: float) -> None:
    with facerelay.Client(url, buffer=1024) as client, open(path, "w", newline="") as f:
        layout = client.layout
        assert layout is not None
        writer = csv.writer(f)
        points = list(layout.points)
        writer.writerow(["seq", "t_cap", "latency_ms", "state"] + list(layout.channels)
                        + [f"{p}_{c}" for p in points for c in ("x", "y", "conf", "valid")])
        end = time.monotonic() + seconds
        rows = 0
        while time.monotonic() < end:
            try:
                frame = client.recv(timeout=1.0)
            except TimeoutError:
                continue
            row: list[object] = [frame.seq, f"{frame.t_cap:.6f}", f"{frame.latency * 1000:.2f}", frame.state]
            row += ["" if v is None else f"{v:.5f}" for v in frame.channels.values()]
            for name in points:
                p = frame.points.get(name)
                row += ["", "", "", ""] if p is None else [f"{p.x:.2f}", f"{p.y:.2f}", f"{p.conf:.3f}", int(p.valid)]
            writer.writerow(row)
            rows += 1
        s = client.stats
        print(f"{rows} frames to {path}; lost {s.lost}, dropped locally {s.buffer_dropped}, "
              f"by the server {s.server_dropped}, reconnects {s.reconnects}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("path")
    parser.add_argument("--url", default="ws://127.0.0.1:8765")
    parser.add_argument("--seconds", type=float, default=10.0)
    a = parser.parse_args()
    main(a.path, a.url, a.seconds)
