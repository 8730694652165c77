"""Eyelid truth for the blink channels: MediaPipe FaceMesh's lid gap per frame of the dev clips.

    python -m venv /tmp/mp && /tmp/mp/bin/pip install "mediapipe==0.10.14"
    /tmp/mp/bin/python bench/make_lid_reference.py [--out tests/data/mediapipe_lids.json] [CLIPS...]
                                                   (default: data/clips/*.mp4 in $FACERELAY_SHARED or ../shared)

``../shared/data/reference`` has no eyelid points, so the blink channels (``eye_blink_l/r``) are
measured against the same model family the reference comes from: MediaPipe FaceMesh (0.10.14,
``refine_landmarks``, video mode).  Per frame and eye (the actor's own left/right): the mean of
three upper-to-lower lid landmark distances over the corner-to-corner width, or null without a
face.  The file is small (two numbers a frame) and committed, so the tests that read it need
neither MediaPipe nor a network; this script is how it was made.  MediaPipe is not a FaceRelay
dependency (see ``bench/bench_peers.py`` for why it lives in its own venv).

Every clip is checked (it exists and a frame decodes) before MediaPipe runs or anything is
written: a mistyped clip is an error, not a "0 frames" entry in the committed ``--out`` file.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))

from _shared import WHERE, shared_dir  # noqa: E402

DEFAULT_CLIPS = str(shared_dir() / "data" / "clips" / "*.mp4")
DEFAULT_OUT = ROOT / "tests" / "data" / "mediapipe_lids.json"
#: FaceMesh landmark indices: eye corners and three upper/lower lid pairs.  MediaPipe's "left eye"
#: (263/362) is on the image's right: the actor's own left eye for an unmirrored camera.
EYES = {"l": {"corners": (263, 362), "pairs": ((386, 374), (385, 380), (387, 373))},
        "r": {"corners": (33, 133), "pairs": ((159, 145), (158, 153), (160, 144))}}


def lid_gaps(path: str, face_mesh: object) -> dict[str, list[float | None]]:
    """Per frame and eye: lid gap / eye width (None without a face)."""
    out: dict[str, list[float | None]] = {"l": [], "r": []}
    cap = cv2.VideoCapture(path)
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        h, w = frame.shape[:2]
        res = face_mesh.process(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))  # type: ignore[attr-defined]
        if not res.multi_face_landmarks:
            for side in out:
                out[side].append(None)
            continue
        pts = np.array([(p.x * w, p.y * h) for p in res.multi_face_landmarks[0].landmark])
        for side, eye in EYES.items():
            a, b = eye["corners"]
            width = float(np.linalg.norm(pts[a] - pts[b]))
            gap = float(np.mean([np.linalg.norm(pts[u] - pts[d]) for u, d in eye["pairs"]]))
            out[side].append(round(gap / width, 4) if width > 0 else None)
    cap.release()
    return out


def _unreadable(path: str) -> str | None:
    """Why ``path`` is no clip to measure (None: it decodes)."""
    if not os.path.isfile(path):
        return "no such file"
    cap = cv2.VideoCapture(path)
    try:
        ok = cap.isOpened() and cap.read()[0]
    finally:
        cap.release()
    return None if ok else "cannot decode a frame (not a video?)"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("clips", nargs="*", help=f"video files (default: data/clips/*.mp4 in {WHERE})")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"JSON file to write (default: {DEFAULT_OUT})")
    args = ap.parse_args(argv)
    clips = args.clips or sorted(glob.glob(DEFAULT_CLIPS))
    if not clips:
        print(f"no clips found ({DEFAULT_CLIPS}; set FACERELAY_SHARED)", file=sys.stderr)
        return 1
    for path in clips:  # before anything runs or is written
        problem = _unreadable(path)
        if problem:
            print(f"{path}: {problem}; nothing written", file=sys.stderr)
            return 1
    if args.out.is_dir() or (args.out.parent.exists() and not args.out.parent.is_dir()):
        print(f"--out: cannot write {args.out}", file=sys.stderr)
        return 2
    try:
        import mediapipe as mp
    except ImportError:
        print("mediapipe is not installed here: see this script's docstring", file=sys.stderr)
        return 2
    data: dict[str, object] = {"about": "MediaPipe FaceMesh 0.10.14 lid gap / eye width per frame, actor's "
                                        "own left/right; made by bench/make_lid_reference.py"}
    for path in clips:
        fm = mp.solutions.face_mesh.FaceMesh(static_image_mode=False, max_num_faces=1, refine_landmarks=True)
        stem = os.path.splitext(os.path.basename(path))[0]
        data[stem] = lid_gaps(path, fm)
        fm.close()
        print(f"{stem}: {len(data[stem]['l'])} frames")  # type: ignore[index]
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(data, separators=(",", ":")) + "\n")
    except OSError as exc:
        print(f"--out: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
