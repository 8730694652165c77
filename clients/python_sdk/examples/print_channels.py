"""Print channels live: ``python print_channels.py [ws://127.0.0.1:8765 | udp://127.0.0.1:8766]``."""

from __future__ import annotations

import argparse
import asyncio
import logging

import facerelay


async def main(url: str) -> None:
    async with facerelay.connect(url, on_state=lambda s: print(f"[{s.value}]")) as client:
        layout = client.layout
        assert layout is not None
        print(f"connected to {layout.server} {layout.server_version} (session {layout.session})")
        async for frame in client.frames():
            if not frame.tracking:
                print(f"{frame.seq:8d}  {frame.state}")
                continue
            values = "  ".join(f"{name}={value:+.2f}" for name, value in frame.channels.items() if value is not None)
            print(f"{frame.seq:8d}  {frame.latency * 1000:5.1f} ms  {values}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("url", nargs="?", default="ws://127.0.0.1:8765")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    try:
        asyncio.run(main(args.url))
    except KeyboardInterrupt:
        pass
