"""``python -m server track``: track video files or image folders offline into JSON Lines.

One JSON object per frame, the format ``../shared/eval/score.py`` reads::

    {"frame": i, "t": seconds, "face": [x, y, w, h] | null,
     "points": {"pupil_l": [x, y] | null, ...}, "channels": {"mouth_open": v | null, ...}}

Per input ``OUT/<input stem>.jsonl`` (or the file OUT itself for one input and an OUT
ending in .jsonl); ``--annotate`` also writes ``<stem>.annotated.mp4`` beside it.

Offline tracking looks ahead (:mod:`server.tracking.offline`; every frame is still detected
once): the post-processing runs forwards and backwards in time and the two are averaged (no
smoothing lag), and in marker mode the marker pupil prior is primed on each input's first 300
frames.  ``--causal`` tracks exactly as the live server does, ``--lookahead N`` as the live
server does with ``--lookahead N``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import math
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from protocol.names import POINT_NAMES
from server.tracking.config import TrackerConfig
from server.tracking.result import TrackResult

log = logging.getLogger(__name__)

IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}
DEFAULT_FOLDER_FPS = 30.0


class InputError(Exception):
    """An input that cannot be read (missing, not a video, empty folder...)."""


@dataclass
class FrameSource:
    """Frames of one input: an iterator of (index, t seconds, BGR frame or None)."""

    path: Path
    fps: float
    count: int  # 0 when unknown
    frames: Iterator[tuple[int, float, np.ndarray | None]]
    close: object = None


def open_input(path: Path, folder_fps: float = DEFAULT_FOLDER_FPS) -> FrameSource:
    """Open a video file or a folder of images; InputError with a clear reason otherwise."""
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_EXTS)
        if not files:
            raise InputError(f"{path}: folder has no images ({', '.join(sorted(IMAGE_EXTS))})")

        def gen_images() -> Iterator[tuple[int, float, np.ndarray | None]]:
            for i, f in enumerate(files):
                img = cv2.imread(str(f), cv2.IMREAD_COLOR)
                if img is None:
                    log.warning("%s: cannot decode, frame %d skipped", f, i)
                yield i, i / folder_fps, img

        return FrameSource(path, folder_fps, len(files), gen_images())
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(f"{path}: cannot open as a video (not a video file, or corrupt)")
    ok, first = cap.read()
    if not ok or first is None:
        cap.release()
        raise InputError(f"{path}: no decodable video frame (corrupt or empty video)")
    fps = cap.get(cv2.CAP_PROP_FPS)
    fps = fps if fps and math.isfinite(fps) and 1.0 <= fps <= 1000.0 else DEFAULT_FOLDER_FPS
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)

    def gen_video() -> Iterator[tuple[int, float, np.ndarray | None]]:
        i, frame = 0, first
        try:
            while frame is not None:
                yield i, i / fps, frame
                i += 1
                ok, frame = cap.read()
                if not ok:
                    frame = None
        finally:
            cap.release()

    return FrameSource(path, fps, max(count, 0), gen_video())


def result_row(index: int, result: TrackResult) -> dict:
    """The scorer's JSON object for one frame."""
    points: dict[str, list[float] | None] = {}
    for name in POINT_NAMES:
        p = result.points.get(name)
        points[name] = None if p is None else [round(float(p.x), 2), round(float(p.y), 2)]
    face = None if result.face is None else [round(float(v), 2) for v in result.face]
    channels = {k: (None if v is None else round(float(v), 4)) for k, v in result.channels.items()}
    return {"frame": index, "t": round(float(result.t), 6), "face": face, "points": points,
            "channels": channels}


@dataclass
class Summary:
    frames: int = 0
    faces: int = 0
    bad_frames: int = 0
    seconds: float = 0.0
    stage_ms: dict[str, float] = field(default_factory=dict)
    #: what offline tracking did ("" = causal, as live)
    offline: str = ""

    def add(self, result: TrackResult) -> None:
        self.frames += 1
        self.faces += result.face is not None
        for k, v in result.timings.items():
            self.stage_ms[k] = self.stage_ms.get(k, 0.0) + v

    def text(self, name: str) -> str:
        n = max(self.frames, 1)
        stages = ", ".join(f"{k} {v / n:.2f}" for k, v in self.stage_ms.items())
        fps = self.frames / self.seconds if self.seconds > 0 else 0.0
        passes = f" ({self.offline})" if self.offline else ""
        return (f"{name}: {self.frames} frames, face in {self.faces} ({self.faces / n:.1%}), "
                f"{self.bad_frames} unreadable, {fps:.0f} fps{passes}; ms/frame: {stages}")


class Progress:
    """A one-line progress bar on stderr (only redrawn a few times per second)."""

    def __init__(self, name: str, total: int, enabled: bool) -> None:
        self.name, self.total, self.enabled = name, total, enabled
        self._last = 0.0
        self._t0 = time.perf_counter()

    def update(self, done: int, final: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not final and now - self._last < 0.2:
            return
        self._last = now
        fps = done / max(now - self._t0, 1e-9)
        if self.total > 0:
            frac = min(1.0, done / self.total)
            bar = "#" * int(frac * 30)
            line = f"\r{self.name} [{bar:<30}] {done}/{self.total} {fps:.0f} fps"
        else:
            line = f"\r{self.name} {done} frames {fps:.0f} fps"
        sys.stderr.write(line + ("\n" if final else ""))
        sys.stderr.flush()


def output_path(inp: Path, out: Path, single: bool) -> Path:
    if single and out.suffix == ".jsonl":
        return out
    return out / f"{inp.stem}.jsonl"


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not 1 <= n <= 16:
        raise argparse.ArgumentTypeError(f"must be 1..16, got {n}")
    return n


def tracker_config(args: argparse.Namespace) -> TrackerConfig:
    """The TrackerConfig the command line asks for (every tracker and post-processor of a run)."""
    cfg = TrackerConfig(mode=args.mode, markers=args.markers or "blue")
    haar_every = getattr(args, "haar_every", None)
    if haar_every is not None:
        cfg.face.haar_every = haar_every
    return cfg


def make_tracker(args: argparse.Namespace):
    from server.tracking.pipeline import Tracker

    return Tracker(tracker_config(args))


def _sample_profile(inp: Path, args: argparse.Namespace, first: np.ndarray):
    """The marker profile sampled at ``--sample X,Y`` on the input's first frame; InputError when
    the pixel is outside the frame or its colour cannot be a sticker's."""
    from server.tracking.markers import ProfileError, profile_from_sample

    x, y = args.sample
    try:
        return profile_from_sample(first, x, y)
    except ProfileError as exc:
        raise InputError(f"{inp}: --sample {x},{y}: {exc}") from None


def causal(args: argparse.Namespace) -> bool:
    """``--causal``: track exactly as the live server does (each frame from the frames up to it)."""
    return bool(getattr(args, "causal", False))


def _results(inp: Path, src: FrameSource, args: argparse.Namespace, progress: bool
             ) -> tuple[Iterator[tuple[int, np.ndarray | None, bool, TrackResult]], str]:
    """(index, frame, readable, result) for every frame, in order, and what offline tracking did
    ("" with ``--causal``: one tracker frame by frame, exactly as live; ``--lookahead N``: as live
    with that look-ahead, ``frame`` None).  Offline (the default,
    :class:`~server.tracking.offline.OfflineRun`): the post-processing run both ways, and in
    marker mode the pupil prior primed on the first 300 frames; the results then come in chunks,
    with ``frame`` None (the frames are not kept: ``readable`` says whether there was one)."""
    first = next(src.frames, None)
    if first is None:
        return iter(()), ""
    profile = _sample_profile(inp, args, first[2]) if args.sample is not None and first[2] is not None else None
    frames = itertools.chain([first], src.frames)
    lookahead = int(getattr(args, "lookahead", 0) or 0)
    if causal(args) or lookahead:
        tracker = make_tracker(args)
        if profile is not None:
            tracker.set_marker_profile(profile)
        if not lookahead:
            return ((i, frame, frame is not None, tracker.process(frame, t)) for i, t, frame in frames), ""
        from server.tracking.lookahead import LookaheadTracker

        late = LookaheadTracker(tracker, lookahead).run(((i, frame is not None), frame, t) for i, t, frame in frames)
        return ((i, None, readable, result) for (i, readable), result in late), \
            f"live with a {lookahead}-frame look-ahead"
    from server.tracking.offline import PRIME_FRAMES, OfflineRun

    bar = None
    if args.mode == "markers":
        bar = Progress(f"{inp.name} (priming)", min(src.count, PRIME_FRAMES) if src.count else PRIME_FRAMES,
                       progress)
    run = OfflineRun(frames, tracker_config(args), profile, on_frame=bar.update if bar else None)
    if bar is not None:
        bar.update(run.head_frames, final=True)
        if not run.primed:
            log.warning("%s: too few frames with both pupils and the brow markers to learn their relations; "
                        "the marker pupil prior starts empty", inp)
    what = ("pupil prior primed, " if run.primed else "") + "smoothed both ways"
    return ((i, None, readable, result) for i, readable, result in run), what


def track_one(inp: Path, dest: Path, args: argparse.Namespace, progress: bool) -> Summary:
    t0 = time.perf_counter()
    src = open_input(inp)
    results, offline = _results(inp, src, args, progress)
    draw = None
    writer = None
    redecode = None  # offline results come without their frames: the input again, for drawing
    annotated = dest.with_name(dest.stem + ".annotated.mp4")
    if args.annotate:
        from server.tracking.draw import draw_annotations as draw

        if offline:
            redecode = open_input(inp).frames
    summary = Summary(offline=offline)
    bar = Progress(inp.name, src.count, progress)
    dest.parent.mkdir(parents=True, exist_ok=True)
    take = None
    if args.take:
        from server.takes import SUFFIX, ResultTakeWriter

        take = ResultTakeWriter(dest.with_suffix(SUFFIX), fps=src.fps, source=str(inp),
                                mode=args.mode, overwrite=True)
    with open(dest, "w", encoding="utf-8") as fh:
        for i, frame, readable, result in results:
            if not readable:
                summary.bad_frames += 1
            if redecode is not None:
                frame = next(redecode, (0, 0.0, None))[2]  # (None past a shorter second decode)
            summary.add(result)
            fh.write(json.dumps(result_row(i, result), separators=(",", ":")) + "\n")
            if take is not None:
                take.add(result)
            if draw is not None and frame is not None:
                if writer is None:
                    h, w = frame.shape[:2]
                    writer = cv2.VideoWriter(str(annotated), cv2.VideoWriter_fourcc(*"mp4v"), src.fps, (w, h))
                    if not writer.isOpened():
                        log.error("%s: cannot write the annotated video", annotated)
                        draw = None
                        continue
                img = frame.copy()
                draw(img, result)
                writer.write(img)
            bar.update(i + 1)
    summary.seconds = time.perf_counter() - t0
    if take is not None:
        take.close()
        log.info("wrote take %s", take.path)
    bar.update(summary.frames, final=True)
    if writer is not None:
        writer.release()
    return summary


def _lookahead(text: str) -> int:
    from server.tracking.lookahead import MAX_LOOKAHEAD

    try:
        n = int(text)
    except ValueError:
        n = -1
    if not 0 <= n <= MAX_LOOKAHEAD:
        raise argparse.ArgumentTypeError(f"expected 0..{MAX_LOOKAHEAD} frames, got {text!r}")
    return n


def _xy(text: str) -> tuple[int, int]:
    try:
        x, y = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected x,y in pixels, got {text!r}") from None
    return x, y


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="+", metavar="INPUT", type=Path,
                        help="video files or folders of images (sorted by name)")
    parser.add_argument("--out", required=True, type=Path,
                        help="output folder (OUT/<stem>.jsonl per input), or a .jsonl file for one input")
    parser.add_argument("--annotate", action="store_true", help="also write an annotated video beside each jsonl")
    parser.add_argument("--mode", choices=("markerless", "markers"), default="markerless",
                        help="marker-less detectors, or colour stickers on brows and mouth (with --markers/--sample)")
    parser.add_argument("--markers", default=None, metavar="PROFILE",
                        help="marker profile: preset (blue/green/magenta/yellow) or a profile file")
    parser.add_argument("--sample", type=_xy, default=None, metavar="X,Y",
                        help="marker mode: take the marker colour from this pixel of the first frame")
    parser.add_argument("--take", action="store_true",
                        help="also write the tracked frames as a take (<stem>.frtake beside the jsonl), "
                             "replayable with 'python -m server --source replay:TAKE'")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--causal", action="store_true",
                        help="track exactly as the live server does, each frame from the frames up to it "
                             "(default, offline: the post-processing also runs backwards in time and the two "
                             "are averaged, so smoothing does not lag; in marker mode the pupil prior is first "
                             "primed on the input's first 300 frames)")
    parser.add_argument("--lookahead", type=_lookahead, default=0, metavar="N",
                        help="track exactly as the live server does with --lookahead N (1-30): each frame "
                             "N frames late, its post-processing run both ways; implies --causal (no marker "
                             "prior priming)")
    parser.add_argument("--haar-every", type=_positive_int, default=None, metavar="N",
                        help="face tracker: Haar on every N-th frame, the box carried by the face's "
                             "measured shift in between (default 1: Haar on every frame)")


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    cv2.setNumThreads(1)
    if args.sample is not None:
        args.mode = "markers"
    single = len(args.inputs) == 1
    failed = 0
    total = Summary()
    try:
        TrackerConfig(mode=args.mode, markers=args.markers or "blue")
        if args.mode == "markers" and args.sample is None:
            from server.tracking.markers import load_profile

            load_profile(args.markers or "blue")
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for inp in args.inputs:
        dest = output_path(inp, args.out, single)
        try:
            s = track_one(inp, dest, args, progress=not args.quiet)
        except InputError as exc:
            print(f"error: {exc}", file=sys.stderr)
            failed += 1
            continue
        print(s.text(inp.name), file=sys.stderr)
        total.frames += s.frames
        total.faces += s.faces
        total.bad_frames += s.bad_frames
        total.seconds += s.seconds
        total.offline = total.offline or s.offline
        for k, v in s.stage_ms.items():
            total.stage_ms[k] = total.stage_ms.get(k, 0.0) + v
        print(f"wrote {dest}", file=sys.stderr)
    if len(args.inputs) > 1:
        print(total.text("total"), file=sys.stderr)
    if failed:
        print(f"{failed} of {len(args.inputs)} inputs failed", file=sys.stderr)
        return 1
    return 0
