"""CPU of the tracker while nobody is in front of the camera, and how soon a face that enters is found.

    python bench/bench_idle.py [--size WxH] [--seconds S] [--fps F] [--room CLIP]

A faceless frame makes the face tracker search the whole frame (17-60 ms of CPU on a 640 x 480
room).  After ``FaceConfig.idle_after_s`` without a face that search is idle-gated: it runs when
the scene changed since the last fruitless search, at most every ``idle_min_gap_s``, and anyway
every ``idle_interval_s`` (``docs/tracking.md``, "Face tracker").  This prints, with the gate on
(the defaults) and off (``idle_interval_s`` 0), for three empty scenes:

- ``still``: a still room (the synthetic actor's background, camera noise on every frame; or
  ``--room CLIP``: that clip's first frame with its face box painted over);
- ``flicker``: the same room under light that changes on every other frame (the gate's worst
  case: every allowed search runs);
- the tracking CPU per frame (``time.process_time``, single thread) after the first second
  (the warm-up: ``--seconds`` must be longer), the searches per second, and the share of one
  core this is at ``--fps``;

then the frames until a face that walks in is found (the synthetic actor entering from the
side at 2 face widths per second after ``--seconds`` of empty room).  Not a test: it only
prints numbers.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from server.sources.synthetic import SyntheticActor  # noqa: E402
from server.tracking.config import TrackerConfig  # noqa: E402
from server.tracking.pipeline import Tracker  # noqa: E402

OFF_STAGE = 4000.0  # head_x that puts the synthetic actor out of the frame


def _room_from_clip(path: str, w: int, h: int) -> np.ndarray | None:
    cap = cv2.VideoCapture(path)
    ok, frame = cap.read()
    cap.release()
    if not ok:
        return None
    gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    faces = cv2.CascadeClassifier(cv2.data.haarcascades + "haarcascade_frontalface_alt.xml").detectMultiScale(
        gray, 1.1, 3, minSize=(40, 40))
    for x, y, fw, fh in faces:  # paint the face (and a margin) over with the frame's mean colour
        m = int(0.4 * fw)
        frame[max(0, y - m):y + fh + 2 * m, max(0, x - m):x + fw + m] = frame.reshape(-1, 3).mean(0)
    return cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)


def _noisy(room: np.ndarray, i: int, rng: np.random.Generator, bank: list[np.ndarray]) -> np.ndarray:
    if not bank:
        bank.extend(rng.normal(0.0, 2.0, room.shape).astype(np.int16) for _ in range(8))
    return np.clip(room.astype(np.int16) + bank[i % len(bank)], 0, 255).astype(np.uint8)


def _idle_run(frames: list[np.ndarray], fps: float, seconds: float, gate: bool) -> tuple[float, float]:
    """(tracking CPU ms per frame after the first second, whole-frame searches per second then)."""
    cfg = TrackerConfig() if gate else TrackerConfig(face={"idle_interval_s": 0.0})
    tracker = Tracker(cfg)
    n = int(round(seconds * fps))
    warm = int(round(fps))
    cpu = 0.0
    searches0 = 0
    for i in range(n):
        if i == warm:
            searches0 = tracker.face.full_searches
        c0 = time.process_time()
        tracker.process(frames[i % len(frames)], i / fps)
        if i >= warm:
            cpu += time.process_time() - c0
    span = (n - warm) / fps  # > 0: main() requires frames after the warm-up
    return 1000.0 * cpu / (n - warm), (tracker.face.full_searches - searches0) / span


def _enter_latency(actor: SyntheticActor, fps: float, seconds: float, gate: bool) -> int | None:
    """Frames from the first one that shows the whole face until it is tracked."""
    tracker = Tracker(TrackerConfig() if gate else TrackerConfig(face={"idle_interval_s": 0.0}))
    n = int(round(seconds * fps))
    for i in range(n):
        img, _ = actor.render_params({"head_x": OFF_STAGE}, i)
        tracker.process(img, i / fps)
    w = actor.width
    step = 2.0 * 0.3 * w / fps  # ~2 face widths a second
    first_full: int | None = None
    for k in range(int(3 * fps)):
        hx = -0.3 * w + k * step
        img, truth = actor.render_params({"head_x": hx}, n + k)
        inside = truth.face_box[0] >= 0 and truth.face_box[0] + truth.face_box[2] <= w
        if inside and first_full is None:
            first_full = k
        result = tracker.process(img, (n + k) / fps)
        if result.face is not None and first_full is not None:
            return k - first_full
    return None


def _fail(msg: str) -> int:
    print(f"bench_idle.py: error: {msg}", file=sys.stderr)
    return 2


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="640x480", help="frame size WxH (default 640x480)")
    ap.add_argument("--seconds", type=float, default=6.0, help="length of each empty-room run (default 6)")
    ap.add_argument("--fps", type=float, default=30.0, help="camera rate (default 30)")
    ap.add_argument("--room", help="a video whose first frame, face painted over, is the room")
    args = ap.parse_args(argv)
    try:
        w, h = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        ap.error(f"--size: expected WxH, got {args.size!r}")
    if not (math.isfinite(args.fps) and args.fps > 0) or not math.isfinite(args.seconds):
        return _fail(f"--fps must be > 0 and --seconds finite, got {args.fps:g} and {args.seconds:g}")
    if int(round(args.seconds * args.fps)) <= int(round(args.fps)):
        return _fail(f"--seconds must be more than the 1 s warm-up (at least one measured frame at "
                     f"{args.fps:g} fps), got {args.seconds:g}")
    cv2.setNumThreads(1)
    try:
        actor = SyntheticActor(w, h, args.fps, seed=3)
    except ValueError as exc:
        return _fail(f"--size/--fps: {exc}")
    room: np.ndarray | None = None
    if args.room:
        room = _room_from_clip(args.room, w, h)
        if room is None:
            print(f"--room: cannot read {args.room}", file=sys.stderr)
            return 1
    rng = np.random.default_rng(0)
    bank: list[np.ndarray] = []
    if room is None:
        still = [actor.render_params({"head_x": OFF_STAGE}, i)[0] for i in range(16)]
        flicker = [actor.render_params({"head_x": OFF_STAGE, "light_gain": 0.8 if i % 2 else 1.2}, i)[0]
                   for i in range(16)]
        what = "synthetic room"
    else:
        still = [_noisy(room, i, rng, bank) for i in range(16)]
        flicker = [np.clip(f.astype(np.float32) * (0.8 if i % 2 else 1.2), 0, 255).astype(np.uint8)
                   for i, f in enumerate(still)]
        what = f"room from {Path(args.room).name}"
    print(f"empty scene ({what}), {w}x{h} at {args.fps:g} fps, {args.seconds:g} s a run, single thread")
    print(f"{'scene':8} {'gate':4} {'ms/frame':>9} {'searches/s':>11} {'core at fps':>12}")
    for name, frames in (("still", still), ("flicker", flicker)):
        for gate in (True, False):
            ms, rate = _idle_run(frames, args.fps, args.seconds, gate)
            print(f"{name:8} {'on' if gate else 'off':4} {ms:9.2f} {rate:11.1f} {ms * args.fps / 10.0:11.0f}%")
    for gate in (True, False):
        lat = _enter_latency(actor, args.fps, args.seconds, gate)
        print(f"gate {'on' if gate else 'off'}: a face walking in is tracked "
              + ("never (within 3 s)" if lat is None else f"{lat} frame(s) after its whole face is in view"))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
