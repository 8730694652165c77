"""A face that leans out of the frame: accuracy while the face's box passes the image's edge.

    python bench/bench_edge.py [--shift FRAC] [--ramp-s S] [--clips lp_d0,lp_d12]

Each development clip is moved right, frame by frame, from 0 to ``--shift`` (default 0.4) of
its width over its first ``--ramp-s`` (2 s) seconds, then held there: the actor leans out of
the camera's view, and on most clips the face's box ends up past the right edge.  The moved
frames are tracked (marker-less, causal ``Tracker.process``, as live) and scored against the
moved references: the share of reference face frames with a face, the NME per feature group
over the points whose reference is still inside the frame (error / reference IPD), and how
many reported points have their reference outside the frame (nobody can be right there, so
they are not scored).  ``face past edge`` counts the frames whose face the tracker found only
by its search past the frame's edge (``server.tracking.face.EDGE_PAD``).  Not a test: it only
prints numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from _shared import WHERE, shared_dir  # noqa: E402
from server.tracking.pipeline import Tracker  # noqa: E402

GROUPS = {"pupils": ("pupil_",), "brows": ("brow_",), "mouth": ("mouth_l", "mouth_r", "mouth_top", "mouth_bottom")}


def group_of(name: str) -> str | None:
    for g, prefixes in GROUPS.items():
        if any(name.startswith(p) for p in prefixes):
            return g
    return None


def run_clip(video: Path, ref_path: Path, shift: float, ramp_s: float) -> dict:
    ref = {f["i"]: f for f in json.loads(ref_path.read_text())["frames"]}
    cap = cv2.VideoCapture(str(video))
    fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
    tracker = Tracker()
    errs: dict[str, list[float]] = {g: [] for g in GROUPS}
    faces = frames = outside = 0
    i = -1
    while True:
        ok, frame = cap.read()
        i += 1
        if not ok:
            break
        h, w = frame.shape[:2]
        dx = shift * w * min(1.0, i / (ramp_s * fps))
        moved = cv2.warpAffine(frame, np.float32([[1, 0, dx], [0, 1, 0]]), (w, h))
        result = tracker.process(moved, i / fps)
        f = ref.get(i)
        if not f or f["face"] is None:
            continue
        frames += 1
        faces += result.face is not None
        rp = f["points"]
        ipd = float(np.hypot(rp["pupil_l"][0] - rp["pupil_r"][0], rp["pupil_l"][1] - rp["pupil_r"][1]))
        for name, p in result.points.items():
            g = group_of(name)
            if g is None or not rp.get(name):
                continue
            tx, ty = rp[name][0] + dx, rp[name][1]
            if not (0.0 <= tx < w):
                outside += 1
                continue
            errs[g].append(float(np.hypot(p.x - tx, p.y - ty)) / ipd)
    cap.release()
    return {"frames": frames, "faces": faces, "outside": outside, "past_edge": tracker.face.past_edge,
            "nme": {g: (float(np.mean(v)) if v else None) for g, v in errs.items()}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shift", type=float, default=0.4, help="final shift, a share of the frame width (default 0.4)")
    ap.add_argument("--ramp-s", type=float, default=2.0, help="seconds to reach it (default 2)")
    ap.add_argument("--clips", default="", help=f"comma list of clip names (default: every clip in {WHERE}/data/clips)")
    args = ap.parse_args(argv)
    data = shared_dir() / "data"
    videos = sorted((data / "clips").glob("*.mp4"))
    if args.clips:
        want = set(args.clips.split(","))
        videos = [v for v in videos if v.stem in want]
    if not videos:
        print(f"no clips found in {data / 'clips'} ({WHERE})", file=sys.stderr)
        return 1
    cv2.setNumThreads(1)
    print(f"shift to {args.shift:.2f} of the width over {args.ramp_s:g} s, marker-less, causal")
    print(f"{'clip':8} {'det':>6} {'pupils':>7} {'brows':>7} {'mouth':>7} {'ref outside':>12} {'face past edge':>15}")
    for v in videos:
        r = run_clip(v, data / "reference" / f"{v.stem}.json", args.shift, args.ramp_s)
        nme = " ".join(f"{r['nme'][g]:7.3f}" if r["nme"][g] is not None else f"{'n/a':>7}" for g in GROUPS)
        print(f"{v.stem:8} {r['faces'] / max(r['frames'], 1):6.3f} {nme} {r['outside']:12d} {r['past_edge']:15d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
