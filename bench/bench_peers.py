"""What the issue's yardsticks cost on *this* machine: MediaPipe FaceMesh and full-frame Haar.

    python -m venv /tmp/mp && /tmp/mp/bin/pip install "mediapipe==0.10.14"
    /tmp/mp/bin/python bench/bench_peers.py [--no-mediapipe] [--haar-every N] [CLIPS...]
                             (default: data/clips/*.mp4 in $FACERELAY_SHARED, else ../shared)

Issue #3 gives its speed target (>= 250 fps) next to figures "on these machines": MediaPipe
FaceMesh ~120 fps, full-frame Haar alone ~59 fps.  Machines differ, so this benchmark measures
those yardsticks here, on the same clips, with decode included, pinned to one CPU core
(``os.sched_setaffinity``: MediaPipe runs its own threads, which the pin confines to one core,
so its number is one core's worth like ``bench_tracking.py``'s).  Compare its fps with
``python bench/bench_tracking.py`` run in the same minute (the machine is shared).

MediaPipe is not a FaceRelay dependency: it brings its own OpenCV build (with GUI) and
protobuf, so install it in a separate venv as above.  0.10.14 is the last release whose wheel
still ships the legacy ``mediapipe.solutions.face_mesh`` graph with its models inside (the 1.x
releases need a ``.task`` model file downloaded from Google's storage).  Without it the
MediaPipe part is skipped with a message and the Haar part still runs.

The FaceMesh *accuracy* is not scored here: the reference tracks in ``../shared/data/reference``
come from MediaPipe FaceMesh itself.  Not a test: it only prints numbers.
"""

from __future__ import annotations

import argparse
import glob
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))

from _shared import WHERE, shared_dir  # noqa: E402

DEFAULT_CLIPS = str(shared_dir() / "data" / "clips" / "*.mp4")

#: full-frame Haar settings timed: OpenCV's defaults, then two cheaper common choices
HAAR_SETTINGS = [("defaults (scale 1.1, min 0 px)", 1.1, 0), ("scale 1.1, min 30 px", 1.1, 30),
                 ("scale 1.2, min 60 px", 1.2, 60)]


def pin_one_core() -> str:
    """Pin this process (and the threads it starts later) to one CPU core; say which."""
    if not hasattr(os, "sched_setaffinity"):
        return "not pinned (no sched_setaffinity on this OS)"
    cpu = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    return f"pinned to CPU {cpu}"


def frames(clips: list[str]) -> Iterator[tuple[np.ndarray, float]]:
    """Decoded frames of every clip, each with its decode CPU time (ms)."""
    for path in clips:
        # one decoder thread, as in bench_tracking.py (FFmpeg's default threads cost more CPU)
        cap = cv2.VideoCapture(path, cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1])
        if not cap.isOpened():
            raise SystemExit(f"cannot open {path}")
        try:
            while True:
                t0 = time.process_time()
                ok, frame = cap.read()
                dt = (time.process_time() - t0) * 1000
                if not ok:
                    break
                yield frame, dt
        finally:
            cap.release()


def report(label: str, decode_ms: list[float], work_ms: list[float], wall_s: float) -> None:
    n = len(work_ms)
    total = np.add(decode_ms, work_ms)
    cpu = float(total.sum()) / 1000
    print(f"{label}: {n} frames, CPU {n / cpu:.0f} fps ({total.mean():.2f} ms/frame: decode "
          f"{np.mean(decode_ms):.2f}, model {np.mean(work_ms):.2f}), wall {n / wall_s:.0f} fps, "
          f"p99 {np.percentile(total, 99):.1f} ms")


def bench_mediapipe(clips: list[str]) -> None:
    try:
        from mediapipe.python.solutions import face_mesh  # type: ignore[import-not-found]
    except ImportError as exc:
        print(f"MediaPipe FaceMesh: skipped ({exc}); install it in a separate venv: "
              'pip install "mediapipe==0.10.14"')
        return
    for refine in (False, True):
        mesh = face_mesh.FaceMesh(static_image_mode=False, max_num_faces=1, refine_landmarks=refine)
        decode, work = [], []
        found = 0
        w0 = time.perf_counter()
        try:
            for frame, dt in frames(clips):
                t0 = time.process_time()
                res = mesh.process(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
                work.append((time.process_time() - t0) * 1000)
                decode.append(dt)
                found += res.multi_face_landmarks is not None
        finally:
            mesh.close()
        label = "MediaPipe FaceMesh" + (" (refine_landmarks: iris)" if refine else "")
        report(label, decode, work, time.perf_counter() - w0)
        print(f"  face found on {found / max(len(work), 1):.3f} of the frames")


def bench_haar(clips: list[str], every: int) -> None:
    cascade = cv2.CascadeClassifier(os.path.join(cv2.data.haarcascades, "haarcascade_frontalface_alt.xml"))
    grays = [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for i, (f, _) in enumerate(frames(clips)) if i % every == 0]
    sizes: dict[str, int] = {}
    for g in grays:
        key = f"{g.shape[1]}x{g.shape[0]}"
        sizes[key] = sizes.get(key, 0) + 1
    # one size: "512x512"; a mixed set: every size with its frame count
    size = next(iter(sizes)) if len(sizes) == 1 else "/".join(f"{k} ({n})" for k, n in sorted(sizes.items()))
    for label, scale, min_px in HAAR_SETTINGS:
        ms = []
        for g in grays:
            t0 = time.process_time()
            cascade.detectMultiScale(g, scaleFactor=scale, minNeighbors=3, minSize=(min_px, min_px))
            ms.append((time.process_time() - t0) * 1000)
        print(f"full-frame Haar {size}, {label}: {np.mean(ms):.1f} ms/frame "
              f"({1000 / np.mean(ms):.0f} fps, detection alone, {len(ms)} frames)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("clips", nargs="*", help=f"video files (default: data/clips/*.mp4 in {WHERE})")
    ap.add_argument("--no-mediapipe", action="store_true", help="time full-frame Haar only")
    ap.add_argument("--haar-every", type=int, default=10, metavar="N",
                    help="time Haar on every N-th frame (it is slow; default 10)")
    args = ap.parse_args(argv)
    if args.haar_every < 1:
        print(f"bench_peers.py: error: --haar-every must be >= 1, got {args.haar_every}", file=sys.stderr)
        return 2
    clips = args.clips or sorted(glob.glob(DEFAULT_CLIPS))
    if not clips:
        print(f"no clips found (looked for {DEFAULT_CLIPS}; set FACERELAY_SHARED)", file=sys.stderr)
        return 1
    cv2.setNumThreads(1)
    print(f"{len(clips)} clips, OpenCV {cv2.__version__}, {pin_one_core()}")
    if not args.no_mediapipe:
        bench_mediapipe(clips)
    bench_haar(clips, args.haar_every)
    return 0


if __name__ == "__main__":
    sys.exit(main())
