"""Robustness benchmark: accuracy on label-preserving transforms of the development clips.

    python bench/bench_robustness.py [--mode markerless|markers|both] [--transforms a,b,...]
        [--clips lp_d0,lp_d3] [--max-frames N] [--jobs N] [--json OUT] [--keep DIR]
        [--ref-pupils] [--per-clip] [--causal] [--lookahead N]

The accuracy targets are judged on faces we do not have; tuning on the four dev clips can
overfit them.  This re-runs the tracker (as ``python -m server track`` does: a fresh
``Tracker(TrackerConfig(mode=..., markers=...))`` per clip, timestamps ``i / fps``, offline:
post-processing both ways, in marker mode the pupil prior primed; ``--causal`` for the live
server's frame-by-frame tracking, ``--lookahead N`` for the live server's with that option) on each
clip changed by a transform whose effect on the reference is known exactly (mirror, scale,
rotation) or nil (light, colour, noise, compression, blur, frame rate), moves the reference
points the same way, and scores with the shared scorer's own functions.  Frames are
transformed in memory and fed straight to the tracker (no re-encode, except ``jpeg30``
which is the re-encode).  See ``bench/robustness/transforms.py`` for the list.

Temporal state: the tracker is always fed consecutive frames of a clip.  ``--max-frames N``
(speed) keeps the first N frames of each clip, never a stride; ``fps/2`` is the one transform
that skips frames on purpose (half the frame rate, real timestamps), scored on the fed frames.

A transform that moves reference points out of the image (rotation near a corner, none on the
dev clips) drops those points; a frame whose pupil leaves the image is dropped from the
reference, so the scorer ignores it; both are counted in the "ref dropped" column.

Prints, per mode, the scorer's OVERALL numbers per transform (det, fp, NME pupils/brows/
mouth, r open/wide/brow/gaze/roll) plus ``pup>.15``, the fraction of pupil points off by more
than 0.15 IPD (gross misses, e.g. a pupil on the brow during a blink), the change against the untransformed baseline, and the
worst case per metric.  The NOISE FLOOR: four whole-pixel shifts (shift1x0 ...) change
nothing a tracker should care about, so the std of each metric over them and the baseline is
how much that metric moves by chance; a change worse than 2 floors is flagged "!".  Read the
deltas against it: on four short clips an r can move by 0.1 for no reason.  ``--ref-pupils``
also scores with the reference's pupils put in the predictions (brow raise and the signals
normalised by the IPD depend on the pupils: this shows what the rest reaches).
``--json`` writes everything (per clip too); ``--keep DIR`` also writes the transformed
references and predictions, so ``score.py --pred DIR/<mode>/<t> --ref DIR/<mode>/<t>/ref``
reproduces a row (``fps/2`` is stored as ``fps_2``).  The shared folder (``--shared``) defaults
to ``$FACERELAY_SHARED``, else ``../shared``.  Not a test: it only prints numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import asdict, replace
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from _shared import shared_dir  # noqa: E402
from robustness.scoring import load_scorer, outlier_fractions, pool, pred_frame  # noqa: E402
from robustness.transforms import (  # noqa: E402
    FLOOR_TRANSFORMS,
    REF_PIXEL_OFFSET,
    SWAY_TRANSFORMS,
    TILT_TRANSFORMS,
    TRANSFORMS,
    parse_names,
    transform_reference,
)

SHARED = shared_dir()
METRICS = [  # (column, key path in a summary, higher is better)
    ("det", ("det",), True), ("fp", ("fp_frames",), False),
    ("nme_pup", ("nme", "pupils"), False), ("nme_brow", ("nme", "brows"), False),
    ("nme_mou", ("nme", "mouth"), False), ("pup>.15", ("outliers", "pupils"), False),
    ("r_open", ("r", "mouth_open"), True), ("r_wide", ("r", "mouth_wide"), True),
    ("r_brow", ("r", "brow"), True), ("r_gaze", ("r", "gaze"), True), ("r_roll", ("r", "roll"), True),
]
ORACLE = [("r_open", ("r", "mouth_open")), ("r_wide", ("r", "mouth_wide")), ("r_brow", ("r", "brow")),
          ("r_gaze", ("r", "gaze"))]
#: a change is flagged when it is worse than the baseline by this many noise floors
FLAG_FLOORS = 2.0
#: the floor used for flags and ratios is at least this (print resolution; det/fp/marker NME
#: barely move under a shift)
FLOOR_MIN = 0.002
_SCORER: tuple | None = None


def scorer(shared: Path) -> tuple:
    global _SCORER
    if _SCORER is None:
        _SCORER = load_scorer(shared / "eval")
    return _SCORER


def clip_video(shared: Path, clip: str, mode: str) -> Path:
    if mode == "markers":
        return shared / "data" / "clips_markers" / f"{clip}_markers.mp4"
    return shared / "data" / "clips" / f"{clip}.mp4"


@contextmanager
def moved_box(offset: tuple[float, float]) -> Iterator[None]:
    """Within it, every tracker's stabilised face box (what the ROIs are cut from) is moved by
    ``offset`` (dx, dy) px, the face tracker's own state not: a probe of how much the detectors'
    output hangs on the box's exact pixels (``bench/bench_box_offsets.py``).  Patches
    ``FaceTracker.update`` for the duration (marker mode's offline run detects its first 300
    frames while it is built)."""
    from server.tracking.face import FaceTracker

    dx, dy = offset
    if not (dx or dy):
        yield
        return
    update = FaceTracker.update

    def moved(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        obs = update(self, *args, **kwargs)
        if obs is None:
            return None
        x, y, w, h = obs.box
        return replace(obs, box=(x + dx, y + dy, w, h))

    FaceTracker.update = moved  # type: ignore[method-assign]
    try:
        yield
    finally:
        FaceTracker.update = update  # type: ignore[method-assign]


def run_task(shared: Path, mode: str, markers: str, tname: str, clip: str,
             max_frames: int | None, keep: Path | None, offset: float = REF_PIXEL_OFFSET,
             config: dict | None = None, causal: bool = False, lookahead: int = 0,
             box_offset: tuple[float, float] = (0.0, 0.0)) -> dict:
    """Track one transformed clip and score it: the scorer's per-clip result plus counts.

    ``config``: extra TrackerConfig fields (e.g. ``{"face": {"haar_every": 3}}``).  Runs as
    ``track`` does (``server.tracking.offline.OfflineRun``: post-processing both ways, in marker
    mode the pupil prior primed on the transformed clip's first 300 frames), unless ``causal``
    (the live server's tracking, frame by frame) or ``lookahead`` N (the live server's with
    ``--lookahead N``: each frame N frames late, its post-processing run both ways).
    ``box_offset``: the stabilised face box moved by these px (:func:`moved_box`)."""
    from server.cli.track import open_input, result_row
    from server.tracking.config import TrackerConfig
    from server.tracking.offline import OfflineRun
    from server.tracking.pipeline import Tracker

    cv2.setNumThreads(1)
    score, common = scorer(shared)
    t = TRANSFORMS[tname]
    ref0 = common.load_reference(str(shared / "data" / "reference" / f"{clip}.json"))
    ref, stats = transform_reference(ref0, t, common.signals, offset=offset, max_frames=max_frames)
    cfg = TrackerConfig(**{**(config or {}), "mode": mode, "markers": markers})
    src = open_input(clip_video(shared, clip, mode))
    pred: dict[int, dict] = {}
    rows: list[dict] = []
    cpu_feed = 0.0           # decode + transform

    def fed():
        nonlocal cpu_feed
        c0 = time.process_time()
        for i, ts, frame in src.frames:
            if max_frames is not None and i >= max_frames:
                break
            if not t.keeps(i):
                continue
            img = t.apply(frame, i) if frame is not None else None
            cpu_feed += time.process_time() - c0
            yield i, ts, img
            c0 = time.process_time()
        cpu_feed += time.process_time() - c0

    c_start = time.process_time()
    fed_n = 0
    with moved_box(box_offset):
        if lookahead:
            from server.tracking.lookahead import LookaheadTracker

            ahead = LookaheadTracker(Tracker(cfg), lookahead)
            tracker = ahead.tracker
            results = ahead.run((i, img, ts) for i, ts, img in fed())
        elif causal:
            tracker = Tracker(cfg)
            results = ((i, tracker.process(img, ts)) for i, ts, img in fed())
        else:
            run = OfflineRun(fed(), cfg)
            tracker = run.tracker
            results = ((i, result) for i, _readable, result in run)
        for i, result in results:
            row = result_row(i, result)
            pred[i] = pred_frame(row, common.POINT_NAMES)
            fed_n += 1
            if keep is not None:
                rows.append(row)
    cpu_total = time.process_time() - c_start
    cpu_track = cpu_total - cpu_feed
    if keep is not None:
        out = keep / mode / tname.replace("/", "_")
        (out / "ref").mkdir(parents=True, exist_ok=True)
        with open(out / "ref" / f"{clip}.json", "w") as fh:
            json.dump(ref, fh)
        common.write_pred_jsonl(str(out / f"{clip}.jsonl"), rows)
    result = score.score_clip(ref, pred)
    oracle = score.score_clip(ref, with_ref_pupils(ref, pred))
    return {"mode": mode, "transform": tname, "clip": clip, "result": result, "oracle": oracle,
            "ref": asdict(stats),
            "fed": fed_n, "tracker_dropped": dict(tracker.dropped), "cpu_s": cpu_total,
            "cpu_track_ms": 1000 * cpu_track / max(fed_n, 1),
            "cpu_transform_ms": 1000 * cpu_feed / max(fed_n, 1)}  # decode + transform


def with_ref_pupils(ref: dict, pred: dict[int, dict]) -> dict[int, dict]:
    """The predictions with their pupils replaced by the reference's (diagnostic): the signals
    measured against the pupils (brow raise, IPD-normalised mouth) then show the rest alone."""
    rf = {f["i"]: f for f in ref["frames"] if f.get("face") is not None}
    out = {}
    for i, p in pred.items():
        if i in rf and p["points"]:
            pts = dict(p["points"])
            pts["pupil_l"], pts["pupil_r"] = rf[i]["points"]["pupil_l"], rf[i]["points"]["pupil_r"]
            p = {"face": p["face"], "points": pts}
        out[i] = p
    return out


def get(summary: dict, path: tuple[str, ...]) -> float | None:
    v: object = summary
    for k in path:
        v = v.get(k) if isinstance(v, dict) else None
    return None if v is None else float(v)


def fmt(v: float | None, w: int = 8, p: int = 3) -> str:
    return f"{'n/a':>{w}}" if v is None else f"{v:>{w}.{p}f}"


def noise_floor(rows: dict[str, dict]) -> dict[str, float]:
    """Per metric: sample std over the baseline and the pixel-shift rows (needs 2+ of them)."""
    names = ["baseline", *[n for n in FLOOR_TRANSFORMS if n in rows]]
    out = {}
    for c, p, _ in METRICS:
        v = [get(rows[n], p) for n in names if n in rows]
        v = [x for x in v if x is not None]
        if len(v) >= 3:
            out[c] = float(np.std(v, ddof=1))
    return out


def print_mode(mode: str, rows: dict[str, dict], extra: dict[str, dict]) -> None:
    head = f"{'transform':<12}" + "".join(f"{c:>9}" for c, _, _ in METRICS) + "  ref dropped (pts/frames)"
    print(f"\n== {mode}: scorer OVERALL per transform (NME = error / ref IPD; r = Pearson, mean of clips) ==")
    print(head)
    for name, s in rows.items():
        cells = "".join(f"{int(get(s, p) or 0):>9d}" if c == "fp" else fmt(get(s, p), 9)
                        for c, p, _ in METRICS)
        e = extra[name]
        print(f"{name:<12}{cells}  {e['points_dropped']}/{e['frames_dropped_pupil_out']}")
    base = rows.get("baseline")
    if base is None:
        return
    floor = noise_floor(rows)
    print(f"\n== {mode}: change against baseline (+ = better for every column; "
          f"! = worse by more than {FLAG_FLOORS:g} x the noise floor) ==")
    print(f"{'transform':<12}" + "".join(f"{c:>9}" for c, _, _ in METRICS))
    worst: dict[str, tuple[float, str]] = {}
    for name, s in rows.items():
        if name == "baseline":
            continue
        cells = []
        for c, p, hib in METRICS:
            a, b = get(s, p), get(base, p)
            if a is None or b is None:
                cells.append(f"{'n/a':>9}")
                continue
            d = (a - b) if hib else (b - a)
            bad = c in floor and name not in FLOOR_TRANSFORMS and d < -FLAG_FLOORS * max(floor[c], FLOOR_MIN)
            cells.append((f"{d:>+8.3f}" if c != "fp" else f"{int(d):>+8d}") + ("!" if bad else " "))
            if name not in FLOOR_TRANSFORMS and (c not in worst or d < worst[c][0]):
                worst[c] = (d, name)
        print(f"{name:<12}" + "".join(cells))
    if not floor:
        print(f"(no noise floor and no ! flags: the floor needs the baseline and at least two pixel-shift "
              f"rows ({', '.join(FLOOR_TRANSFORMS)}); add them to --transforms)")
    else:
        print(f"{'noise floor':<12}" + "".join(f"{floor[c]:>8.3f} " if c in floor else f"{'':>9}"
                                               for c, _, _ in METRICS)
              + "  (std over baseline + pixel shifts)")
    print("worst per metric (change against baseline, value, transform; shifts excluded):")
    for c, p, _ in METRICS:
        if c in worst:
            d, name = worst[c]
            dd = f"{int(d):+d}" if c == "fp" else f"{d:+.3f}"
            ratio = (f"  = {-d / max(floor[c], FLOOR_MIN):.1f} x floor" if c in floor and d < 0 else "")
            print(f"  {c:<9}{dd:>8}  {fmt(get(rows[name], p), 6)}  {name:<12}{ratio}"
                  + ("   (no transform made it worse)" if d >= 0 else ""))


def print_oracle(mode: str, rows: dict[str, dict], oracle: dict[str, dict]) -> None:
    print(f"\n== {mode}: r with the REFERENCE pupils put in the predictions (diagnostic: what the "
          f"rest of the tracker reaches; brow raise and the /IPD signals depend on the pupils) ==")
    print(f"{'transform':<12}" + "".join(f"{c:>16}" for c, _ in ORACLE))
    for name in rows:
        print(f"{name:<12}" + "".join(f"{fmt(get(rows[name], p), 7)} ->{fmt(get(oracle[name], p), 6)} "
                                      for _, p in ORACLE))


def print_per_clip(mode: str, per_json: dict[str, dict]) -> None:
    print(f"\n== {mode}: per clip ==")
    print(f"{'transform':<12}{'clip':<8}" + "".join(f"{c:>9}" for c, _, _ in METRICS))
    for name, entry in per_json.items():
        for clip, s in entry["clips"].items():
            cells = "".join(f"{int(get(s, p) or 0):>9d}" if c == "fp" else fmt(get(s, p), 9)
                            for c, p, _ in METRICS)
            print(f"{name:<12}{clip:<8}{cells}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--transforms", default="all",
                    help="comma list (baseline always added); 'all' = the 20 standard rows, 'tilt' = the tilted-head "
                         f"rows ({', '.join(TILT_TRANSFORMS)}), 'sways' = the four draws of the swaying head ({', '.join(SWAY_TRANSFORMS)}); "
                         f"by name only: mono (a monochrome camera), sidelight, autoexposure, lean, the sways: {', '.join(TRANSFORMS)}")
    ap.add_argument("--clips", default=None, help="comma list of clip names (default: every reference)")
    ap.add_argument("--mode", choices=("markerless", "markers", "both"), default="markerless")
    ap.add_argument("--markers", default="blue", help="marker profile for --mode markers (default blue)")
    ap.add_argument("--max-frames", type=int, default=None, metavar="N",
                    help="only the first N frames of each clip (consecutive: the tracker has temporal state)")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (the machine is shared; default 1)")
    ap.add_argument("--json", type=Path, default=None, metavar="OUT", help="write all results as JSON")
    ap.add_argument("--keep", type=Path, default=None, metavar="DIR",
                    help="also write transformed references and predictions (re-scorable with score.py)")
    ap.add_argument("--ref-pixel-offset", type=float, default=REF_PIXEL_OFFSET, metavar="D",
                    help="the reference's pixel convention: a pixel centre is at i + D (default 0 = OpenCV's, "
                         "measured on the marker clips; 0.5 = normalised x size)")
    ap.add_argument("--ref-pupils", action="store_true",
                    help="also print r with the reference pupils put in the predictions (diagnostic)")
    ap.add_argument("--per-clip", action="store_true", help="also print every clip's row")
    ap.add_argument("--shared", type=Path, default=SHARED,
                    help=f"the shared folder (data/, eval/; default $FACERELAY_SHARED or ../shared: {SHARED})")
    ap.add_argument("--causal", action="store_true",
                    help="track as the live server does, frame by frame (default: as 'track' does offline: "
                         "post-processing both ways, the marker pupil prior primed on the first 300 frames)")
    ap.add_argument("--lookahead", type=int, default=0, metavar="N",
                    help="track as the live server does with --lookahead N (each frame N frames late, "
                         "its post-processing run both ways; 1-30, implies --causal)")
    ap.add_argument("--config", type=json.loads, default=None, metavar="JSON",
                    help='extra tracker configuration, e.g. \'{"face": {"haar_every": 3}}\' '
                         "(TrackerConfig fields; see docs/tracking.md)")
    a = ap.parse_args(argv)
    if a.jobs < 1:
        print(f"error: --jobs must be >= 1, got {a.jobs}", file=sys.stderr)
        return 2
    if not a.transforms.strip(" ,"):
        print("error: --transforms is empty (give names, 'all' or 'tilt')", file=sys.stderr)
        return 2
    if a.clips is not None and not [c for c in a.clips.split(",") if c.strip()]:
        print("error: --clips is empty (give clip names, or leave it out for every reference)", file=sys.stderr)
        return 2
    try:
        names = parse_names(a.transforms, TRANSFORMS)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if a.mode in ("markers", "both"):
        from server.tracking.markers import ProfileError, load_profile

        try:
            load_profile(a.markers)
        except ProfileError as exc:
            print(f"error: --markers: {exc}", file=sys.stderr)
            return 2
    try:
        scorer(a.shared)
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    from server.tracking.lookahead import MAX_LOOKAHEAD

    if not 0 <= a.lookahead <= MAX_LOOKAHEAD:
        print(f"error: --lookahead must be 0..{MAX_LOOKAHEAD} frames", file=sys.stderr)
        return 2
    if a.max_frames is not None and a.max_frames < 10:
        print("error: --max-frames must be >= 10 (the scorer needs 10 paired frames for r)", file=sys.stderr)
        return 2
    refs = sorted((a.shared / "data" / "reference").glob("*.json"))
    clips = [p.stem for p in refs] if a.clips is None else [c.strip() for c in a.clips.split(",") if c.strip()]
    clips = sorted(clips, key=lambda s: (len(s), s))
    if not clips:
        print(f"error: no clips found (no references in {a.shared / 'data' / 'reference'})", file=sys.stderr)
        return 1
    modes = ["markerless", "markers"] if a.mode == "both" else [a.mode]
    missing = [(m, c) for m in modes for c in clips
               if not clip_video(a.shared, c, m).is_file()
               or not (a.shared / "data" / "reference" / f"{c}.json").is_file()]
    if missing:
        print("error: missing clip or reference: " + ", ".join(f"{c} ({m})" for m, c in missing), file=sys.stderr)
        return 2
    if a.config is not None:
        from server.tracking.config import TrackerConfig

        try:
            TrackerConfig(**a.config)
        except (TypeError, ValueError) as exc:
            print(f"error: --config: {exc}", file=sys.stderr)
            return 2
    tasks = [(a.shared, m, a.markers, t, c, a.max_frames, a.keep, a.ref_pixel_offset, a.config, a.causal, a.lookahead)
             for m in modes for t in names for c in clips]
    print(f"{len(tasks)} runs: modes {modes}, {len(names)} transforms x {len(clips)} clips"
          + (f", first {a.max_frames} frames each" if a.max_frames else ""), file=sys.stderr)
    w0 = time.perf_counter()
    if a.jobs > 1:
        with ProcessPoolExecutor(max_workers=a.jobs) as ex:
            done = list(ex.map(run_task, *zip(*tasks)))
    else:
        done = []
        for k, task in enumerate(tasks):
            done.append(run_task(*task))
            print(f"\r{k + 1}/{len(tasks)} {task[1]} {task[3]} {task[4]}   ", end="", file=sys.stderr)
        print(file=sys.stderr)
    wall = time.perf_counter() - w0
    score, common = scorer(a.shared)
    report: dict = {"clips": clips, "transforms": {n: TRANSFORMS[n].description for n in names},
                    "max_frames": a.max_frames, "modes": {}}
    for m in modes:
        rows, extra, per_json, oracle = {}, {}, {}, {}
        for n in names:
            res = [d for d in done if d["mode"] == m and d["transform"] == n]
            per = {d["clip"]: d["result"] for d in res}
            rows[n] = pool(score, common, per)
            oracle[n] = pool(score, common, {d["clip"]: d["oracle"] for d in res})
            extra[n] = {k: sum(d["ref"][k] for d in res) for k in res[0]["ref"]}
            extra[n]["fed"] = sum(d["fed"] for d in res)
            per_json[n] = {"overall": rows[n], "ref": extra[n], "overall_ref_pupils": oracle[n],
                           "clips": {d["clip"]: {**score.summarise(d["result"]), "ref": d["ref"],
                                                 "outliers": outlier_fractions(d["result"]["errs"]),
                                                 "tracker_dropped": d["tracker_dropped"]} for d in res}}
        print_mode(m, rows, extra)
        if a.ref_pupils:
            print_oracle(m, rows, oracle)
        if a.per_clip:
            print_per_clip(m, per_json)
        report["modes"][m] = per_json
    n_frames = sum(d["fed"] for d in done)
    cpu = sum(d["cpu_s"] for d in done)
    trk = sum(d["cpu_track_ms"] * d["fed"] for d in done) / max(n_frames, 1)
    xf = sum(d["cpu_transform_ms"] * d["fed"] for d in done) / max(n_frames, 1)
    print(f"\n{n_frames} frames tracked in {wall:.0f} s wall ({a.jobs} job(s)); CPU {cpu:.0f} s: "
          f"tracking {trk:.2f} ms/frame, decode + transform {xf:.2f} ms/frame, rest = scoring")
    report["runtime"] = {"wall_s": wall, "cpu_s": cpu, "frames": n_frames, "track_ms": trk, "transform_ms": xf}
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        with open(a.json, "w") as fh:
            json.dump(report, fh, indent=1)
        print(f"wrote {a.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
