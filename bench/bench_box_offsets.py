"""How much of a score is luck: the dev clips tracked with the face box moved by one pixel.

    python bench/bench_box_offsets.py [--mode markerless|markers] [--causal] [--jobs N]
                                      [--transforms baseline] [--clips a,b] [--offsets LIST]

Every row of the robustness bench (``bench/bench_robustness.py``, default: the untransformed
``baseline``) is tracked once per position of the stabilised face box: as it is, and moved by
one pixel right, down, left and up (``--offsets "0,0 1,0 0,1 -1,0 0,-1"``).  The face tracker
itself is not changed, only the box the ROIs are cut from (``bench_robustness.moved_box``).  A
one-pixel move is far below what a face tracker can promise, so the spread of a score over the
positions is its luck on these clips, and the mean is the number to compare changes by.  It
printed, for the brow detector's hard anchor and width rule, r brow 0.751-0.804 on the dev
clips (lp_d3 alone 0.533-0.762; twenty-sixth session, ``docs/tracking.md``, Brows).

Prints each position's pooled scores (as ``score.py``'s OVERALL row), then the mean and the
range per metric.  Not a test: it only prints numbers.
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_robustness import METRICS, SHARED, clip_video, fmt, get, run_task, scorer  # noqa: E402
from robustness.scoring import pool  # noqa: E402
from robustness.transforms import REF_PIXEL_OFFSET, TRANSFORMS, parse_names  # noqa: E402

DEFAULT_OFFSETS = "0,0 1,0 0,1 -1,0 0,-1"


def parse_offsets(text: str) -> list[tuple[float, float]]:
    """``"0,0 1,0"`` -> [(0.0, 0.0), (1.0, 0.0)]; ValueError on anything else."""
    out = []
    for item in text.split():
        dx, dy = item.split(",")
        out.append((float(dx), float(dy)))
    if not out:
        raise ValueError("no offsets")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mode", choices=("markerless", "markers"), default="markerless")
    ap.add_argument("--markers", default="blue", help="marker profile for --mode markers (default blue)")
    ap.add_argument("--transforms", default="baseline",
                    help="robustness rows to run at every position (default: baseline, the clips as they are)")
    ap.add_argument("--clips", default=None, help="comma list of clip names (default: every reference)")
    ap.add_argument("--offsets", default=DEFAULT_OFFSETS,
                    help=f'box positions as "dx,dy dx,dy ..." in px (default "{DEFAULT_OFFSETS}"; '
                         'a list that starts with a minus needs --offsets="-1,0 ...")')
    ap.add_argument("--causal", action="store_true", help="track as the live server does (default: as 'track' does)")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    ap.add_argument("--shared", type=Path, default=SHARED, help=f"the shared folder (default {SHARED})")
    a = ap.parse_args(argv)
    try:
        offsets = parse_offsets(a.offsets)
        names = parse_names(a.transforms, TRANSFORMS)
        asked = [x.strip() for x in a.transforms.split(",")]
        if "baseline" not in asked and "all" not in asked:  # (parse_names always adds it)
            names = [n for n in names if n != "baseline"] or ["baseline"]
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if a.jobs < 1:
        print(f"error: --jobs must be >= 1, got {a.jobs}", file=sys.stderr)
        return 2
    try:
        score, common = scorer(a.shared)
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    refs = sorted((a.shared / "data" / "reference").glob("*.json"))
    clips = [p.stem for p in refs] if a.clips is None else [c.strip() for c in a.clips.split(",") if c.strip()]
    missing = [c for c in clips if not clip_video(a.shared, c, a.mode).is_file()]
    if not clips or missing:
        print(f"error: no clips, or missing videos: {', '.join(missing) or a.shared}", file=sys.stderr)
        return 1
    tasks = [(a.shared, a.mode, a.markers, t, c, None, None, REF_PIXEL_OFFSET, None, a.causal, 0, off)
             for off in offsets for t in names for c in clips]
    print(f"{len(tasks)} runs: {len(offsets)} box positions x {len(names)} rows x {len(clips)} clips ({a.mode}"
          f"{', causal' if a.causal else ''})", file=sys.stderr)
    w0 = time.perf_counter()
    if a.jobs > 1:
        with ProcessPoolExecutor(max_workers=a.jobs) as ex:
            done = list(ex.map(run_task, *zip(*tasks)))
    else:
        done = [run_task(*task) for task in tasks]
    wall = time.perf_counter() - w0
    cols = [(name, path) for name, path, _ in METRICS]
    for t in names:
        print(f"\n== {a.mode}, row {t}: per box position (dx,dy px)")
        print(f"{'box':<10}" + "".join(f"{name:>9}" for name, _ in cols))
        table = []
        for off in offsets:
            per = {d["clip"]: d["result"] for d, task in zip(done, tasks) if task[3] == t and task[11] == off}
            pooled = pool(score, common, per)
            vals = [get(pooled, path) for _, path in cols]
            table.append(vals)
            print(f"{f'{off[0]:g},{off[1]:g}':<10}" + "".join(fmt(v, 9) for v in vals))
        arr = np.array([[np.nan if v is None else v for v in row] for row in table], float)
        with np.errstate(all="ignore"):
            mean, lo, hi = np.nanmean(arr, axis=0), np.nanmin(arr, axis=0), np.nanmax(arr, axis=0)
        print(f"{'mean':<10}" + "".join(f"{m:>9.4f}" for m in mean))
        print(f"{'range':<10}" + "".join(f"{h - l:>9.3f}" for l, h in zip(lo, hi)))
    print(f"\n{len(tasks)} runs in {wall:.0f} s wall", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
