"""Tracking speed benchmark: single thread, decode included, on the development clips.

    python bench/bench_tracking.py [CLIPS...]      (default: ../shared/data/clips/*.mp4)

Prints fps overall, ms per frame per stage, and the 50th/99th-percentile frame time
(decode + tracking; re-detection spikes count).  Not a test: it only prints numbers.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from server.tracking.pipeline import Tracker  # noqa: E402


def main(argv: list[str]) -> int:
    cv2.setNumThreads(1)
    clips = [Path(a) for a in argv] or sorted((ROOT.parent / "shared" / "data" / "clips").glob("*.mp4"))
    if not clips:
        print("no clips found", file=sys.stderr)
        return 1
    frame_ms: list[float] = []
    stages: dict[str, float] = {}
    decode_ms = 0.0
    for clip in clips:
        cap = cv2.VideoCapture(str(clip))
        fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
        tracker = Tracker()
        i = 0
        while True:
            t0 = time.perf_counter()
            ok, frame = cap.read()
            t1 = time.perf_counter()
            if not ok:
                break
            r = tracker.process(frame, i / fps)
            t2 = time.perf_counter()
            decode_ms += (t1 - t0) * 1000
            frame_ms.append((t2 - t0) * 1000)
            for k, v in r.timings.items():
                stages[k] = stages.get(k, 0.0) + v
            i += 1
        cap.release()
    n = len(frame_ms)
    total = sum(frame_ms)
    print(f"{n} frames from {len(clips)} clips, single thread, decode included")
    print(f"overall: {1000 * n / total:.0f} fps ({total / n:.2f} ms/frame)")
    print(f"frame time p50 {np.percentile(frame_ms, 50):.2f} ms, p99 {np.percentile(frame_ms, 99):.2f} ms, "
          f"max {max(frame_ms):.2f} ms")
    split = {"decode": decode_ms, **stages}
    print("per stage (ms/frame): " + ", ".join(f"{k} {v / n:.3f}" for k, v in split.items()))
    other = total - sum(split.values())
    print(f"  (other: grey conversion, ROI selection, result assembly: {other / n:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
