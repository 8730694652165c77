"""Tracking speed benchmark: single thread, decode included, on the development clips.

    python bench/bench_tracking.py [--config JSON] [--lookahead N] [--rotate DEG] [CLIPS...]
                      (default: data/clips/*.mp4 in $FACERELAY_SHARED, else ../shared)

``--config`` takes extra TrackerConfig fields, e.g. ``'{"face": {"haar_every": 2}}'``, to time a
configuration without a code change.  ``--lookahead N`` times the live server's ``--lookahead N``
(``server.tracking.lookahead.LookaheadTracker``: N + 1 more post-processings a frame, in the
"processing" stage; the held-back frames' flush at each clip's end counts as tracking).
``--rotate DEG`` turns every decoded frame by DEG degrees (counter-clockwise) first, to time a
tilted head (the tracker's upright frame, ``server/tracking/upright.py``); the turn itself is
timed neither as decode nor as tracking.

Prints fps overall (wall and CPU time), ms per frame per stage, and the 50th/99th-percentile
frame time (decode + tracking; re-detection spikes count).  The machine is shared: the CPU
time (``time.process_time``, this process only) is the number to compare between runs; the
wall-clock one includes waiting for the other processes.  The per-stage CPU split times each
stage's entry point with ``time.thread_time`` (the pipeline's own ``timings`` are wall clock,
what a client sees); "glue" is the tracking CPU outside those stages (grey conversion, ROI
selection, result assembly).  Not a test: it only prints numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from _shared import WHERE, shared_dir  # noqa: E402
from robustness.transforms import rotation_matrix  # noqa: E402
from server.tracking.config import TrackerConfig  # noqa: E402
from server.tracking.lookahead import MAX_LOOKAHEAD, LookaheadTracker  # noqa: E402
from server.tracking.pipeline import Tracker  # noqa: E402

STAGES = {"face": ("face", "update"), "pupils": ("pupils", "detect_pair"), "corners": ("corners", "update"),
          "lids": ("lids", "measure"), "brows": ("brows", "detect"), "mouth": ("mouth", "detect"), "processing": ("post", "process")}


def _timed(tracker: Tracker, cpu: dict[str, float]) -> None:
    """Wrap each stage's entry point (on its class: some use slots) to add its thread CPU ms to ``cpu``."""
    for name, (attr, meth) in STAGES.items():
        obj = getattr(tracker, attr, None)
        cls = type(obj)
        fn = getattr(cls, meth, None)
        if obj is None or fn is None or getattr(fn, "_bench_timed", False):
            continue

        def wrapped(*a, _fn=fn, _name=name, **k):  # type: ignore[no-untyped-def]
            c0 = time.thread_time()
            try:
                return _fn(*a, **k)
            finally:
                cpu[_name] = cpu.get(_name, 0.0) + (time.thread_time() - c0) * 1000

        wrapped._bench_timed = True  # type: ignore[attr-defined]
        setattr(cls, meth, wrapped)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", metavar="JSON", default="{}",
                    help="extra TrackerConfig fields as a JSON object, e.g. '{\"face\": {\"haar_every\": 2}}'")
    ap.add_argument("--lookahead", type=int, default=0, metavar="N",
                    help=f"time the live server's --lookahead N (1-{MAX_LOOKAHEAD}; default 0: none)")
    ap.add_argument("--rotate", type=float, default=0.0, metavar="DEG",
                    help="turn every frame by DEG degrees first (a tilted head; the turn is not timed)")
    ap.add_argument("clips", nargs="*", type=Path, help=f"video files (default: data/clips/*.mp4 in {WHERE})")
    args = ap.parse_args(argv)
    if not 0 <= args.lookahead <= MAX_LOOKAHEAD:
        print(f"--lookahead: 0..{MAX_LOOKAHEAD} frames", file=sys.stderr)
        return 2
    cv2.setNumThreads(1)
    try:
        config = json.loads(args.config)
        TrackerConfig(**config)
    except (ValueError, TypeError) as exc:  # bad JSON, not an object, or unknown/invalid fields
        print(f"--config: not a valid TrackerConfig JSON object: {exc}", file=sys.stderr)
        return 2
    clips = args.clips or sorted((shared_dir() / "data" / "clips").glob("*.mp4"))
    if not clips:
        print(f"no clips found in {shared_dir() / 'data' / 'clips'} (pass video files, set FACERELAY_SHARED, "
              "or keep ../shared/data/clips next to the repo)", file=sys.stderr)
        return 1
    frame_ms: list[float] = []
    stages: dict[str, float] = {}
    decode_ms = 0.0
    cpu_decode = cpu_track = 0.0
    frame_cpu: list[float] = []
    stage_cpu: dict[str, float] = {}
    for clip in clips:
        # one decoder thread too (FFmpeg's own frame threads are not cv2.setNumThreads')
        cap = cv2.VideoCapture(str(clip), cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1])
        if not cap.isOpened():
            print(f"{clip}: cannot open", file=sys.stderr)
            continue
        fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
        tracker = Tracker(TrackerConfig(**config))
        _timed(tracker, stage_cpu)
        ahead = LookaheadTracker(tracker, args.lookahead) if args.lookahead else None
        i = 0
        while True:
            c0, t0 = time.process_time(), time.perf_counter()
            ok, frame = cap.read()
            c1, t1 = time.process_time(), time.perf_counter()
            if not ok:
                break
            if args.rotate:
                fh, fw = frame.shape[:2]  # (as the robustness bench's rot rows turn their frames)
                frame = cv2.warpAffine(frame, rotation_matrix(fw, fh, args.rotate), (fw, fh),
                                       flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                c_rot, t_rot = time.process_time() - c1, time.perf_counter() - t1
                c0, t0 = c0 + c_rot, t0 + t_rot  # the turn is neither decode nor tracking
                c1, t1 = c1 + c_rot, t1 + t_rot
            if ahead is None:
                results = [tracker.process(frame, i / fps)]
            else:
                results = [r for _, r in ahead.push(i, frame, i / fps)]
            c2, t2 = time.process_time(), time.perf_counter()
            decode_ms += (t1 - t0) * 1000
            frame_ms.append((t2 - t0) * 1000)
            frame_cpu.append((c2 - c0) * 1000)
            cpu_decode += (c1 - c0) * 1000
            cpu_track += (c2 - c1) * 1000
            for r in results:
                for k, v in r.timings.items():
                    stages[k] = stages.get(k, 0.0) + v
            i += 1
        if ahead is not None:
            c1 = time.process_time()
            for _, r in ahead.flush():
                for k, v in r.timings.items():
                    stages[k] = stages.get(k, 0.0) + v
            cpu_track += (time.process_time() - c1) * 1000
        cap.release()
    n = len(frame_ms)
    if not n:
        print("no frame could be decoded", file=sys.stderr)
        return 1
    total = sum(frame_ms)
    print(f"{n} frames from {len(clips)} clips, single thread, decode included"
          + (f", config {json.dumps(config, separators=(',', ':'))}" if config else "")
          + (f", look-ahead {args.lookahead} frames" if args.lookahead else "")
          + (f", every frame turned {args.rotate:g} deg" if args.rotate else ""))
    print(f"overall: {1000 * n / total:.0f} fps ({total / n:.2f} ms/frame)")
    cpu = cpu_decode + cpu_track
    print(f"CPU time: {1000 * n / cpu:.0f} fps ({cpu / n:.2f} ms/frame: decode {cpu_decode / n:.2f}, "
          f"tracking {cpu_track / n:.2f})  [target: >= 250 fps = <= 4.00 ms/frame]")
    print(f"frame time p50 {np.percentile(frame_ms, 50):.2f} ms, p99 {np.percentile(frame_ms, 99):.2f} ms, "
          f"max {max(frame_ms):.2f} ms (wall); CPU p50 {np.percentile(frame_cpu, 50):.2f} ms, "
          f"p99 {np.percentile(frame_cpu, 99):.2f} ms")
    split = {"decode": decode_ms, **stages}
    print("per stage (wall ms/frame): " + ", ".join(f"{k} {v / n:.3f}" for k, v in split.items()))
    other = total - sum(split.values())
    print(f"  (other: grey conversion, ROI selection, result assembly: {other / n:.3f})")
    glue = cpu_track - sum(stage_cpu.values())
    print("per stage (CPU ms/frame): " + ", ".join(f"{k} {v / n:.3f}" for k, v in
                                                  {"decode": cpu_decode, **stage_cpu, "glue": glue}.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
