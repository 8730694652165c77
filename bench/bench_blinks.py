"""Blink-channel accuracy against MediaPipe FaceMesh's lids, on the dev clips and their transforms.

    python bench/bench_blinks.py [--mode markerless|markers] [--transforms baseline,mirror,...|all]
                                 [--jobs N] [--json OUT] [CLIPS...]   (default clips: lp_d0 lp_d3 lp_d12 lp_d18)

A clip is a stem of ``tests/data/mediapipe_lids.json`` (``lp_d0``) or a clip's path (its stem is
taken; ``_markers`` dropped); the videos are read from the shared folder's ``data/clips`` (or
``data/clips_markers``), the shared folder being ``$FACERELAY_SHARED``, else ``../shared``.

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

from _shared import shared_dir  # noqa: E402
from robustness.transforms import TRANSFORMS, parse_names  # noqa: E402

SHARED = shared_dir() / "data"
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


def video(mode: str, clip: str) -> Path:
    folder, suffix = ("clips", "") if mode == "markerless" else ("clips_markers", "_markers")
    return SHARED / folder / f"{clip}{suffix}.mp4"


def clip_name(arg: str) -> str:
    """A clip stem, from a stem or a path (``.../lp_d0_markers.mp4`` -> ``lp_d0``)."""
    stem = Path(arg).stem if arg.endswith(".mp4") or "/" in arg else arg
    return stem[:-len("_markers")] if stem.endswith("_markers") else stem


def _fail(msg: str, code: int) -> int:
    print(f"bench_blinks.py: error: {msg}", file=sys.stderr)
    return code


def run(mode: str, tname: str, clip: str) -> dict:
    from server.tracking.config import TrackerConfig
    from server.tracking.pipeline import Tracker

    cv2.setNumThreads(1)
    t = TRANSFORMS[tname]
    cap = cv2.VideoCapture(str(video(mode, clip)))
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
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--mode", choices=("markerless", "markers"), default="markerless",
                    help="the clips and tracker mode (default markerless)")
    ap.add_argument("--transforms", default="baseline", help="comma-separated names or 'all' (default: baseline)")
    ap.add_argument("--jobs", type=int, default=1, help="parallel processes (default 1)")
    ap.add_argument("--json", type=Path, help="also write every row as JSON here")
    ap.add_argument("clips", nargs="*", default=list(CLIPS), help=f"clip stems or paths (default: {' '.join(CLIPS)})")
    args = ap.parse_args(argv)
    if args.jobs < 1:
        return _fail(f"--jobs must be >= 1, got {args.jobs}", 2)
    if not args.transforms.strip(" ,"):
        return _fail("--transforms: empty (give names, or 'all')", 2)
    try:
        names = parse_names(args.transforms, TRANSFORMS)
    except ValueError as exc:
        print(f"--transforms: {exc}", file=sys.stderr)
        return 2
    if args.json is not None and (args.json.is_dir() or not args.json.parent.is_dir()):
        return _fail(f"--json: cannot write {args.json} (no such folder, or a folder)", 2)
    known = [k for k in json.loads(LIDS.read_text()) if k != "about"]
    clips = [clip_name(c) for c in args.clips]
    bad = [c for c in args.clips if clip_name(c) not in known]
    if bad:
        return _fail(f"unknown clip(s) {', '.join(bad)}; known: {', '.join(known)}", 2)
    if not SHARED.is_dir():
        return _fail(f"no clips found: no shared data at {SHARED} (set FACERELAY_SHARED)", 1)
    missing = [str(video(args.mode, c)) for c in clips if not video(args.mode, c).is_file()]
    if missing:
        return _fail(f"no such clip video: {', '.join(missing)}", 1)
    tasks = [(args.mode, t, c) for t in names for c in clips]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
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
        try:
            args.json.write_text(json.dumps(rows, indent=1) + "\n")
        except OSError as exc:
            return _fail(f"--json: cannot write {args.json}: {exc.strerror or exc}", 2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
