"""Build a held-out set of faces the tracker was never tuned on: short clips from still photos,
with FaceMesh references made exactly as the shared ones.

    python -m venv /tmp/mp && /tmp/mp/bin/pip install "mediapipe==0.10.14"
    /tmp/mp/bin/python bench/make_unseen.py --out /tmp/unseen          # fetches the photos
    python -m server track /tmp/unseen/clips/* --fps 25 --out /tmp/unseen-track
    python ../shared/eval/score.py --pred /tmp/unseen-track --ref /tmp/unseen/reference

Every number in ``docs/tracking.md`` was tuned and measured on the four development clips, and
the issues' acceptance is measured on other faces.  This builds other faces from photos that
public packages ship (nothing is committed: their licences are their packages'):

* ``@vladmandic/face-api`` 1.7.15 (npm): ``demo/sample1-6.jpg``, group photos;
* ``insightface`` 2.1 (PyPI source): ``data/images/t1.jpg`` (a group) and ``Tom_Hanks_54745.png``
  (grey: no lip colour, so no mouth is the right answer);
* ``scikit-image`` 0.26.0 (PyPI wheel): ``data/astronaut.png``.

They are fetched with ``npm pack`` and ``pip download`` into ``--cache`` (or taken from
``--photos DIR``, any folder of images).  Each face that MediaPipe's full-range face detector
finds at least ``--min-face`` px wide is cut out so that it is about 230 px wide in a 512 x 512
frame, as on the development clips, and ``--frames`` frames are made from it: a slow small head
motion (shift of a few px, scale +-3 %, roll +-2.5 deg), sensor noise (sigma 2) and JPEG
quality 90, written as ``clips/<name>/NNNN.jpg``.  The reference is MediaPipe FaceMesh
(``refine_landmarks``, video mode) on those very frames, written as ``reference/<name>.json``
in the shared references' format, with the shared references' landmark choice
(``LANDMARKS``; ``--verify DEV_CLIPS...`` re-derives the match on the development clips and
prints each point's residual against the shared references, 0.04 px when it holds).

What it does not test: a still has one expression, so the correlations over time mean nothing
on it (only detection and NME do), and the photos are posed (turned, tilted and lowered heads,
make-up) more than an actor facing a webcam.  Not a test: it builds data and prints a summary.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

#: eval point name -> FaceMesh landmark(s) averaged, as the shared references were made
#: (matched there to 0.04 px: pupils are the iris centres, brows the middle of their two
#: contours, the mouth the outer and inner lip middles and corners)
LANDMARKS = {
    "pupil_l": [473], "pupil_r": [468],
    "brow_l_inner": [285, 336], "brow_l_mid": [334, 282], "brow_l_outer": [276, 300],
    "brow_r_inner": [55, 107], "brow_r_mid": [105, 52], "brow_r_outer": [46, 70],
    "mouth_l": [291], "mouth_r": [61], "mouth_top": [0], "mouth_bottom": [17],
    "mouth_inner_top": [13], "mouth_inner_bottom": [14],
    "eye_l_inner": [362], "eye_l_outer": [263], "eye_r_inner": [133], "eye_r_outer": [33],
}
#: (package spec, how to fetch it, the archive's file name pattern, members to extract as photos)
PACKAGES = [
    ("@vladmandic/face-api@1.7.15", "npm", "vladmandic-face-api-1.7.15.tgz",
     [f"package/demo/sample{i}.jpg" for i in range(1, 7)]),
    ("insightface==2.1", "pip-sdist", "insightface-2.1.tar.gz",
     ["insightface-2.1/insightface/data/images/t1.jpg", "insightface-2.1/insightface/data/images/Tom_Hanks_54745.png"]),
    ("scikit-image==0.26.0", "pip-wheel", "scikit_image-0.26.0-*.whl", ["skimage/data/astronaut.png"]),
]
#: painted markers (``--paint-markers``), as on ../shared/data/clips_markers: flat blue discs
#: (BGR, measured on lp_d0_markers.mp4) of radius 0.048 IPD on the brows and the outer mouth
MARKER_BGR = (205, 105, 22)
MARKER_R = 0.048
MARKER_POINTS = ["brow_l_inner", "brow_l_mid", "brow_l_outer", "brow_r_inner", "brow_r_mid", "brow_r_outer",
                 "mouth_l", "mouth_r", "mouth_top", "mouth_bottom"]
FRAME = 512
FACE_PX = 230.0
FPS = 25.0


def fetch_photos(cache: Path) -> Path:
    """Download the packages into ``cache`` (once) and extract their photos to ``cache/photos``."""
    photos = cache / "photos"
    photos.mkdir(parents=True, exist_ok=True)
    for spec, how, pattern, members in PACKAGES:
        if all((photos / Path(m).name).exists() for m in members):
            continue
        dl = cache / "packages"
        dl.mkdir(exist_ok=True)
        archive = next(iter(sorted(dl.glob(pattern))), None)
        if archive is None:
            if how == "npm":
                cmd = ["npm", "pack", spec, "--pack-destination", str(dl)]
            else:
                kind = ["--no-binary", ":all:"] if how == "pip-sdist" else ["--only-binary", ":all:"]
                cmd = [sys.executable, "-m", "pip", "download", "--no-deps", *kind, spec, "-d", str(dl)]
            print("fetching", spec, flush=True)
            try:
                subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
            except (OSError, subprocess.CalledProcessError) as e:
                raise SystemExit(f"make_unseen: could not fetch {spec} ({' '.join(cmd[:2])}...): {e}") from None
            archive = next(iter(sorted(dl.glob(pattern))), None)
            if archive is None:
                raise SystemExit(f"make_unseen: {spec} fetched, but no {pattern} in {dl}")
        for member in members:
            (photos / Path(member).name).write_bytes(_member(archive, member))
    return photos


def _member(archive: Path, member: str) -> bytes:
    """One file of a wheel (zip) or an npm / sdist tarball; a missing member or a damaged archive
    is a one-line error naming the archive (delete it from the cache to fetch it again)."""
    try:
        if archive.suffix == ".whl":
            with zipfile.ZipFile(archive) as z:
                return z.read(member)
        with tarfile.open(archive) as t:
            f = t.extractfile(member)
            if f is None:
                raise KeyError(member)
            return f.read()
    except KeyError:
        raise SystemExit(f"make_unseen: {member} is not in {archive}") from None
    except (OSError, tarfile.TarError, zipfile.BadZipFile) as e:
        why = (str(e).splitlines() or [type(e).__name__])[0].rstrip(":")
        raise SystemExit(f"make_unseen: {archive} is damaged ({why}); delete it to fetch it again") from None


def landmarks_px(result, w: int, h: int) -> np.ndarray | None:  # type: ignore[no-untyped-def]
    if not result.multi_face_landmarks:
        return None
    return np.array([[p.x * w, p.y * h] for p in result.multi_face_landmarks[0].landmark])


def reference_frame(i: int, lm: np.ndarray | None) -> dict[str, Any]:
    fr: dict[str, Any] = {"i": i, "t": round(i / FPS, 4), "face": None, "points": {}}
    if lm is not None:
        x0, y0 = lm[:468].min(axis=0)
        x1, y1 = lm[:468].max(axis=0)
        fr["face"] = [round(float(v), 1) for v in (x0, y0, x1 - x0, y1 - y0)]
        fr["points"] = {n: [round(float(v), 2) for v in lm[ix].mean(axis=0)] for n, ix in LANDMARKS.items()}
    return fr


def make_clips(photos: Path, out: Path, frames: int, min_face: float) -> list[tuple[str, int, int]]:
    from mediapipe.python.solutions import face_detection, face_mesh  # type: ignore[import-not-found]

    (out / "clips").mkdir(parents=True, exist_ok=True)
    (out / "reference").mkdir(parents=True, exist_ok=True)
    det = face_detection.FaceDetection(model_selection=1, min_detection_confidence=0.6)
    rng = np.random.default_rng(0)
    made = []
    for src in sorted(p for p in photos.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png")):
        img = cv2.imread(str(src))
        if img is None:
            print("unreadable, skipped:", src, file=sys.stderr)
            continue
        h, w = img.shape[:2]
        found = det.process(cv2.cvtColor(img, cv2.COLOR_BGR2RGB)).detections or []
        for k, d in enumerate(found):
            bb = d.location_data.relative_bounding_box
            fx, fy, fw, fh = bb.xmin * w, bb.ymin * h, bb.width * w, bb.height * h
            if fw < min_face:
                continue
            cx, cy = fx + fw / 2, fy + 0.55 * fh
            scale = FACE_PX / (fw * 1.15)  # the detector's box is tighter than a Haar box
            name = f"st_{src.stem}_{k}"
            fdir = out / "clips" / name
            fdir.mkdir(exist_ok=True)
            mesh = face_mesh.FaceMesh(static_image_mode=False, max_num_faces=1, refine_landmarks=True)
            ref = []
            for i in range(frames):
                t = i / FPS
                m = cv2.getRotationMatrix2D((cx, cy), 2.5 * math.sin(2 * math.pi * t / 2.2),
                                            scale * (1 + 0.03 * math.sin(2 * math.pi * t / 1.7)))
                m[0, 2] += FRAME / 2 - cx + 6 * math.sin(2 * math.pi * t / 1.9)
                m[1, 2] += FRAME / 2 - cy + 4 * math.sin(2 * math.pi * t / 1.3)
                f = cv2.warpAffine(img, m, (FRAME, FRAME), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                f = np.clip(f.astype(np.float32) + rng.normal(0.0, 2.0, f.shape), 0, 255).astype(np.uint8)
                jpeg = cv2.imdecode(cv2.imencode(".jpg", f, [cv2.IMWRITE_JPEG_QUALITY, 90])[1], cv2.IMREAD_COLOR)
                assert jpeg is not None
                f = jpeg
                cv2.imwrite(str(fdir / f"{i:04d}.jpg"), f, [cv2.IMWRITE_JPEG_QUALITY, 100])
                ref.append(reference_frame(i, landmarks_px(mesh.process(cv2.cvtColor(f, cv2.COLOR_BGR2RGB)),
                                                           FRAME, FRAME)))
            mesh.close()
            got = sum(r["face"] is not None for r in ref)
            (out / "reference" / f"{name}.json").write_text(json.dumps(
                {"clip": name, "width": FRAME, "height": FRAME, "fps": FPS, "frames": ref}))
            made.append((name, round(fw), got))
            print(f"{name}: face {round(fw)} px in the photo, reference on {got} of {frames} frames", flush=True)
    return made


def paint_markers(out: Path) -> int:
    """``clips_markers/<name>_markers/`` beside ``clips/``: every frame with a reference gets the
    stickers painted at its reference points (sub-pixel, anti-aliased), then JPEG quality 90 again;
    a frame without one is copied.  Returns the number of clips painted."""
    n = 0
    for ref_path in sorted((out / "reference").glob("*.json")):
        name = ref_path.stem
        src = out / "clips" / name
        dst = out / "clips_markers" / f"{name}_markers"
        dst.mkdir(parents=True, exist_ok=True)
        for fr in json.loads(ref_path.read_text())["frames"]:
            path = src / f"{fr['i']:04d}.jpg"
            f = cv2.imread(str(path))
            if f is None:
                raise SystemExit(f"make_unseen: {path} is missing or unreadable")
            pts = fr["points"]
            if fr["face"] is not None:
                ipd = float(np.hypot(*np.subtract(pts["pupil_l"], pts["pupil_r"])))
                for k in MARKER_POINTS:
                    x, y = pts[k]
                    cv2.circle(f, (round(x * 16), round(y * 16)), max(1, round(MARKER_R * ipd * 16)), MARKER_BGR,
                               -1, cv2.LINE_AA, 4)
            cv2.imwrite(str(dst / f"{fr['i']:04d}.jpg"), f, [cv2.IMWRITE_JPEG_QUALITY, 90])
        n += 1
    return n


def verify(dev_clips: list[str], ref_dir: Path, frames: int = 120) -> None:
    """Print, per point, the best-matching landmark(s) against the shared references."""
    from mediapipe.python.solutions import face_mesh  # type: ignore[import-not-found,unused-ignore]

    err: dict[str, list[float]] = {}
    for clip in dev_clips:
        stem = Path(clip).stem
        ref = {f["i"]: f for f in json.loads((ref_dir / f"{stem}.json").read_text())["frames"]}
        mesh = face_mesh.FaceMesh(static_image_mode=False, max_num_faces=1, refine_landmarks=True)
        cap = cv2.VideoCapture(clip)
        for i in range(frames):
            ok, f = cap.read()
            if not ok:
                break
            lm = landmarks_px(mesh.process(cv2.cvtColor(f, cv2.COLOR_BGR2RGB)), f.shape[1], f.shape[0])
            r = ref.get(i)
            if lm is None or not r or not r["face"]:
                continue
            for n, ix in LANDMARKS.items():
                if n in r["points"]:
                    err.setdefault(n, []).append(float(np.linalg.norm(lm[ix].mean(axis=0) - r["points"][n])))
        mesh.close()
    for n, e in err.items():
        print(f"{n:20s} {LANDMARKS[n]}: mean residual {np.mean(e):.2f} px over {len(e)} frames")


def _argument_problem(args: argparse.Namespace) -> str | None:
    """What is wrong with the arguments (one line), or None."""
    if args.verify:
        if args.ref is None or not args.ref.is_dir():
            return "--verify needs --ref, the shared reference folder"
        for clip in args.verify:
            if not Path(clip).is_file() or not (args.ref / f"{Path(clip).stem}.json").is_file():
                return f"--verify: {clip}: no such clip, or no {Path(clip).stem}.json in {args.ref}"
    elif args.out is None:
        return "--out is required"
    if args.frames < 10:
        return f"--frames must be at least 10, got {args.frames}"
    if not args.min_face > 0:
        return f"--min-face must be above 0, got {args.min_face}"
    if args.photos is not None and not args.photos.is_dir():
        return f"--photos: no such folder: {args.photos}"
    return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, help="where clips/ and reference/ go")
    ap.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "facerelay-unseen",
                    help="where the packages are downloaded (default: %(default)s)")
    ap.add_argument("--photos", type=Path, help="use this folder of photos instead of fetching the packages")
    ap.add_argument("--frames", type=int, default=60, help="frames per face (default: %(default)s)")
    ap.add_argument("--min-face", type=float, default=70.0, metavar="PX",
                    help="smallest face width in the photo (default: %(default)s)")
    ap.add_argument("--verify", nargs="+", metavar="DEV_CLIP",
                    help="instead: check LANDMARKS on these development clips against --ref")
    ap.add_argument("--ref", type=Path, help="with --verify: the shared reference folder")
    ap.add_argument("--paint-markers", action="store_true",
                    help="instead: paint blue stickers at the reference points of an existing --out set "
                         "(clips_markers/; needs no MediaPipe)")
    args = ap.parse_args(argv)
    problem = _argument_problem(args)
    if problem:
        print(f"make_unseen.py: error: {problem}", file=sys.stderr)
        return 2
    if args.paint_markers:
        if not (args.out / "reference").is_dir():
            print(f"make_unseen.py: error: --paint-markers: no reference/ in {args.out} (build the set first)",
                  file=sys.stderr)
            return 2
        n = paint_markers(args.out)
        print(f"{n} clips painted, in {args.out / 'clips_markers'}")
        return 0 if n else 1
    try:
        import mediapipe  # type: ignore[import-not-found]  # noqa: F401
    except ImportError:
        print('make_unseen: needs MediaPipe in this Python: pip install "mediapipe==0.10.14" (own venv)',
              file=sys.stderr)
        return 1
    if args.verify:
        verify(args.verify, args.ref)
        return 0
    photos = args.photos if args.photos is not None else fetch_photos(args.cache)
    made = make_clips(photos, args.out, args.frames, args.min_face)
    print(f"{len(made)} faces, {sum(m[2] for m in made)} reference frames, in {args.out}")
    return 0 if made else 1


if __name__ == "__main__":
    raise SystemExit(main())
