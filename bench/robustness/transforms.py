"""Label-preserving transforms of a video frame AND of its reference points.

Each :class:`Transform` changes a frame (``apply(frame, index)``) and, when it moves pixels,
carries a 2x3 affine map ``matrix(w, h)`` that takes a point of the source frame to the
same point of the transformed frame (``matrix_at(w, h, index)`` for a geometry that changes
over time; :meth:`Transform.matrix_for` gives either).  Point maps work in OpenCV's pixel-centre convention
(pixel ``i`` has its centre at ``i``); :func:`transform_reference` converts the reference
(whose convention is an argument, see ``REF_PIXEL_OFFSET``) to it and back.  A point or frame
that leaves the image is dropped and counted (:class:`RefStats`), never clamped.

Mirroring also swaps the actor's left/right point names (``pupil_l`` <-> ``pupil_r``...):
after ``cv2.flip`` the actor's left eye is what an unmirrored camera shows as the right one.
Head roll, gaze and brow signals are recomputed by the scorer from the moved points, so their
conventions (roll sign flips under a mirror) follow automatically.

Pure functions of numpy arrays: no I/O, no tracker.  ``tests/test_bench_robustness.py``
checks that every geometric map and its image agree (a dot stays under its moved point).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

import cv2
import numpy as np

#: Pixel convention of the reference points: a pixel's centre is at ``i + REF_PIXEL_OFFSET``.
#: OpenCV's maps are pixel-centre (0).  Only the mirror is sensitive to it (x' = W - 1 - x vs
#: W - x: 1 px, ~0.01 IPD); scaling moves it by (s - 1) / 2 px, rotation not at all.  0 is
#: measured, not assumed: the marker clips' stickers sit on the reference points to ~0.3 px
#: (marker NME 0.003), and after a mirror they stay at 0.003 with 0 but go to 0.010 with 0.5
#: (MediaPipe's normalised x size convention).  On the marker-less clips it cannot be told
#: apart (tracker error ~4 px), and the same reference serves both sets.
REF_PIXEL_OFFSET = 0.0

Matrix = np.ndarray  # 2x3 float64 affine map, source pixel-centre -> transformed pixel-centre
Frame = np.ndarray   # H x W x 3 uint8 BGR


# -- names --------------------------------------------------------------------------------

def mirror_name(name: str) -> str:
    """The actor-side twin of a point name: ``brow_l_mid`` -> ``brow_r_mid``; centre points unchanged."""
    swap = {"l": "r", "r": "l"}
    return "_".join(swap.get(tok, tok) for tok in name.split("_"))


# -- geometric maps -------------------------------------------------------------------------

def mirror_matrix(w: int, h: int) -> Matrix:
    """``cv2.flip(frame, 1)``: pixel x goes to w - 1 - x."""
    return np.array([[-1.0, 0.0, w - 1.0], [0.0, 1.0, 0.0]])


def scaled_size(w: int, h: int, s: float) -> tuple[int, int]:
    return max(1, int(round(w * s))), max(1, int(round(h * s)))


def scale_matrix(w: int, h: int, s: float) -> Matrix:
    """``cv2.resize`` to :func:`scaled_size`: pixel centres map by (x + 0.5) * sx - 0.5."""
    wd, hd = scaled_size(w, h, s)
    sx, sy = wd / w, hd / h
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5]])


def rotation_matrix(w: int, h: int, degrees: float) -> Matrix:
    """In-plane rotation about the image centre, same size; positive = counter-clockwise on screen."""
    return cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), degrees, 1.0)


def apply_matrix(m: Matrix, pts: np.ndarray) -> np.ndarray:
    """Map N x 2 points (pixel-centre convention) through a 2x3 affine matrix."""
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    return pts @ m[:, :2].T + m[:, 2]


# -- photometric helpers (lookup tables: no per-pixel Python) --------------------------------

def gamma_lut(gamma: float) -> np.ndarray:
    """out = 255 * (in / 255) ** gamma: gamma < 1 brightens, > 1 darkens."""
    x = np.arange(256, dtype=np.float64) / 255.0
    return np.clip(np.round(255.0 * x ** gamma), 0, 255).astype(np.uint8)


def linear_lut(gain: float, offset: float = 0.0) -> np.ndarray:
    x = np.arange(256, dtype=np.float64)
    return np.clip(np.round(gain * x + offset), 0, 255).astype(np.uint8)


def contrast_lut(factor: float, pivot: float = 128.0) -> np.ndarray:
    """out = pivot + factor * (in - pivot): factor < 1 lowers contrast."""
    return linear_lut(factor, pivot * (1.0 - factor))


def apply_lut(frame: Frame, lut: np.ndarray) -> Frame:
    return cv2.LUT(frame, lut)


def apply_channel_gains(frame: Frame, gains_bgr: tuple[float, float, float]) -> Frame:
    """White-balance error: each channel scaled by its gain (clipped), via a 3-channel LUT."""
    lut = np.stack([linear_lut(g) for g in gains_bgr], axis=1).reshape(256, 1, 3)
    return cv2.LUT(frame, lut)


def add_noise(frame: Frame, sigma: float, seed: int) -> Frame:
    """Additive Gaussian noise (per pixel and channel), deterministic for a seed."""
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal(frame.shape, dtype=np.float32)
    noise *= sigma
    noise += frame
    return np.clip(noise, 0, 255, out=noise).astype(np.uint8)


def jpeg_roundtrip(frame: Frame, quality: int) -> Frame:
    ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


# -- the transform record -------------------------------------------------------------------

@dataclass(frozen=True)
class Transform:
    """One label-preserving change.  ``matrix`` is None for pixel-only (photometric) changes."""

    name: str
    description: str
    apply: Callable[[Frame, int], Frame]
    matrix: Callable[[int, int], Matrix] | None = None
    out_size: Callable[[int, int], tuple[int, int]] = field(default=lambda w, h: (w, h))
    swap_sides: bool = False
    #: temporal subsampling: only frames with index % keep_every == 0 are fed (real timestamps)
    keep_every: int = 1
    #: a geometry that changes over time (w, h, frame index) -> matrix; ``matrix`` is then unused
    matrix_at: Callable[[int, int, int], Matrix] | None = None

    def keeps(self, index: int) -> bool:
        return index % self.keep_every == 0

    def matrix_for(self, w: int, h: int, index: int) -> Matrix | None:
        """The frame ``index``'s map of source points (None: photometric only)."""
        if self.matrix_at is not None:
            return self.matrix_at(w, h, index)
        return None if self.matrix is None else self.matrix(w, h)


def _identity(frame: Frame, _i: int) -> Frame:
    return frame


def _rotate(degrees: float) -> Callable[[Frame, int], Frame]:
    def run(frame: Frame, _i: int) -> Frame:
        h, w = frame.shape[:2]
        # replicate the border: no black wedges (a hard edge the face detector could latch on)
        return cv2.warpAffine(frame, rotation_matrix(w, h, degrees), (w, h), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)
    return run


def translation_matrix(dx: float, dy: float) -> Matrix:
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])


def _shift(dx: int, dy: int) -> Callable[[Frame, int], Frame]:
    m = translation_matrix(dx, dy)

    def run(frame: Frame, _i: int) -> Frame:
        h, w = frame.shape[:2]
        return cv2.warpAffine(frame, m, (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    return run


def lean_matrix(w: int, h: int, i: int) -> Matrix:
    """The actor leans out of the view: moved right by LEAN_SHARE of the width, reached over
    LEAN_FRAMES frames and then held (the face's box passes the right edge on every dev clip)."""
    return translation_matrix(LEAN_SHARE * w * min(1.0, i / LEAN_FRAMES), 0.0)


def sway_matrix(w: int, h: int, i: int) -> Matrix:
    """The head sways: SWAY_SHARE of the width side to side every SWAY_FRAMES frames (1.5 Hz at
    30 fps), a third of that up and down at 0.7 times the rate."""
    return _sway_at(w, i)


def _sway_at(w: int, i: int) -> Matrix:
    a = SWAY_SHARE * w
    return translation_matrix(a * math.sin(2.0 * math.pi * i / SWAY_FRAMES),
                              a / 3.0 * math.sin(2.0 * math.pi * 0.7 * i / SWAY_FRAMES))


def sway_phase_matrix(phase: int) -> Callable[[int, int, int], Matrix]:
    """The same sway entered ``phase`` frames into its cycle (frame i moves as ``sway``'s frame
    i + phase): each frame's sub-pixel offset and its place in the motion change, the motion
    itself does not."""
    def matrix_at(w: int, h: int, i: int) -> Matrix:
        return _sway_at(w, i + phase)
    return matrix_at


#: lean: the final shift (share of the width) and the frames to reach it (2 s at 30 fps)
LEAN_SHARE, LEAN_FRAMES = 0.4, 60
#: sway: the amplitude (share of the width) and the period (frames)
SWAY_SHARE, SWAY_FRAMES = 0.12, 20
#: the phase-shifted sway rows (frames into the cycle): one sway is one draw of which fragile
#: frames (a squint, a fast turn behind glasses) go wrong, so its numbers swing by more than a
#: change's effect; the group "sways" (sway and these) averages over four draws
SWAY_PHASES = (3, 7, 11)


def _moving(matrix_at: Callable[[int, int, int], Matrix]) -> Callable[[Frame, int], Frame]:
    def run(frame: Frame, i: int) -> Frame:
        h, w = frame.shape[:2]
        return cv2.warpAffine(frame, matrix_at(w, h, i), (w, h), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)
    return run


def _scale(s: float) -> Callable[[Frame, int], Frame]:
    def run(frame: Frame, _i: int) -> Frame:
        h, w = frame.shape[:2]
        interp = cv2.INTER_AREA if s < 1.0 else cv2.INTER_LINEAR
        return cv2.resize(frame, scaled_size(w, h, s), interpolation=interp)
    return run


def _lut(lut: np.ndarray) -> Callable[[Frame, int], Frame]:
    return lambda frame, _i: apply_lut(frame, lut)


def _gains(g: tuple[float, float, float]) -> Callable[[Frame, int], Frame]:
    return lambda frame, _i: apply_channel_gains(frame, g)


def _noise(sigma: float) -> Callable[[Frame, int], Frame]:
    return lambda frame, i: add_noise(frame, sigma, seed=1000 + i)


def _low_light(gain: float, sigma: float) -> Callable[[Frame, int], Frame]:
    lut = linear_lut(gain)

    def run(frame: Frame, i: int) -> Frame:
        return add_noise(cv2.LUT(frame, lut), sigma, seed=2000 + i)
    return run


def _mono(frame: Frame, _i: int) -> Frame:
    return cv2.cvtColor(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)


def _side_light(far: float) -> Callable[[Frame, int], Frame]:
    """Light falling off across the frame: the left column as is, the right one x ``far``."""
    ramps: dict[int, np.ndarray] = {}

    def run(frame: Frame, _i: int) -> Frame:
        w = frame.shape[1]
        ramp = ramps.get(w)
        if ramp is None:
            ramp = ramps[w] = np.linspace(1.0, far, w, dtype=np.float32)[None, :, None]
        return np.clip(frame * ramp, 0, 255).astype(np.uint8)
    return run


def _auto_exposure(low: float, period: int) -> Callable[[Frame, int], Frame]:
    """A webcam's auto exposure hunting: the gain swings between ``low`` and 1 and back, a sine
    of ``period`` frames (frame ``i``'s gain: 1 - (1 - low) (1 - cos(2 pi i / period)) / 2)."""
    def run(frame: Frame, i: int) -> Frame:
        g = 1.0 - (1.0 - low) * 0.5 * (1.0 - math.cos(2.0 * math.pi * i / period))
        return cv2.convertScaleAbs(frame, alpha=g)
    return run


def _blur(sigma: float) -> Callable[[Frame, int], Frame]:
    return lambda frame, _i: cv2.GaussianBlur(frame, (0, 0), sigma)


def _jpeg(q: int) -> Callable[[Frame, int], Frame]:
    return lambda frame, _i: jpeg_roundtrip(frame, q)


#: white-balance errors as BGR gains: "warm" = tungsten-ish cast (blue down, red up),
#: "cool" = daylight/shade cast under an indoor white balance (blue up, red down)
WARM_GAINS = (0.78, 0.97, 1.12)
COOL_GAINS = (1.12, 0.98, 0.80)


#: pixel shifts whose rows estimate the noise floor (baseline + these, std per metric)
FLOOR_SHIFTS = ((1, 0), (0, 1), (2, 1), (-2, -3))


def build_transforms() -> dict[str, Transform]:
    """All transforms by name, the untransformed ``baseline`` first."""
    ts = [
        Transform("baseline", "untransformed clip", _identity, None),
        # whole-pixel shifts change nothing a face tracker should care about: their spread
        # around the baseline is the noise floor of every metric (see FLOOR_TRANSFORMS)
        *[Transform(f"shift{dx}x{dy}", f"moved {dx},{dy} px (exact, border replicated): noise floor",
                    _shift(dx, dy), (lambda dx, dy: lambda w, h: translation_matrix(dx, dy))(dx, dy))
          for dx, dy in FLOOR_SHIFTS],
        Transform("mirror", "horizontal flip, actor l/r names swapped", lambda f, _i: cv2.flip(f, 1),
                  mirror_matrix, swap_sides=True),
        Transform("down0.6", "whole frame resized x0.6 (INTER_AREA)", _scale(0.6),
                  lambda w, h: scale_matrix(w, h, 0.6), lambda w, h: scaled_size(w, h, 0.6)),
        Transform("up1.5", "whole frame resized x1.5 (bilinear)", _scale(1.5),
                  lambda w, h: scale_matrix(w, h, 1.5), lambda w, h: scaled_size(w, h, 1.5)),
        Transform("rot+8", "rotated 8 deg counter-clockwise about the centre, border replicated",
                  _rotate(8.0), lambda w, h: rotation_matrix(w, h, 8.0)),
        Transform("rot-8", "rotated 8 deg clockwise about the centre, border replicated",
                  _rotate(-8.0), lambda w, h: rotation_matrix(w, h, -8.0)),
        Transform("gamma0.6", "gamma 0.6 (brighter, shadows lifted)", _lut(gamma_lut(0.6))),
        Transform("gamma1.6", "gamma 1.6 (darker, shadows crushed)", _lut(gamma_lut(1.6))),
        Transform("contrast0.5", "contrast halved about mid-grey", _lut(contrast_lut(0.5))),
        Transform("noise6", "additive Gaussian noise sigma 6 (per channel)", _noise(6.0)),
        Transform("jpeg30", "JPEG quality 30 re-encode", _jpeg(30)),
        Transform("blur1.5", "Gaussian blur sigma 1.5 px", _blur(1.5)),
        Transform("warm", f"white balance warm, BGR gains {WARM_GAINS}", _gains(WARM_GAINS)),
        Transform("cool", f"white balance cool, BGR gains {COOL_GAINS}", _gains(COOL_GAINS)),
        Transform("lowlight", "gain 0.45 then noise sigma 4 (dim room, webcam)", _low_light(0.45, 4.0)),
        Transform("fps/2", "every 2nd frame only (half the frame rate, real timestamps)", _identity,
                  keep_every=2),
    ]
    # a monochrome camera (an IR webcam, a grey video): no lip colour at all; and a lamp to one
    # side; not in "all" either (EXTRA_TRANSFORMS), selected by name
    ts.append(Transform("mono", "grey image (B = G = R = its luma): a monochrome camera", _mono))
    # a lamp to one side: the light falls off across the face
    ts.append(Transform("sidelight", "brightness x 1 at the left edge falling to x 0.5 at the right (a lamp "
                        "to one side)", _side_light(0.5)))
    # a webcam's auto exposure hunting (2 s at 25 fps), a change over time, not over the frame
    ts.append(Transform("autoexposure", "gain swinging between x 1 and x 0.7 and back every 50 frames "
                        "(a webcam's auto exposure hunting)", _auto_exposure(0.7, 50)))
    # motion over time (twenty-fifth session): the actor leans out of the view past the frame's
    # right edge, or sways; by name only too
    ts.append(Transform("lean", f"moved right to {LEAN_SHARE:g} of the width over {LEAN_FRAMES} frames, then "
                        "held: the face leans out past the frame's edge", _moving(lean_matrix),
                        matrix_at=lean_matrix))
    ts.append(Transform("sway", f"swaying {SWAY_SHARE:g} of the width side to side every {SWAY_FRAMES} frames "
                        "(a third of it up and down)", _moving(sway_matrix), matrix_at=sway_matrix))
    ts += [Transform(f"sway+{p}", f"the sway entered {p} frames into its cycle (another draw of the same "
                     "motion)", _moving(sway_phase_matrix(p)), matrix_at=sway_phase_matrix(p))
           for p in SWAY_PHASES]
    # the tilted head: beyond the rot+-8 rows, where the frontal cascade and the upright ROIs
    # give out without the tracker's upright frame (server/tracking/upright.py); not in "all"
    # (its 20 rows are the means quoted since the eleventh session), selected by "tilt"
    ts += [Transform(f"rot{d:+d}", f"rotated {abs(d)} deg {'counter-' if d > 0 else ''}clockwise about the "
                     "centre, border replicated (tilted head)", _rotate(float(d)),
                     (lambda d: lambda w, h: rotation_matrix(w, h, float(d)))(d))
           for d in TILT_DEGREES]
    return {t.name: t for t in ts}


#: the "tilt" rows' rotations (degrees, + = counter-clockwise on screen)
TILT_DEGREES = (15, -15, 22, -22, 30, -30)
TILT_TRANSFORMS: tuple[str, ...] = tuple(f"rot{d:+d}" for d in TILT_DEGREES)
TRANSFORMS: dict[str, Transform] = build_transforms()
#: rows selected by name only, in neither "all" nor "tilt"
SWAY_TRANSFORMS: tuple[str, ...] = ("sway", *(f"sway+{p}" for p in SWAY_PHASES))
EXTRA_TRANSFORMS: tuple[str, ...] = ("mono", "sidelight", "autoexposure", "lean", *SWAY_TRANSFORMS)
FLOOR_TRANSFORMS: tuple[str, ...] = tuple(f"shift{dx}x{dy}" for dx, dy in FLOOR_SHIFTS)


# -- references --------------------------------------------------------------------------------

@dataclass
class RefStats:
    """What a transform did to a reference: points/frames that left the image are dropped."""

    frames_in: int = 0
    frames_kept: int = 0
    points_dropped: int = 0
    frames_dropped_pupil_out: int = 0
    frames_skipped_temporal: int = 0


def transform_points(points: Mapping[str, Iterable[float]], m: Matrix | None, swap_sides: bool,
                     size_out: tuple[int, int], offset: float = REF_PIXEL_OFFSET
                     ) -> tuple[dict[str, list[float]], int]:
    """Move named points (convention: pixel centre at ``i + offset``) through ``m``.

    Returns the moved points (names swapped when ``swap_sides``) and how many were dropped
    because they left the transformed image (the area of its pixels: pixel centres
    -0.5 .. w - 0.5 in OpenCV's convention).
    """
    names = list(points)
    if not names:
        return {}, 0
    arr = np.array([list(points[n]) for n in names], dtype=np.float64)
    if m is not None:
        arr = apply_matrix(m, arr - offset) + offset
    w, h = size_out
    # inside the image, with the reference's half-pixel convention taken into account
    lo, hi_x, hi_y = offset - 0.5, w - 0.5 + offset, h - 0.5 + offset
    out: dict[str, list[float]] = {}
    dropped = 0
    for n, (x, y) in zip(names, arr):
        if not (lo <= x <= hi_x and lo <= y <= hi_y):
            dropped += 1
            continue
        out[mirror_name(n) if swap_sides else n] = [round(float(x), 2), round(float(y), 2)]
    return out, dropped


def transform_box(box: list[float] | None, m: Matrix | None, size_out: tuple[int, int],
                  offset: float = REF_PIXEL_OFFSET) -> list[float] | None:
    """Axis-aligned bounds of a moved [x, y, w, h] box, clipped to the image."""
    if box is None or m is None:
        return None if box is None else list(box)
    x, y, bw, bh = box
    corners = np.array([[x, y], [x + bw, y], [x, y + bh], [x + bw, y + bh]], dtype=np.float64)
    c = apply_matrix(m, corners - offset) + offset
    w, h = size_out
    x0, y0 = max(0.0, c[:, 0].min()), max(0.0, c[:, 1].min())
    x1, y1 = min(float(w), c[:, 0].max()), min(float(h), c[:, 1].max())
    if x1 <= x0 or y1 <= y0:
        return None
    return [round(x0, 1), round(y0, 1), round(x1 - x0, 1), round(y1 - y0, 1)]


def transform_reference(ref: dict, t: Transform,
                        signals: Callable[[dict], dict] | None = None,
                        offset: float = REF_PIXEL_OFFSET,
                        max_frames: int | None = None) -> tuple[dict, RefStats]:
    """The reference of the transformed clip, in the scorer's JSON format.

    Frames whose pupil (the scorer's normaliser) left the image are dropped from the
    reference (the scorer then ignores the prediction there too) and counted; other points
    that left it are dropped and counted.  Temporal transforms and ``max_frames`` keep only
    the frames that are fed.  ``signals`` (``common.signals``) recomputes the per-frame
    signal field when given (the scorer itself recomputes them from the points).
    """
    w, h = int(ref["width"]), int(ref["height"])
    size_out = t.out_size(w, h)
    stats = RefStats()
    frames = []
    for fr in ref["frames"]:
        i = int(fr["i"])
        if max_frames is not None and i >= max_frames:
            continue
        stats.frames_in += 1
        if not t.keeps(i):
            stats.frames_skipped_temporal += 1
            continue
        new = dict(fr)
        m = t.matrix_for(w, h, i)
        if fr.get("face") is not None:
            pts, dropped = transform_points(fr.get("points") or {}, m, t.swap_sides, size_out, offset)
            stats.points_dropped += dropped
            if "pupil_l" not in pts or "pupil_r" not in pts:
                stats.frames_dropped_pupil_out += 1
                continue
            new["points"] = pts
            new["face"] = transform_box(fr["face"], m, size_out, offset)
            if new["face"] is None:  # box left the image but both pupils did not: keep a face
                new["face"] = [0.0, 0.0, float(size_out[0]), float(size_out[1])]
            if signals is not None:
                new["signals"] = {k: (None if v is None else round(float(v), 4))
                                  for k, v in signals(pts).items()}
        frames.append(new)
    stats.frames_kept = len(frames)
    out = dict(ref)
    out.update(width=size_out[0], height=size_out[1], frames=frames, transform=t.name)
    return out, stats


def parse_names(text: str | None, known: Mapping[str, Transform]) -> list[str]:
    """``--transforms a,b`` -> names; ``all`` (or None) = every one but the tilt rows and the
    :data:`EXTRA_TRANSFORMS`, ``tilt`` = the tilt rows (:data:`TILT_TRANSFORMS`), ``sways`` = the
    four sway draws (:data:`SWAY_TRANSFORMS`), each usable in
    the list; ValueError on unknown names."""
    default = [n for n in known if n not in TILT_TRANSFORMS and n not in EXTRA_TRANSFORMS]
    if text is None or text.strip() in ("", "all"):
        return default
    groups = {"all": default, "tilt": [n for n in TILT_TRANSFORMS if n in known],
              "sways": [n for n in SWAY_TRANSFORMS if n in known]}
    names: list[str] = []
    for s in (s.strip() for s in text.split(",")):
        for n in groups.get(s, [s] if s else []):
            if n not in names:
                names.append(n)
    bad = [n for n in names if n not in known]
    if bad:
        raise ValueError(f"unknown transform(s) {', '.join(bad)}; known: {', '.join(known)}")
    if "baseline" not in names:
        names.insert(0, "baseline")
    return names


def roll_degrees(pupil_l: np.ndarray, pupil_r: np.ndarray) -> float:
    """The scorer's head roll: angle of pupil_r -> pupil_l (for tests and checks)."""
    d = np.asarray(pupil_l, float) - np.asarray(pupil_r, float)
    return math.degrees(math.atan2(d[1], d[0]))
