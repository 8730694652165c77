"""A deterministic synthetic actor: an animated drawn face with exact ground truth.

The face is built in *local* coordinates (1 unit = 1 pixel of a nominal 480-pixel-high frame,
origin at the face centre, x towards the actor's LEFT = image right, y down) and mapped to the
image by a similarity transform (head scale, roll, translation).  The shaded skin/hair/neck is
pre-rendered once into a template and warped per frame; eyes, brows, mouth and markers are drawn
per frame with cv2 primitives at sub-pixel precision, then global lighting and camera noise are
applied.  Everything is a function of (seed, frame index) only.

Geometry (local units, IPD = 80):
- pupils at (+-40, -22) + gaze * 19 (the eye opening's half width) in x;
- brows: inner/mid/outer at x = +-18/40/62, raised by ``raise * 0.15 * IPD``;
- mouth: centre y = 62, corner half-width 30 * (1 + 0.3 * mouth_wide), outer gap grows by
  ``mouth_open * 0.5 * IPD`` (the protocol's channel definitions hold exactly for the truth).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import cv2
import numpy as np

from server.sources.synthetic_script import NEUTRAL_PARAMS, SCRIPTS

log = logging.getLogger(__name__)

#: Sticker colours (BGR) of the marker presets.
MARKER_PRESETS_BGR: dict[str, tuple[int, int, int]] = {
    "blue": (210, 100, 20),
    "green": (50, 200, 40),
    "magenta": (200, 40, 210),
    "yellow": (20, 215, 235),
}


def _bgr_to_hsv(bgr: tuple[int, int, int]) -> tuple[int, int, int]:
    px = cv2.cvtColor(np.uint8([[bgr]]), cv2.COLOR_BGR2HSV)[0, 0]
    return int(px[0]), int(px[1]), int(px[2])


#: The same presets in OpenCV HSV (H 0..179, S and V 0..255).
MARKER_PRESETS_HSV: dict[str, tuple[int, int, int]] = {k: _bgr_to_hsv(v) for k, v in MARKER_PRESETS_BGR.items()}

MARKER_LAYOUTS: dict[str, tuple[str, ...]] = {
    "3+3+4": ("brow_l_inner", "brow_l_mid", "brow_l_outer", "brow_r_inner", "brow_r_mid", "brow_r_outer",
              "mouth_l", "mouth_r", "mouth_top", "mouth_bottom"),
    "2+2+2": ("brow_l_inner", "brow_l_outer", "brow_r_inner", "brow_r_outer", "mouth_l", "mouth_r"),
}

# ---- geometry constants (local units) -------------------------------------------------------
IPD = 80.0
FACE_AXES = (95.0, 125.0)
EYE_Y = -22.0
EYE_CX = 40.0
EYE_HALF_W = 19.0
EYE_UP_H = 9.5
EYE_LO_H = 6.0
IRIS_R = 7.5
PUPIL_R = 3.0
BROW_X = (18.0, 40.0, 62.0)           # inner, mid, outer
BROW_Y = (-50.0, -56.0, -52.0)
BROW_THICK = (9.0, 8.0, 4.5)
BROW_RAISE = 0.15 * IPD
MOUTH_Y = 62.0
MOUTH_HALF_W = 30.0
LIP_UP = 7.0
LIP_LO = 8.5
MOUTH_GAP = 0.5 * IPD
SMILE_RAISE = 0.15 * IPD  # corner raise at mouth_smile = 1 (the channel's scale)
MARKER_R = 4.5
# template extent (local units)
_TX0, _TX1, _TY0, _TY1 = -135.0, 135.0, -172.0, 200.0

# ---- colours (BGR, before lighting) ------------------------------------------------------------
SKIN = np.array([150.0, 180.0, 222.0])
HAIR = (32, 38, 48)
BROW_COL = (34, 40, 52)
LIP_COL = (80, 62, 178)
LIP_UP_COL = (74, 54, 165)
MOUTH_IN_COL = (40, 30, 70)
SCLERA = (228, 232, 236)
IRIS = (70, 95, 60)
PUPIL = (15, 15, 18)
LASH = (28, 28, 36)
SHIRT = (92, 100, 108)         # low saturation: never marker-coloured

_Tf = Callable[[np.ndarray], np.ndarray]   # local (N, 2) -> image (N, 2)
_SHIFT = 4                      # sub-pixel bits for cv2 drawing
_SCALE = float(1 << _SHIFT)
_GAIN_UNIT = 96.0              # lighting gain 1.0 as a uint8 value (max gain 2.65)


@dataclass
class ActorTruth:
    """Exact ground truth of one rendered frame (source pixels; actor's own left/right)."""

    t: float
    points: dict[str, tuple[float, float]]
    params: dict[str, float]
    face_box: tuple[float, float, float, float]
    markers: dict[str, tuple[float, float]]
    frame: int = 0
    #: (x, y, w, h) of the marker-coloured distractor object, when drawn
    distractor: tuple[float, float, float, float] | None = None
    #: colour (BGR) of the brow and mouth markers, when drawn
    marker_colors: dict[str, tuple[int, int, int]] = field(default_factory=dict)


def _resolve_marker_colours(markers: bool | str | dict[str, str]) -> dict[str, tuple[int, int, int]]:
    if markers is False or markers is None:
        return {}
    if markers is True:
        markers = "blue"
    if isinstance(markers, str):
        markers = {"brows": markers, "mouth": markers}
    if not isinstance(markers, dict) or set(markers) - {"brows", "mouth"}:
        raise ValueError(f"markers must be False, a preset name or {{'brows': .., 'mouth': ..}}, got {markers!r}")
    out: dict[str, tuple[int, int, int]] = {}
    for group, colour in markers.items():
        if colour not in MARKER_PRESETS_BGR:
            raise ValueError(f"unknown marker colour {colour!r}; presets: {sorted(MARKER_PRESETS_BGR)}")
        out[group] = MARKER_PRESETS_BGR[colour]
    return out


def _window(v: np.ndarray, lo: float, hi: float, soft: float) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-(v - lo) / soft)) * 1.0 / (1.0 + np.exp((v - hi) / soft))


def _gauss(x: np.ndarray, y: np.ndarray, cx: float, cy: float, sx: float, sy: float) -> np.ndarray:
    return np.exp(-(((x - cx) / sx) ** 2 + ((y - cy) / sy) ** 2) * 0.5)


def _render_template(res: float) -> tuple[np.ndarray, np.ndarray]:
    """Shaded head (hair, ears, neck, face skin, nose) at ``res`` template pixels per local unit."""
    w = int(math.ceil((_TX1 - _TX0) * res))
    h = int(math.ceil((_TY1 - _TY0) * res))
    xs = (np.arange(w, dtype=np.float32) + 0.5) / res + _TX0
    ys = (np.arange(h, dtype=np.float32) + 0.5) / res + _TY0
    x, y = np.meshgrid(xs, ys)
    img = np.zeros((h, w, 3), np.float32)
    mask = np.zeros((h, w), bool)

    hair = ((x / 112.0) ** 2 + ((y + 32.0) / 138.0) ** 2) <= 1.0
    img[hair] = HAIR
    img[hair] *= (0.8 + 0.4 * _gauss(x, y, -30, -120, 60, 40))[hair, None]
    mask |= hair
    neck = (np.abs(x) <= 46.0) & (y >= 40.0)
    shade_neck = (0.55 + 0.25 * np.clip((y - 110.0) / 80.0, 0, 1)) * (1.0 - 0.25 * (np.abs(x) / 46.0) ** 2)
    img[neck] = SKIN * shade_neck[neck, None]
    mask |= neck
    ears = (((np.abs(x) - 96.0) / 13.0) ** 2 + ((y + 2.0) / 26.0) ** 2) <= 1.0
    img[ears] = SKIN * 0.78
    mask |= ears

    a, b = FACE_AXES
    r2 = (x / a) ** 2 + (y / b) ** 2
    face = r2 <= 1.0
    nz = np.sqrt(np.clip(1.0 - r2, 0.0, 1.0))
    shade = 0.6 + 0.4 * nz ** 0.6
    ax = np.abs(x)
    shade *= 1.0 - 0.30 * _gauss(ax, y, EYE_CX, EYE_Y - 3.0, 21.0, 13.0)                   # eye sockets
    shade *= 1.0 + 0.10 * np.exp(-0.5 * (x / 6.0) ** 2) * _window(y, -40.0, 38.0, 3.0)    # nose bridge
    shade *= 1.0 - 0.16 * np.exp(-0.5 * ((ax - 14.0) / 4.5) ** 2) * _window(y, 0.0, 44.0, 3.0)  # nose sides
    shade *= 1.0 + 0.10 * _gauss(x, y, 0.0, 36.0, 7.0, 5.0)                               # nose tip
    shade *= 1.0 - 0.22 * _gauss(x, y, 0.0, 48.0, 13.0, 2.5)                              # under the nose
    shade *= 1.0 + 0.06 * _gauss(ax, y, 50.0, 18.0, 18.0, 14.0)                           # cheekbones
    shade *= 1.0 + 0.06 * _gauss(x, y, 0.0, -85.0, 40.0, 20.0)                            # forehead
    shade *= 1.0 - 0.10 * _gauss(x, y, 0.0, 92.0, 18.0, 4.0)                              # under the lip
    img[face] = SKIN * shade[face, None]
    mask |= face
    img = np.clip(img, 0, 255).astype(np.uint8)
    # nostrils
    for sx in (-1.0, 1.0):
        c = (int(round((sx * 9.0 - _TX0) * res * _SCALE)), int(round((44.5 - _TY0) * res * _SCALE)))
        cv2.ellipse(img, c, (int(5.0 * res * _SCALE), int(2.6 * res * _SCALE)), 0, 0, 360,
                    (45, 55, 85), -1, cv2.LINE_AA, _SHIFT)
    return img, mask.astype(np.uint8) * 255


def _render_background(w: int, h: int, seed: int) -> np.ndarray:
    """A plain room: a wall gradient, a soft door frame and a shelf; low contrast (no face-like clutter)."""
    rng = np.random.default_rng([seed, 0xBA6])
    top = np.array([150.0, 155.0, 150.0]) + rng.uniform(-15, 15, 3)
    bot = np.array([110.0, 120.0, 125.0]) + rng.uniform(-15, 15, 3)
    ramp = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None, None]
    img = (top * (1.0 - ramp) + bot * ramp).astype(np.float32) * np.ones((1, w, 1), np.float32)
    s = h / 480.0
    dx = int(w * rng.uniform(0.04, 0.1))
    cv2.rectangle(img, (dx, int(60 * s)), (dx + int(90 * s), h), (125, 130, 140), -1)
    cv2.rectangle(img, (w - dx - int(120 * s), int(150 * s)), (w - dx, int(160 * s)), (95, 105, 120), -1)
    img = cv2.GaussianBlur(img, (0, 0), 3.0 * s)
    return np.clip(img, 0, 255).astype(np.uint8)


class SyntheticActor:
    """A deterministic animated face source with exact ground truth (see module docstring)."""

    def __init__(self, width: int = 640, height: int = 480, fps: float = 30.0, seed: int = 0, *,
                 markers: bool | str | dict[str, str] = False,
                 marker_layout: str = "3+3+4",
                 hidden_markers: dict[str, tuple[int, int]] | None = None,
                 distractor: bool = False, noise: float = 2.0, lighting: bool = True,
                 script: str = "default") -> None:
        if not (16 <= int(width) <= 8192 and 16 <= int(height) <= 8192):
            raise ValueError(f"frame size must be within 16..8192 pixels, got {width}x{height}")
        if not (fps > 0 and math.isfinite(fps)):
            raise ValueError(f"fps must be positive, got {fps}")
        if script not in SCRIPTS:
            raise ValueError(f"unknown script {script!r}; known: {sorted(SCRIPTS)}")
        if marker_layout not in MARKER_LAYOUTS:
            raise ValueError(f"unknown marker_layout {marker_layout!r}; known: {sorted(MARKER_LAYOUTS)}")
        if noise < 0:
            raise ValueError(f"noise must be >= 0, got {noise}")
        self.width = int(width)
        self.height = int(height)
        self.fps = float(fps)
        self.seed = int(seed)
        self.noise = float(noise)
        self.lighting = bool(lighting)
        self.script_name = script
        self.marker_colors = _resolve_marker_colours(markers)
        self.marker_names: tuple[str, ...] = MARKER_LAYOUTS[marker_layout] if self.marker_colors else ()
        self.hidden_markers: dict[str, tuple[int, int]] = {}
        for name, rng_ in (hidden_markers or {}).items():
            if name not in MARKER_LAYOUTS["3+3+4"]:
                raise ValueError(f"hidden marker {name!r} is not a marker point")
            first, last = int(rng_[0]), int(rng_[1])
            self.hidden_markers[name] = (first, last)
        self.distractor = bool(distractor)
        self._script, self.duration = SCRIPTS[script](self.seed)
        self.n_frames = max(1, int(round(self.duration * self.fps)))
        #: local units -> pixels at head_scale 1
        self.unit = self.height / 480.0
        self.centre = (self.width / 2.0, self.height * 0.47)
        self._res = max(0.5, self.unit * 1.1)
        self._tpl, self._tpl_mask = _render_template(self._res)
        self._bg = _render_background(self.width, self.height, self.seed)
        self._noise_bank: np.ndarray | None = None
        self._ramp_x: np.ndarray | None = None
        self._ramp_y: np.ndarray | None = None
        log.debug("synthetic actor %dx%d@%g seed=%d script=%s (%d frames), markers=%s",
                  self.width, self.height, self.fps, self.seed, script, self.n_frames, self.marker_names)

    # ---- parameters ---------------------------------------------------------------------------
    def script_params(self, i: int) -> dict[str, float]:
        """The script's full parameter dict at frame ``i`` (frames wrap around the loop)."""
        t = (i % self.n_frames) / self.fps
        return self._script(t)

    def _complete(self, params: dict[str, float]) -> dict[str, float]:
        """Fill in defaults and convert pixel head position (head_x/head_y) to nominal offsets."""
        p = dict(NEUTRAL_PARAMS)
        unknown = set(params) - set(NEUTRAL_PARAMS) - {"head_x", "head_y"}
        if unknown:
            raise ValueError(f"unknown actor parameters: {sorted(unknown)}")
        for k, v in params.items():
            if not math.isfinite(float(v)):
                raise ValueError(f"parameter {k} must be finite, got {v}")
            p[k] = float(v)
        if "head_x" in params:
            p["head_dx"] = (float(params["head_x"]) - self.centre[0]) / self.unit
        if "head_y" in params:
            p["head_dy"] = (float(params["head_y"]) - self.centre[1]) / self.unit
        if not self.lighting:
            p["light_gain"], p["light_grad_x"], p["light_grad_y"] = 1.0, 0.0, 0.0
        if p["head_scale"] <= 0:
            raise ValueError("head_scale must be positive")
        return p

    # ---- public rendering API -----------------------------------------------------------------
    def render(self, i: int) -> tuple[np.ndarray, ActorTruth]:
        """Frame ``i`` of the script (wraps around): BGR uint8 HxWx3 and its ground truth."""
        return self.render_params(self.script_params(i), i)

    def __iter__(self) -> Iterator[tuple[np.ndarray, ActorTruth]]:
        for i in range(self.n_frames):
            yield self.render(i)

    def __len__(self) -> int:
        return self.n_frames

    def render_params(self, params: dict[str, float], i: int = 0) -> tuple[np.ndarray, ActorTruth]:
        """Render the given parameters directly (missing keys are neutral); ``i`` seeds the noise.

        Keys: those of ``ActorTruth.params`` (``head_x``/``head_y`` in pixels) plus the lighting
        keys ``light_gain``, ``light_grad_x``, ``light_grad_y`` (see synthetic_script).
        """
        i = int(i)
        p = self._complete(params)
        u = self.unit
        s = u * p["head_scale"]
        th = math.radians(p["head_roll"])
        c, sn = math.cos(th), math.sin(th)
        cx = self.centre[0] + p["head_dx"] * u
        cy = self.centre[1] + p["head_dy"] * u
        # local -> image: [x', y'] = s * R @ [x, y] + [cx, cy]
        a = np.array([[s * c, -s * sn, cx], [s * sn, s * c, cy]], np.float64)

        def tf(pts: np.ndarray) -> np.ndarray:
            return pts @ a[:, :2].T + a[:, 2]

        frame = self._bg.copy()
        self._draw_shoulders(frame, cx, cy)
        self._warp_head(frame, a)
        local = self._local_points(p)
        for side in (1.0, -1.0):
            self._draw_eye(frame, tf, side, p, s)
            self._draw_brow(frame, tf, local, side)
        self._draw_mouth(frame, tf, p, s)

        pts_img = tf(np.array(list(local.values()), np.float64))
        points = {k: (float(v[0]), float(v[1])) for k, v in zip(local.keys(), pts_img)}

        markers: dict[str, tuple[float, float]] = {}
        for name in self.marker_names:
            hidden = self.hidden_markers.get(name)
            if hidden is not None and hidden[0] <= i <= hidden[1]:
                continue
            group = "brows" if name.startswith("brow") else "mouth"
            colour = self.marker_colors.get(group)
            if colour is None:
                continue
            markers[name] = points[name]
            self._circle(frame, points[name], MARKER_R * s, colour)

        distractor_box = self._draw_distractor(frame, tf) if self.distractor else None
        self._apply_light(frame, p)
        self._apply_noise(frame, i)

        fa, fb = FACE_AXES
        ex = s * math.hypot(fa * c, fb * sn)
        ey = s * math.hypot(fa * sn, fb * c)
        out_params = {k: p[k] for k in ("mouth_open", "mouth_wide", "brow_l_raise", "brow_r_raise",
                                         "gaze_x_l", "gaze_x_r", "blink_l", "blink_r", "head_roll")}
        out_params.update(head_x=cx, head_y=cy, head_scale=p["head_scale"], light_gain=p["light_gain"],
                          light_grad_x=p["light_grad_x"], light_grad_y=p["light_grad_y"])
        truth = ActorTruth(
            t=i / self.fps, points=points, params=out_params,
            face_box=(cx - ex, cy - ey, 2 * ex, 2 * ey), markers=markers, frame=i,
            distractor=distractor_box, marker_colors=dict(self.marker_colors),
        )
        return frame, truth

    # ---- geometry -----------------------------------------------------------------------------
    @staticmethod
    def _mouth_geometry(p: dict[str, float]) -> dict[str, float]:
        gap = max(0.0, p["mouth_open"]) * MOUTH_GAP
        hw = MOUTH_HALF_W * (1.0 + 0.3 * p["mouth_wide"])
        inner_top = MOUTH_Y - 0.25 * gap
        inner_bot = MOUTH_Y + 0.75 * gap
        return {"hw": hw, "hw_in": hw * 0.86, "corner_y": MOUTH_Y + 0.2 * gap - SMILE_RAISE * p["mouth_smile"],
                "inner_top": inner_top, "inner_bot": inner_bot,
                "top": inner_top - LIP_UP, "bot": inner_bot + LIP_LO}

    def _local_points(self, p: dict[str, float]) -> dict[str, tuple[float, float]]:
        pts: dict[str, tuple[float, float]] = {}
        for side, tag in ((1.0, "l"), (-1.0, "r")):
            ex = side * EYE_CX
            pts[f"pupil_{tag}"] = (ex + p[f"gaze_x_{tag}"] * EYE_HALF_W, EYE_Y)
        for side, tag in ((1.0, "l"), (-1.0, "r")):
            dy = -p[f"brow_{tag}_raise"] * BROW_RAISE
            for part, bx, by in zip(("inner", "mid", "outer"), BROW_X, BROW_Y):
                pts[f"brow_{tag}_{part}"] = (side * bx, by + dy)
        m = self._mouth_geometry(p)
        pts["mouth_l"] = (m["hw"], m["corner_y"])
        pts["mouth_r"] = (-m["hw"], m["corner_y"])
        pts["mouth_top"] = (0.0, m["top"])
        pts["mouth_bottom"] = (0.0, m["bot"])
        pts["mouth_inner_top"] = (0.0, m["inner_top"])
        pts["mouth_inner_bottom"] = (0.0, m["inner_bot"])
        for side, tag in ((1.0, "l"), (-1.0, "r")):
            pts[f"eye_{tag}_inner"] = (side * (EYE_CX - EYE_HALF_W), EYE_Y)
            pts[f"eye_{tag}_outer"] = (side * (EYE_CX + EYE_HALF_W), EYE_Y)
        return pts

    # ---- drawing helpers ----------------------------------------------------------------------
    @staticmethod
    def _fix(pts: np.ndarray) -> np.ndarray:
        return np.round(pts * _SCALE).astype(np.int32).reshape(-1, 1, 2)

    def _fill(self, img: np.ndarray, pts: np.ndarray, colour: tuple[int, int, int]) -> None:
        cv2.fillPoly(img, [self._fix(pts)], colour, cv2.LINE_AA, _SHIFT)

    def _circle(self, img: np.ndarray, centre: tuple[float, float] | np.ndarray, r: float,
                colour: tuple[int, int, int]) -> None:
        cv2.circle(img, (int(round(centre[0] * _SCALE)), int(round(centre[1] * _SCALE))),
                   max(1, int(round(r * _SCALE))), colour, -1, cv2.LINE_AA, _SHIFT)

    def _draw_shoulders(self, img: np.ndarray, cx: float, cy: float) -> None:
        """Shoulders follow the head's position only (not its roll or scale)."""
        u = self.unit
        centre = (int(round(cx * _SCALE)), int(round((cy + 250.0 * u) * _SCALE)))
        cv2.ellipse(img, centre, (int(210 * u * _SCALE), int(80 * u * _SCALE)), 0, 0, 360, SHIRT, -1,
                    cv2.LINE_AA, _SHIFT)
        cv2.rectangle(img, (int(cx - 210 * u), int(cy + 250 * u)), (int(cx + 210 * u), self.height), SHIRT, -1)

    def _warp_head(self, frame: np.ndarray, a: np.ndarray) -> None:
        r = self._res
        # template pixel (u, v) -> local (u / r + X0, v / r + Y0) -> image
        m = np.empty((2, 3), np.float64)
        m[:, :2] = a[:, :2] / r
        m[:, 2] = a[:, :2] @ np.array([_TX0 + 0.5 / r, _TY0 + 0.5 / r]) + a[:, 2] - 0.5 * (m[:, 0] + m[:, 1])
        th, tw = self._tpl.shape[:2]
        corners = np.array([[0, 0], [tw, 0], [0, th], [tw, th]], np.float64) @ m[:, :2].T + m[:, 2]
        x0 = max(0, int(math.floor(corners[:, 0].min())))
        y0 = max(0, int(math.floor(corners[:, 1].min())))
        x1 = min(self.width, int(math.ceil(corners[:, 0].max())) + 1)
        y1 = min(self.height, int(math.ceil(corners[:, 1].max())) + 1)
        if x1 <= x0 or y1 <= y0:
            return
        m[:, 2] -= (x0, y0)
        size = (x1 - x0, y1 - y0)
        warped = cv2.warpAffine(self._tpl, m, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        mask = cv2.warpAffine(self._tpl_mask, m, size, flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        roi = frame[y0:y1, x0:x1]
        cv2.copyTo(warped, mask, roi)

    def _draw_eye(self, frame: np.ndarray, tf: _Tf, side: float, p: dict[str, float], s: float) -> None:
        """Sclera inside the lid opening, iris/pupil clipped to it, lash line; blink closes the upper lid."""
        tag = "l" if side > 0 else "r"
        openness = 1.0 - min(1.0, max(0.0, p[f"blink_{tag}"]))
        n = 15
        xs = np.linspace(-1.0, 1.0, n)
        ex = side * EYE_CX
        lo = EYE_LO_H * (1.0 - xs ** 2) ** 0.9
        up = -EYE_UP_H * (1.0 - xs ** 2) ** 0.75
        up_now = lo + openness * (up - lo)
        xl = ex + xs * EYE_HALF_W
        upper = tf(np.stack([xl, EYE_Y + up_now], 1))
        lower = tf(np.stack([xl, EYE_Y + lo], 1))
        if openness > 0.06:
            poly = np.concatenate([upper, lower[::-1]])
            self._fill(frame, poly, SCLERA)
            x0 = max(0, int(math.floor(poly[:, 0].min())) - 1)
            y0 = max(0, int(math.floor(poly[:, 1].min())) - 1)
            x1 = min(self.width, int(math.ceil(poly[:, 0].max())) + 2)
            y1 = min(self.height, int(math.ceil(poly[:, 1].max())) + 2)
            if x1 > x0 and y1 > y0:
                roi = frame[y0:y1, x0:x1]
                patch = roi.copy()
                pupil = tf(np.array([[ex + p[f"gaze_x_{tag}"] * EYE_HALF_W, EYE_Y]]))[0] - (x0, y0)
                self._circle(patch, pupil, IRIS_R * s, IRIS)
                self._circle(patch, pupil, PUPIL_R * s, PUPIL)
                self._circle(patch, pupil + np.array([-2.6, -2.6]) * s, 1.1 * s, (235, 235, 235))
                mask = np.zeros(patch.shape[:2], np.uint8)
                cv2.fillPoly(mask, [self._fix(poly - (x0, y0))], 255, cv2.LINE_8, _SHIFT)
                cv2.copyTo(patch, mask, roi)
        th = max(1, int(round(2.2 * s)))
        cv2.polylines(frame, [self._fix(upper)], False, LASH, th, cv2.LINE_AA, _SHIFT)
        cv2.polylines(frame, [self._fix(lower)], False, (70, 90, 120), max(1, int(round(s))), cv2.LINE_AA, _SHIFT)

    def _draw_brow(self, frame: np.ndarray, tf: _Tf, local: dict[str, tuple[float, float]], side: float) -> None:
        """A tapered band whose centre line passes through inner, mid and outer points."""
        tag = "l" if side > 0 else "r"
        ctrl = np.array([local[f"brow_{tag}_{k}"] for k in ("inner", "mid", "outer")], np.float64)
        # parabola y(x) through the three centre-line points, extended by 1.5 units at both ends
        ext = 1.5 * side
        xs = np.linspace(ctrl[0, 0] - ext, ctrl[2, 0] + ext, 14)
        (x0, y0), (x1, y1), (x2, y2) = ctrl
        ys = (y0 * (xs - x1) * (xs - x2) / ((x0 - x1) * (x0 - x2))
              + y1 * (xs - x0) * (xs - x2) / ((x1 - x0) * (x1 - x2))
              + y2 * (xs - x0) * (xs - x1) / ((x2 - x0) * (x2 - x1)))
        thick = np.interp(np.abs(xs), np.abs(ctrl[:, 0]), BROW_THICK) * 0.5
        d = np.gradient(np.stack([xs, ys], 1), axis=0)
        nrm = np.stack([-d[:, 1], d[:, 0]], 1)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        centre = np.stack([xs, ys], 1)
        poly = np.concatenate([centre + nrm * thick[:, None], (centre - nrm * thick[:, None])[::-1]])
        self._fill(frame, tf(poly), BROW_COL)

    def _draw_mouth(self, frame: np.ndarray, tf: _Tf, p: dict[str, float], s: float) -> None:
        m = self._mouth_geometry(p)
        n = 17
        uu = np.linspace(-1.0, 1.0, n)
        hw, hwi, cyc = m["hw"], m["hw_in"], m["corner_y"]
        w = (1.0 - uu ** 2)
        x_out = uu * hw
        up_out = cyc + (m["top"] - cyc) * w ** 0.45
        lo_out = cyc + (m["bot"] - cyc) * w ** 0.6
        x_in = uu * hwi
        up_in = cyc + (m["inner_top"] - cyc) * w ** 0.5
        lo_in = cyc + (m["inner_bot"] - cyc) * w ** 0.5
        outer = np.concatenate([np.stack([x_out, up_out], 1), np.stack([x_out, lo_out], 1)[::-1]])
        self._fill(frame, tf(outer), LIP_COL)
        upper_lip = np.concatenate([np.stack([x_out, up_out], 1),
                                    np.stack([[hw], [cyc]], 1), np.stack([x_in, up_in], 1)[::-1]])
        self._fill(frame, tf(upper_lip), LIP_UP_COL)
        if m["inner_bot"] - m["inner_top"] > 0.8:
            inner = np.concatenate([np.stack([x_in, up_in], 1), np.stack([x_in, lo_in], 1)[::-1]])
            self._fill(frame, tf(inner), MOUTH_IN_COL)
        else:
            line = tf(np.stack([x_in, up_in], 1))
            cv2.polylines(frame, [self._fix(line)], False, (40, 35, 90), max(1, int(round(1.3 * s))),
                          cv2.LINE_AA, _SHIFT)

    def _draw_distractor(self, frame: np.ndarray, tf: _Tf) -> tuple[float, float, float, float]:
        """A marker-coloured pen held beside the face (below the actor's right ear)."""
        colour = self.marker_colors.get("brows") or self.marker_colors.get("mouth") or MARKER_PRESETS_BGR["blue"]
        ang = math.radians(35.0)
        d = np.array([math.cos(ang), math.sin(ang)])
        nrm = np.array([-d[1], d[0]])
        c = np.array([-122.0, 75.0])
        half_l, half_w = 24.0, 4.5
        poly = np.array([c - d * half_l - nrm * half_w, c + d * half_l - nrm * half_w,
                         c + d * half_l + nrm * half_w, c - d * half_l + nrm * half_w])
        img_poly = tf(poly)
        self._fill(frame, img_poly, colour)
        x0, y0 = img_poly.min(0)
        x1, y1 = img_poly.max(0)
        return float(x0), float(y0), float(x1 - x0), float(y1 - y0)

    def _apply_light(self, frame: np.ndarray, p: dict[str, float]) -> None:
        """gain(x, y) = g * (1 + gx * (x/W - 1/2) + gy * (y/H - 1/2)), applied in two uint8 passes."""
        g, gx, gy = p["light_gain"], p["light_grad_x"], p["light_grad_y"]
        if abs(g - 1.0) < 1e-6 and abs(gx) < 1e-6 and abs(gy) < 1e-6:
            return
        if self._ramp_x is None:
            rx = np.linspace(0, 255, self.width, dtype=np.float32)
            ry = np.linspace(0, 255, self.height, dtype=np.float32)
            self._ramp_x = np.ascontiguousarray(np.broadcast_to(rx[None, :, None], frame.shape)).astype(np.uint8)
            self._ramp_y = np.ascontiguousarray(np.broadcast_to(ry[:, None, None], frame.shape)).astype(np.uint8)
        unit = _GAIN_UNIT
        gain = cv2.addWeighted(self._ramp_x, unit * g * gx / 255.0, self._ramp_y, unit * g * gy / 255.0,
                               unit * g * (1.0 - 0.5 * gx - 0.5 * gy))
        cv2.multiply(frame, gain, dst=frame, scale=1.0 / unit)

    def _apply_noise(self, frame: np.ndarray, i: int) -> None:
        if self.noise <= 0:
            return
        pad = 32
        if self._noise_bank is None:
            rng = np.random.default_rng([self.seed, 0x0153])
            bank = rng.standard_normal((2, self.height + pad, self.width + pad, 3), dtype=np.float32)
            self._noise_bank = np.clip(np.round(bank * self.noise), -127, 127).astype(np.int8)
        rng = np.random.default_rng([self.seed, 0xF4A3, i])
        k, dy, dx = int(rng.integers(2)), int(rng.integers(pad)), int(rng.integers(pad))
        nz = self._noise_bank[k, dy:dy + self.height, dx:dx + self.width]
        cv2.add(frame, nz, dst=frame, dtype=cv2.CV_8U)
