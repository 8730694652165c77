"""Blink-channel accuracy against MediaPipe FaceMesh's lids, on the dev clips and their transforms.

    python bench/bench_blinks.py [--mode markerless|markers] [--transforms baseline,mirror,...|all]
                                 [--jobs N] [--json OUT] [CLIPS...]   (default clips: lp_d0 lp_d3 lp_d12 lp_d18)

``../shared/eval/score.py`` knows no eyelids, so this scores ``eye_blink_l/r`` itself, against
``tests/data/mediapipe_lids.json`` (MediaPipe FaceMesh's lid gap per frame, made by
``bench/make_lid_reference.py``).  Per clip and eye, with ``q`` = the frame's lid gap / the
clip's median gap: a frame is *closed* when q < 0.5 and *open* when q > 0.8, and

- ``hit``: the fraction of closed frames whose channel reads > 0.5;
- ``false``: the fraction of open frames that read > 0.5 (a false closure);
- ``auc``: ROC area of the channel for closed against open frames (ranking alone);
- ``r``: Pearson r with ``clamp((0.85 - q) / 0.5, 0, 1)`` (the channel's own mapping applied to
  MediaPipe's gap).

Frames are tracked live-style (``Tracker.process`` frame by frame, as the server does) through
the robustness bench's label-preserving transforms (``bench/robustness/transforms.py``; a
mirror swaps the eyes, ``fps/2`` scores the frames it keeps).  Prints one row per transform:
the means over clips and eyes, then the per-clip rows of the baseline.  Not a test: it only
prints numbers.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from robustness.transforms import TRANSFORMS, parse_names  # noqa: E402

SHARED = ROOT.parent / "shared" / "data"
LIDS = ROOT / "tests" / "data" / "mediapipe_lids.json"
CLIPS = ("lp_d0", "lp_d3", "lp_d12", "lp_d18")
METRICS = ("hit", "false", "auc", "r")


def eye_scores(channel: np.ndarray, gap: np.ndarray) -> dict[str, float]:
    """The module docstring's metrics for one eye (NaN where undefined)."""
    q = gap / np.nanmedian(gap)
    m = np.isfinite(channel) & np.isfinite(q)
    c, q = channel[m], q[m]
    closed, opened = q < 0.5, q > 0.8
    out = {k: math.nan for k in METRICS}
    if opened.any():
        out["false"] = float((c[opened] > 0.5).mean())
    if closed.any():
        out["hit"] = float((c[closed] > 0.5).mean())
        if opened.any():
            pos, neg = c[closed], c[opened]
            out["auc"] = float((pos[:, None] > neg[None, :]).mean() + 0.5 * (pos[:, None] == neg[None, :]).mean())
    truth = np.clip((0.85 - q) / 0.5, 0.0, 1.0)
    if c.size >= 10 and c.std() > 0 and truth.std() > 0:
        out["r"] = float(np.corrcoef(c, truth)[0, 1])
    return out


def run(mode: str, tname: str, clip: str) -> dict:
    from server.tracking.config import TrackerConfig
    from server.tracking.pipeline import Tracker

    cv2.setNumThreads(1)
    t = TRANSFORMS[tname]
    folder, suffix = ("clips", "") if mode == "markerless" else ("clips_markers", "_markers")
    cap = cv2.VideoCapture(str(SHARED / folder / f"{clip}{suffix}.mp4"))
    fps = cap.get(cv2.CAP_PROP_FPS) or 25.0
    tracker = Tracker(TrackerConfig(mode="markers", markers="blue") if mode == "markers" else TrackerConfig())
    truth = json.loads(LIDS.read_text())[clip]
    sides = ("r", "l") if t.swap_sides else ("l", "r")  # mirrored: the actor's left is the image's old right
    got: dict[str, list[float]] = {"l": [], "r": []}
    gap: dict[str, list[float]] = {"l": [], "r": []}
    i = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        if t.keeps(i):
            res = tracker.process(t.apply(frame, i), i / fps)
            for side, src in zip(("l", "r"), sides):
                v = res.channels.get(f"eye_blink_{side}")
                got[side].append(math.nan if v is None else float(v))
                g = truth[src][i] if i < len(truth[src]) else None
                gap[side].append(math.nan if g is None else float(g))
        i += 1
    cap.release()
    return {"transform": tname, "clip": clip,
            "eyes": {s: eye_scores(np.array(got[s]), np.array(gap[s])) for s in ("l", "r")}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--mode", choices=("markerless", "markers"), default="markerless")
    ap.add_argument("--transforms", default="baseline", help="comma-separated names or 'all' (default: baseline)")
    ap.add_argument("--jobs", type=int, default=1, help="parallel processes (default 1)")
    ap.add_argument("--json", type=Path, help="also write every row as JSON here")
    ap.add_argument("clips", nargs="*", default=list(CLIPS), help=f"clip stems (default: {' '.join(CLIPS)})")
    args = ap.parse_args(argv)
    if not SHARED.is_dir():
        print(f"shared data not found at {SHARED}", file=sys.stderr)
        return 2
    try:
        names = parse_names(args.transforms, TRANSFORMS)
    except ValueError as exc:
        print(f"--transforms: {exc}", file=sys.stderr)
        return 2
    tasks = [(args.mode, t, c) for t in names for c in args.clips]
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        rows = list(pool.map(run, *zip(*tasks)))
    print(f"blink channels vs MediaPipe lids, {args.mode}, live-style tracking; means over clips and eyes")
    print(f"{'transform':12s} " + " ".join(f"{k:>6s}" for k in METRICS))
    for t in names:
        vals = [row["eyes"][s] for row in rows if row["transform"] == t for s in ("l", "r")]
        print(f"{t:12s} " + " ".join(f"{np.nanmean([v[k] for v in vals]):6.3f}" for k in METRICS))
    print("\nper clip (baseline or the first transform), eyes l / r:")
    for row in rows:
        if row["transform"] != names[0]:
            continue
        e = row["eyes"]
        print(f"  {row['clip']:8s} " + "  ".join(f"{k} {e['l'][k]:.2f}/{e['r'][k]:.2f}" for k in METRICS))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
