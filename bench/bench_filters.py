"""Benchmark of the processing stage and the drawer (prints numbers; not a test).

usage: python bench/bench_filters.py [--frames N]

1. lag and jitter of the memory buffer vs the One-Euro default on a synthetic ramp + noise;
2. per-frame cost of PostProcessor.process (each smoothing) and of draw_annotations at 640x480;
3. when the shared data's reference exists (``$FACERELAY_SHARED/data/reference``, else
   ``../shared/data/reference``): the channel ranges that the reference points give
   (population neutral) - how well the documented channel scalings fit real faces.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from server.tracking.draw import draw_annotations  # noqa: E402
from server.tracking.processing import BufferFilter, OneEuroFilter, PostProcessor, ProcessingConfig  # noqa: E402
from server.tracking.processing.testing import make_face  # noqa: E402
from server.tracking.result import PointObs, TrackResult  # noqa: E402
from _shared import shared_dir  # noqa: E402
from _smoothing import lag_and_jitter  # noqa: E402  (the filter test's own measurement, without pytest)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=3000, metavar="N",
                    help="frames timed per smoothing (the drawer: at most 1000; default 3000)")
    a = ap.parse_args()
    if a.frames < 1:
        print(f"--frames: must be >= 1, got {a.frames}", file=sys.stderr)
        return 2

    cfg = ProcessingConfig()
    print("== lag (ms) / jitter (output std / input std) on a ramp, 30 fps +-20% dt, noise 0.01 face width ==")
    for speed in (0.25, 0.5, 1.0, 2.0):
        b = lag_and_jitter(lambda: BufferFilter(1, cfg.buffer_size), speed_fw=speed)
        o = lag_and_jitter(lambda: OneEuroFilter(1, cfg.min_cutoff, cfg.beta, cfg.d_cutoff), speed_fw=speed)
        print(f"speed {speed:4.2f} fw/s  buffer N={cfg.buffer_size}: {b[0] * 1000:5.1f} ms / {b[1]:.2f}"
              f"   one_euro: {o[0] * 1000:5.1f} ms / {o[1]:.2f}")

    rng = np.random.default_rng(0)
    raws = [make_face(t=i / 30, mouth_open=0.3 * (1 + np.sin(i / 10)), gaze=0.2 * np.sin(i / 7)) for i in range(200)]
    for r in raws:
        for p in r.points.values():
            p.x += rng.normal(0, 1.0)
            p.y += rng.normal(0, 1.0)
    print("\n== cost per frame ==")
    for smoothing in ("one_euro", "buffer", "none"):
        pp = PostProcessor(ProcessingConfig(smoothing=smoothing))
        times = []
        for i in range(a.frames):
            r = raws[i % len(raws)]
            r.t = i / 30
            t0 = time.perf_counter()
            pp.process(r)
            times.append(time.perf_counter() - t0)
        ms = np.array(times) * 1000
        print(f"process ({smoothing:8s}): mean {ms.mean():.3f} ms  p99 {np.percentile(ms, 99):.3f} ms")
    out = PostProcessor().process(raws[5])
    img = np.zeros((480, 640, 3), np.uint8)
    times = []
    for _ in range(min(a.frames, 1000)):
        t0 = time.perf_counter()
        draw_annotations(img, out)
        times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1000
    print(f"draw_annotations 640x480: mean {ms.mean():.3f} ms  p99 {np.percentile(ms, 99):.3f} ms")

    ref = shared_dir() / "data" / "reference"
    if ref.is_dir():
        print("\n== channels of the reference points (population neutral, smoothing none): p5 / median / p95 ==")
        rows: dict[str, list[float]] = {}
        for path in sorted(ref.glob("*.json")):
            d = json.loads(path.read_text())
            pp = PostProcessor(ProcessingConfig(smoothing="none"))
            for fr in d["frames"]:
                raw = TrackResult(t=fr["t"], width=d["width"], height=d["height"],
                                  face=tuple(fr["face"]) if fr["face"] else None,
                                  points={k: PointObs(*v) for k, v in fr["points"].items()})
                for k, v in pp.process(raw).channels.items():
                    if v is not None:
                        rows.setdefault(k, []).append(v)
        for k, v in rows.items():
            q = np.percentile(v, [5, 50, 95])
            print(f"{k:13s} {q[0]:+7.3f} {q[1]:+7.3f} {q[2]:+7.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
