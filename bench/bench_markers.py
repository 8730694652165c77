"""Colour-marker mode: accuracy on the painted-marker clips and per-frame cost.

    python bench/bench_markers.py accuracy --out /tmp/markers_pred [--pupils none|simple|reference]
    python ../shared/eval/score.py --pred /tmp/markers_pred
    python bench/bench_markers.py speed [--frames 400] [--repeat 3]
    python bench/bench_markers.py modes [--rounds 3] [CLIPS...]

(every subcommand also takes ``--profile NAME|FILE``, default blue).  The clips are
``data/clips_markers/*_markers.mp4`` in the shared folder (``$FACERELAY_SHARED``, else ``../shared``).
``speed --frames N`` is the TOTAL number of frames, split evenly over the clips (N // clips from
each, so at least one per clip); each is timed ``--repeat`` times, as is and letterboxed to 640x480.

``modes`` runs the real pipeline (``server.tracking.pipeline.Tracker``, single thread, decoded
frames held in memory) on the same clips in BOTH modes, interleaved, and prints per-stage CPU
ms/frame (``time.process_time`` around each stage's call, this process only; the machine is
shared, so CPU time is the number to compare): marker mode's "markers" stage against
marker-less mode's "brows" + "mouth", and the whole frame.  In marker mode the face stage
also runs the markers' follow() on face-detector misses; that share is printed separately.

``accuracy`` writes one ``<clip>_markers.jsonl`` per clip in the scorer's format.  The face box
comes from the Haar cascade haarcascade_frontalface_alt.xml (full-frame detection, the box
closest to the last one, held through misses) -- a stand-in for the pipeline's face tracker.
Pupils (needed by the scorer's brow signal and as the detector's eye line):
``simple`` = a small dark-blob pupil finder below the brow markers (this script's own, a
stand-in for the pipeline's pupil detector), ``reference`` = the reference pupils (diagnostic
only, NOT a valid result), ``none`` = no pupils (brows/mouth NME still scored).
"""

from __future__ import annotations

import argparse
import glob
import json
import logging
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from _shared import shared_dir  # noqa: E402
from server.tracking.markers import MarkerTracker, ProfileError, load_profile  # noqa: E402
from server.tracking.config import TrackerConfig  # noqa: E402
from server.tracking.pipeline import Tracker  # noqa: E402
from server.tracking.result import PointObs  # noqa: E402

SHARED = shared_dir()
CASCADE = os.path.join(cv2.data.haarcascades, "haarcascade_frontalface_alt.xml")


class HaarFace:
    """Full-frame Haar detection; keeps the detection nearest the last box; holds through misses."""

    def __init__(self, hold: int = 15) -> None:
        self.casc = cv2.CascadeClassifier(CASCADE)
        self.last: tuple[float, float, float, float] | None = None
        self.missed = 0
        self.hold = hold

    def __call__(self, frame: np.ndarray) -> tuple[float, float, float, float] | None:
        gray = cv2.equalizeHist(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
        side = min(frame.shape[:2])
        found = self.casc.detectMultiScale(gray, 1.1, 3, minSize=(side // 5, side // 5))
        if len(found):
            if self.last is None:
                box = max(found, key=lambda r: r[2] * r[3])
            else:
                lx, ly, lw, lh = self.last
                # a tracker's continuity: only a box of similar size near the last one
                near = [r for r in found if 0.7 < r[2] / lw < 1.4
                        and abs(r[0] + r[2] / 2 - lx - lw / 2) < 0.5 * lw
                        and abs(r[1] + r[3] / 2 - ly - lh / 2) < 0.5 * lh]
                if not near:
                    return self._miss()
                box = min(near, key=lambda r: abs(r[0] + r[2] / 2 - lx - lw / 2)
                          + abs(r[1] + r[3] / 2 - ly - lh / 2) + abs(r[2] - lw))
            self.last = tuple(float(v) for v in box)
            self.missed = 0
            return self.last
        return self._miss()

    def _miss(self) -> tuple[float, float, float, float] | None:
        self.missed += 1
        if self.missed > self.hold:
            self.last = None
        return self.last


def simple_pupils(frame: np.ndarray, points: dict[str, PointObs], box) -> dict[str, PointObs]:
    """Darkest-blob pupil per eye, searched below that side's brow markers (stand-in detector)."""
    gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    out: dict[str, PointObs] = {}
    fw = box[2]
    for side in ("l", "r"):
        bs = [points[f"brow_{side}_{k}"] for k in ("inner", "mid", "outer") if f"brow_{side}_{k}" in points]
        if len(bs) < 2:
            continue
        xs = [p.x for p in bs]
        ymid = float(np.mean([p.y for p in bs]))
        x0, x1 = int(min(xs)), int(max(xs))
        y0, y1 = int(ymid + 0.04 * fw), int(ymid + 0.16 * fw)
        x0, y0 = max(0, x0), max(0, y0)
        patch = gray[y0:y1, x0:x1]
        if patch.size < 20:
            continue
        blur = cv2.GaussianBlur(patch, (0, 0), max(1.0, 0.008 * fw))
        thr = np.percentile(blur, 4)
        ys, xs_ = np.nonzero(blur <= thr)
        wts = (thr - blur[ys, xs_] + 1.0).astype(np.float64)
        out[f"pupil_{side}"] = PointObs(x0 + float((xs_ * wts).sum() / wts.sum()),
                                        y0 + float((ys * wts).sum() / wts.sum()), 0.5, True)
    return out


def _fail(msg: str, code: int) -> int:
    print(f"bench_markers.py: error: {msg}", file=sys.stderr)
    return code


def _marker_clips() -> list[str]:
    return sorted(glob.glob(str(SHARED / "data" / "clips_markers" / "*_markers.mp4")))


NO_CLIPS = f"no clips found ({SHARED / 'data' / 'clips_markers'}/*_markers.mp4; set FACERELAY_SHARED)"


def accuracy(args: argparse.Namespace) -> int:
    out = Path(args.out)
    clips = _marker_clips()
    if not clips:
        return _fail(NO_CLIPS, 1)
    refs = {c: SHARED / "data" / "reference" / f"{Path(c).stem[:-len('_markers')]}.json" for c in clips}
    missing = [str(r) for r in refs.values() if not r.is_file()]
    if missing:
        return _fail(f"reference not found: {', '.join(missing)}", 1)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return _fail(f"--out: cannot create {out}: {exc.strerror or exc}", 2)
    for clip in clips:
        stem = Path(clip).stem
        ref = json.load(open(refs[clip]))
        ref_frames = {f["i"]: f for f in ref["frames"]}
        cap = cv2.VideoCapture(clip)
        fps = cap.get(cv2.CAP_PROP_FPS) or 25.0
        face = HaarFace()
        tracker = MarkerTracker(load_profile(args.profile))
        pupils: dict[str, PointObs] | None = None
        states: dict[str, int] = {}
        rows = []
        i = 0
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            box = face(frame)
            if args.pupils == "reference" and i in ref_frames:
                rp = ref_frames[i]["points"]
                pupils = {k: PointObs(*rp[k]) for k in ("pupil_l", "pupil_r")}
            det = tracker.detect(frame, box, None, pupils if args.pupils != "none" else None)
            if args.pupils == "simple" and box is not None:
                pupils = simple_pupils(frame, det.points, box) or None
            states[det.state] = states.get(det.state, 0) + 1
            pts = {n: [round(p.x, 2), round(p.y, 2)] for n, p in det.points.items()}
            if pupils and args.pupils != "none":
                pts.update({n: [round(p.x, 2), round(p.y, 2)] for n, p in pupils.items()})
            rows.append({"frame": i, "t": round(i / fps, 4), "face": list(box) if box else None, "points": pts})
            i += 1
        try:
            with open(out / f"{stem}.jsonl", "w") as fh:
                for r in rows:
                    fh.write(json.dumps(r, separators=(",", ":")) + "\n")
        except OSError as exc:
            return _fail(f"--out: cannot write {out / f'{stem}.jsonl'}: {exc.strerror or exc}", 2)
        print(f"{stem}: {i} frames, states {states}")
    return 0


def speed(args: argparse.Namespace) -> int:
    cv2.setNumThreads(1)
    clips = _marker_clips()
    if not clips:
        return _fail(NO_CLIPS, 1)
    if args.frames < len(clips):
        return _fail(f"--frames {args.frames}: the total is split over the {len(clips)} clips, "
                     f"so it must be >= {len(clips)}", 2)
    face = HaarFace()
    frames, boxes = [], []
    for clip in clips:
        cap = cv2.VideoCapture(clip)
        face.last = None
        for _ in range(args.frames // len(clips)):
            ok, frame = cap.read()
            if not ok:
                break
            frames.append(frame)
            boxes.append(face(frame))
    if not frames:
        return _fail("no frame could be decoded from the clips", 1)
    # also at 640x480 (the webcam size): the same frames letterboxed
    results = {}
    for label, fr, bx in (("clips", frames, boxes),
                          ("640x480", [cv2.copyMakeBorder(f, 0, max(0, 480 - f.shape[0]), 0, 640 - f.shape[1],
                                                          cv2.BORDER_CONSTANT) for f in frames], boxes)):
        tracker = MarkerTracker(load_profile(args.profile))
        ms = []
        for _ in range(args.repeat):
            tracker.reset()
            for f, b in zip(fr, bx):
                t0 = time.perf_counter()
                tracker.detect(f, b)
                ms.append((time.perf_counter() - t0) * 1e3)
        a = np.array(ms)
        results[label] = a
        print(f"{label:8s} marker detect: mean {a.mean():.3f} ms  p50 {np.percentile(a, 50):.3f}  "
              f"p99 {np.percentile(a, 99):.3f}  max {a.max():.3f}  ({len(a)} calls, 1 thread)")
    return 0


class _CpuTimer:
    """Accumulates CPU ms of calls to wrapped callables, per stage label."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}
        self.depth = 0

    def wrap(self, obj: object, attr: str, label: str) -> None:
        fn = getattr(obj, attr)
        if not hasattr(obj, "__dict__"):  # pragma: no cover - a slots object cannot be wrapped
            print(f"(cannot time {label}: {type(obj).__name__} has __slots__)", file=sys.stderr)
            return

        def timed(*a, **k):
            c0 = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                self.ms[label] = self.ms.get(label, 0.0) + (time.process_time() - c0) * 1e3

        setattr(obj, attr, timed)


def _instrument(tracker: Tracker) -> _CpuTimer:
    t = _CpuTimer()
    t.wrap(tracker.face, "update", "face")
    t.wrap(tracker.pupils, "detect_pair", "pupils")
    t.wrap(tracker.brows, "detect", "brows")
    t.wrap(tracker.mouth, "detect", "mouth")
    if tracker.post is not None:
        t.wrap(tracker.post, "process", "processing")
    if tracker._markers is not None:  # noqa: SLF001 - bench instrumentation
        t.wrap(tracker._markers, "detect", "markers")  # noqa: SLF001
        t.wrap(tracker._markers.tracker, "follow", "face(marker follow)")  # noqa: SLF001
    return t


def modes(args: argparse.Namespace) -> int:
    cv2.setNumThreads(1)
    clips = args.clips or _marker_clips()
    if not clips:
        return _fail(NO_CLIPS, 1)
    decoded = []
    for clip in clips:
        if not Path(clip).is_file():
            return _fail(f"no such file: {clip}", 1)
    for clip in clips:
        cap = cv2.VideoCapture(str(clip), cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1])
        fps = cap.get(cv2.CAP_PROP_FPS) or 25.0
        frames = []
        while True:
            ok, f = cap.read()
            if not ok:
                break
            frames.append(f)
        cap.release()
        if not frames:
            return _fail(f"cannot read {clip} (missing, or not a video)", 1)
        decoded.append((fps, frames))
    n = sum(len(fr) for _, fr in decoded)
    per_mode: dict[str, list[dict[str, float]]] = {"markers": [], "markerless": []}
    frame_cpu: dict[str, list[float]] = {"markers": [], "markerless": []}
    for _ in range(args.rounds):
        for mode in ("markers", "markerless"):     # interleaved: both see the same machine load
            total: dict[str, float] = {}
            frame_ms: list[float] = []
            for fps, frames in decoded:
                tracker = Tracker(TrackerConfig(mode=mode, markers=args.profile))
                timer = _instrument(tracker)
                for i, f in enumerate(frames):
                    c0 = time.process_time()
                    tracker.process(f, i / fps)
                    frame_ms.append((time.process_time() - c0) * 1e3)
                for k, v in timer.ms.items():
                    total[k] = total.get(k, 0.0) + v
            total["frame"] = sum(frame_ms)
            per_mode[mode].append({k: v / n for k, v in total.items()})
            frame_cpu[mode].extend(frame_ms)
    print(f"{n} frames from {len(clips)} clips x {args.rounds} rounds, single thread, decode excluded; "
          f"CPU ms/frame (median over rounds)")
    med = {m: {k: float(np.median([r.get(k, 0.0) for r in rs])) for k in rs[0]} for m, rs in per_mode.items()}
    for mode in ("markerless", "markers"):
        st = med[mode]
        parts = ", ".join(f"{k} {v:.3f}" for k, v in st.items() if k != "frame")
        fc = np.array(frame_cpu[mode])
        print(f"  {mode:10s}: frame {st['frame']:.3f} (p50 {np.percentile(fc, 50):.3f}, p99 "
              f"{np.percentile(fc, 99):.3f})  |  {parts}")
    ml = med["markerless"].get("brows", 0.0) + med["markerless"].get("mouth", 0.0)
    mk = med["markers"].get("markers", 0.0)
    fol = med["markers"].get("face(marker follow)", 0.0)
    print(f"issue 4: marker stage {mk:.3f} ms (+ follow {fol:.3f} in the face stage) vs marker-less "
          f"brows + mouth {ml:.3f} ms  ->  {'OK' if mk + fol <= ml else 'marker mode DEARER'} "
          f"(frame: markers {med['markers']['frame']:.3f} vs markerless {med['markerless']['frame']:.3f})")
    return 0


def main() -> int:
    logging.basicConfig(level=logging.WARNING)
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    prof = "marker profile: a preset name or a profile file (default blue)"
    a = sub.add_parser("accuracy", help="write one <clip>_markers.jsonl per clip for the scorer")
    a.add_argument("--out", default="/tmp/markers_pred", help="folder for the predictions (default /tmp/markers_pred)")
    a.add_argument("--profile", default="blue", help=prof)
    a.add_argument("--pupils", choices=("none", "simple", "reference"), default="simple",
                   help="pupil source (default simple; reference is diagnostic only)")
    s = sub.add_parser("speed", help="time MarkerTracker.detect per frame")
    s.add_argument("--profile", default="blue", help=prof)
    s.add_argument("--frames", type=int, default=400, metavar="N",
                   help="frames in total, split evenly over the clips (default 400)")
    s.add_argument("--repeat", type=int, default=3, metavar="K", help="passes over the frames (default 3)")
    m = sub.add_parser("modes", help="per-stage CPU of the pipeline in both modes")
    m.add_argument("--profile", default="blue", help=prof)
    m.add_argument("--rounds", type=int, default=3, metavar="K", help="interleaved rounds (default 3)")
    m.add_argument("clips", nargs="*",
                   help="marker clips (default: data/clips_markers/*_markers.mp4 in $FACERELAY_SHARED or ../shared)")
    args = p.parse_args()
    for name, low in (("frames", 1), ("repeat", 1), ("rounds", 1)):
        if getattr(args, name, low) < low:
            return _fail(f"--{name} must be >= {low}, got {getattr(args, name)}", 2)
    try:
        load_profile(args.profile)
    except ProfileError as exc:
        return _fail(f"--profile: {exc}", 2)
    return {"accuracy": accuracy, "speed": speed, "modes": modes}[args.cmd](args)


if __name__ == "__main__":
    raise SystemExit(main())
