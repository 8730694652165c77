"""Benchmark of the synthetic actor: render time per frame and Haar detection rate per size.

Usage: python bench/bench_synthetic.py [--frames N] [--haar-step K]
"""

from __future__ import annotations

import argparse
import sys
import time

import cv2
import numpy as np

from server.sources.synthetic import SyntheticActor


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=300, help="frames rendered per configuration for timing")
    ap.add_argument("--haar-step", type=int, default=4, help="run Haar on every K-th frame of the script")
    args = ap.parse_args()
    for name in ("frames", "haar_step"):
        if getattr(args, name) < 1:
            print(f"bench_synthetic.py: error: --{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}",
                  file=sys.stderr)
            return 2
    casc = cv2.CascadeClassifier(cv2.data.haarcascades + "haarcascade_frontalface_alt.xml")
    print(f"{'config':36s} {'ms/frame':>9s} {'p95 ms':>7s} {'haar 1 face':>12s}")
    for size in ((320, 240), (640, 480), (1280, 720)):
        for markers, distractor in ((False, False), ("green", True)):
            actor = SyntheticActor(*size, markers=markers, distractor=distractor)
            actor.render(0)  # builds the noise bank and ramps
            times = []
            for i in range(args.frames):
                t0 = time.perf_counter()
                actor.render(i)
                times.append((time.perf_counter() - t0) * 1000.0)
            ok = total = 0
            for i in range(0, actor.n_frames, args.haar_step):
                gray = cv2.cvtColor(actor.render(i)[0], cv2.COLOR_BGR2GRAY)
                faces = casc.detectMultiScale(gray, 1.1, 3, minSize=(size[1] // 5, size[1] // 5))
                ok += len(faces) == 1
                total += 1
            name = f"{size[0]}x{size[1]} markers={markers} distractor={distractor}"
            print(f"{name:36s} {np.mean(times):9.2f} {np.percentile(times, 95):7.2f} {ok:5d}/{total:<6d}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
