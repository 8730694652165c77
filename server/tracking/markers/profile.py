"""Marker profiles: which colours are markers (HSV thresholds), what they mark, and their layout.

HSV follows OpenCV's 8-bit convention: H in 0..179 (degrees / 2), S and V in 0..255.  A colour
whose ``lo`` hue is greater than its ``hi`` hue wraps around 0 (e.g. red: lo H 170, hi H 8).
"""

from __future__ import annotations

import json
import logging
import tomllib
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from server.tracking.frames import black_level
from server.tracking.markers.colour import roi_hsv
from server.tracking.markers.layout import Layout, LayoutError, resolve_layout

log = logging.getLogger(__name__)

HSV = tuple[int, int, int]


class ProfileError(ValueError):
    """A profile spec, file or sample that cannot be used."""


class MarkerColor(BaseModel):
    """One marker colour: inclusive HSV bounds and the face part it marks."""

    model_config = ConfigDict(extra="forbid")

    name: str
    lo: HSV
    hi: HSV
    role: Literal["all", "brows", "mouth"] = "all"

    @field_validator("lo", "hi")
    @classmethod
    def _range(cls, v: HSV) -> HSV:
        h, s, val = v
        if not (0 <= h <= 179 and 0 <= s <= 255 and 0 <= val <= 255):
            raise ValueError(f"HSV {list(v)} out of range (H 0-179, S 0-255, V 0-255)")
        return v

    @model_validator(mode="after")
    def _order(self) -> "MarkerColor":
        if self.lo[1] > self.hi[1] or self.lo[2] > self.hi[2]:
            raise ValueError(f"colour {self.name!r}: lo S/V must not exceed hi S/V")
        return self

    @property
    def wraps(self) -> bool:
        """True when the hue range crosses 0 (lo H > hi H)."""
        return self.lo[0] > self.hi[0]


class MarkerProfile(BaseModel):
    """Marker colours + layout + blob limits (sizes are blob diameters / face-box width)."""

    model_config = ConfigDict(extra="forbid")

    name: str = "custom"
    colors: list[MarkerColor] = Field(min_length=1)
    layout: str | list[str] = "3+3+4"
    min_size: float = Field(0.010, gt=0.0, lt=1.0, description="smallest blob diameter / face width")
    max_size: float = Field(0.080, gt=0.0, lt=1.0, description="largest blob diameter / face width")
    max_elongation: float = Field(3.0, ge=1.0, description="largest ellipse major/minor axis ratio")
    min_fill: float = Field(0.45, ge=0.0, le=1.0, description="smallest blob area / fitted-ellipse area")
    roi_margin: float = Field(0.20, ge=0.0, le=1.0, description="face box enlargement per side / box size")

    @model_validator(mode="after")
    def _sizes(self) -> "MarkerProfile":
        if self.min_size >= self.max_size:
            raise ValueError("min_size must be smaller than max_size")
        roles = {c.role for c in self.colors}
        if "all" in roles and len(roles) > 1:
            log.debug("profile %s mixes role 'all' with specific roles", self.name)
        return self

    # ---- layout ---------------------------------------------------------------------------
    def resolved_layout(self, base: Path | None = None) -> Layout:
        """The Layout object (layout files are looked up relative to ``base``)."""
        try:
            return resolve_layout(self.layout, base)
        except LayoutError as exc:
            raise ProfileError(str(exc)) from exc

    # ---- files ----------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write as TOML (``.toml``) or JSON (any other suffix, normally ``.json``)."""
        path = Path(path)
        data = self.model_dump()
        text = _to_toml(data) if path.suffix.lower() == ".toml" else json.dumps(data, indent=2) + "\n"
        path.write_text(text, encoding="utf-8")
        return path

    @classmethod
    def load(cls, path: str | Path) -> "MarkerProfile":
        """Read a TOML or JSON profile file; ProfileError with the reason otherwise."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ProfileError(f"cannot read marker profile {path}: {exc}") from exc
        except UnicodeDecodeError:
            raise ProfileError(f"marker profile {path} is not a text file (a profile is a .toml or .json "
                               f"file)") from None
        kind = "JSON" if path.suffix.lower() == ".json" else "TOML"
        try:
            data = json.loads(text) if kind == "JSON" else tomllib.loads(text)
        except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
            other = "" if path.suffix.lower() in (".json", ".toml") else " (a profile is a .toml or .json file)"
            raise ProfileError(f"marker profile {path} is not valid {kind}{other}: {exc}") from exc
        try:
            prof = cls.model_validate(data)
        except ValidationError as exc:
            raise ProfileError(f"marker profile {path}: {_first_problem(exc)}") from exc
        # a relative layout file is relative to the profile's folder
        if isinstance(prof.layout, str) and prof.layout.lower().endswith((".toml", ".json")):
            lp = Path(prof.layout)
            if not lp.is_absolute():
                prof = prof.model_copy(update={"layout": str((path.parent / lp).resolve())})
        prof.resolved_layout()
        return prof


def _first_problem(exc: ValidationError) -> str:
    """pydantic's first error in one line: ``colors.0.lo: lo must not exceed hi (and 1 more)``."""
    errs = exc.errors()
    where = ".".join(str(x) for x in errs[0].get("loc", ()))
    msg = str(errs[0].get("msg", "invalid")).removeprefix("Value error, ")
    more = f" (and {len(errs) - 1} more problem{'s' if len(errs) > 2 else ''})" if len(errs) > 1 else ""
    return f"{where + ': ' if where else ''}{msg}{more}"


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # JSON string escaping is valid TOML basic-string escaping
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _to_toml(data: dict) -> str:
    """Minimal TOML writer for the profile's shape (scalars, lists, list of tables 'colors')."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if k != "colors"]
    for c in data["colors"]:
        lines.append("")
        lines.append("[[colors]]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in c.items())
    return "\n".join(lines) + "\n"


#: Built-in presets for common sticker colours.  The blue range was read off the painted
#: markers of ../shared/data/clips_markers (H 103-109, S >= 200, V >= 90 there) with wide
#: margins; skin (H 0-25, S < 170), lips (H 170-10) and grey/white backgrounds stay outside.
PRESETS: dict[str, MarkerProfile] = {
    "blue": MarkerProfile(name="blue", colors=[MarkerColor(name="blue", lo=(96, 130, 50), hi=(124, 255, 255))]),
    "green": MarkerProfile(name="green", colors=[MarkerColor(name="green", lo=(42, 110, 50), hi=(85, 255, 255))]),
    "magenta": MarkerProfile(name="magenta",
                             colors=[MarkerColor(name="magenta", lo=(140, 110, 60), hi=(168, 255, 255))]),
    "yellow": MarkerProfile(name="yellow", colors=[MarkerColor(name="yellow", lo=(22, 130, 90), hi=(36, 255, 255))]),
}


def load_profile(spec: str) -> MarkerProfile:
    """A preset name (``blue``, ``green``, ``magenta``, ``yellow``) or a profile file path."""
    if not isinstance(spec, str) or not spec.strip():
        raise ProfileError("empty marker profile spec; give a preset name or a profile file")
    key = spec.strip().lower()
    if key in PRESETS:
        return PRESETS[key].model_copy(deep=True)
    path = Path(spec)
    if path.is_file():
        return MarkerProfile.load(path)
    if path.is_dir():
        raise ProfileError(f"marker profile {spec!r} is a folder: give a preset name ({', '.join(PRESETS)}) "
                           f"or a profile file (.toml or .json)")
    raise ProfileError(f"unknown marker profile {spec!r}: not a preset ({', '.join(PRESETS)}) "
                       f"and no such file")


#: A sampled pixel must be at least this saturated to be a sticker (skin is ~60-150, stickers >150).
MIN_SAMPLE_SATURATION = 110
#: A sticker is a small blob of its colour: around the sample, in a window of this fraction of the
#: frame's shorter side either way (at least ``SAMPLE_WINDOW_MIN_PX``), the sampled colour's blob
#: may cover at most ``SAMPLE_MAX_AREA`` of the window and span at most ``SAMPLE_MAX_SPAN`` of its
#: width or height.  Skin, hair or a shirt of the sampled colour fill the window, a collar or a
#: hairline crosses it; saturation alone cannot tell them from a sticker (warm light saturates skin
#: past 150 above the black level).  (Lips pass: about 11 % and 0.65 of the window at 640 x 480.)
SAMPLE_WINDOW = 0.08
SAMPLE_WINDOW_MIN_PX = 24
SAMPLE_MAX_AREA = 0.25
SAMPLE_MAX_SPAN = 0.9


def profile_from_sample(frame_bgr: np.ndarray, x: int, y: int, name: str = "sample",
                        radius: int = 3, layout: str = "3+3+4") -> MarkerProfile:
    """Thresholds from the colour around a clicked pixel.

    Takes the (2*radius+1)^2 patch around (x, y), keeps the pixels whose hue is close to the
    patch's circular median hue and that are saturated (so a click near a sticker's edge
    does not pull skin into the range), and sets bounds from robust percentiles with margins:
    hue +-max(8, 2*spread), saturation down to 60% and value down to 35% of their 10th
    percentiles (shadows and dimmer light keep the hue and saturation but lose value), up to 255.
    Colours are measured above the frame's lifted black level, as the detection measures them
    (:func:`server.tracking.markers.colour.roi_hsv`).  Raises ProfileError when the pixel is
    outside the frame, not a saturated colour, or its colour is no sticker-sized blob (it fills
    the area around the sample: skin, hair, clothing; ``SAMPLE_WINDOW``).
    """
    if not isinstance(frame_bgr, np.ndarray) or frame_bgr.ndim != 3 or frame_bgr.shape[2] != 3 \
            or frame_bgr.dtype != np.uint8:
        raise ProfileError("profile_from_sample needs an 8-bit BGR image (H x W x 3)")
    h, w = frame_bgr.shape[:2]
    x, y = int(round(x)), int(round(y))
    if not (0 <= x < w and 0 <= y < h):
        raise ProfileError(f"sample pixel ({x}, {y}) is outside the {w}x{h} frame")
    patch = frame_bgr[max(0, y - radius): y + radius + 1, max(0, x - radius): x + radius + 1]
    # measured above the frame's lifted black level, as the detection measures it
    hsv = roi_hsv(patch, black_level(frame_bgr)).reshape(-1, 3).astype(np.float64)
    ang = hsv[:, 0] * (np.pi / 90.0)
    weights = hsv[:, 1]  # saturated pixels define the hue
    centre = float(np.arctan2((np.sin(ang) * weights).sum(), (np.cos(ang) * weights).sum()) * 90.0 / np.pi) % 180.0
    dh = (hsv[:, 0] - centre + 90.0) % 180.0 - 90.0  # signed hue distance, wrap-aware
    keep = (np.abs(dh) <= 12.0) & (hsv[:, 1] >= MIN_SAMPLE_SATURATION)
    if keep.sum() < max(3, hsv.shape[0] // 5):
        sat = float(np.median(hsv[:, 1]))
        raise ProfileError(f"sample at ({x}, {y}) is not a saturated colour marker "
                           f"(median saturation {sat:.0f} of 255); click the middle of a sticker")
    dh, s, v = dh[keep], hsv[keep, 1], hsv[keep, 2]
    h_lo_d, h_hi_d = np.percentile(dh, [5, 95])
    spread = max(abs(h_lo_d), abs(h_hi_d))
    half = max(8.0, 2.0 * spread)
    h_lo = int(round(centre - half)) % 180
    h_hi = int(round(centre + half)) % 180
    s_lo = int(np.clip(0.6 * np.percentile(s, 10), 50, 255))
    v_lo = int(np.clip(0.35 * np.percentile(v, 10), 30, 255))
    color = MarkerColor(name=name, lo=(h_lo, s_lo, v_lo), hi=(h_hi, 255, 255))
    _check_sticker_sized(frame_bgr, x, y, radius, color)
    log.info("marker colour %s from sample (%d, %d): lo %s hi %s", name, x, y, color.lo, color.hi)
    return MarkerProfile(name=name, colors=[color], layout=layout)


def _check_sticker_sized(frame_bgr: np.ndarray, x: int, y: int, radius: int, color: MarkerColor) -> None:
    """ProfileError unless ``color`` around (x, y) is a small blob (see ``SAMPLE_WINDOW``)."""
    import cv2

    from server.tracking.markers.blobs import color_mask

    h, w = frame_bgr.shape[:2]
    half = max(SAMPLE_WINDOW_MIN_PX, int(round(SAMPLE_WINDOW * min(h, w))))
    x0, y0, x1, y1 = max(0, x - half), max(0, y - half), min(w, x + half + 1), min(h, y + half + 1)
    hsv = roi_hsv(frame_bgr[y0:y1, x0:x1], black_level(frame_bgr))
    mask = color_mask(hsv, color)
    _, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    # the blob under the sample: the most common label in the sampled patch
    cx, cy = x - x0, y - y0
    patch = labels[max(0, cy - radius): cy + radius + 1, max(0, cx - radius): cx + radius + 1]
    found = patch[patch > 0]
    if found.size == 0:
        return  # nothing of the colour right there (cannot happen for a profile from that patch)
    lab = int(np.bincount(found).argmax())
    ww, wh = x1 - x0, y1 - y0
    area = float(stats[lab, cv2.CC_STAT_AREA]) / (ww * wh)
    span = max(stats[lab, cv2.CC_STAT_WIDTH] / ww, stats[lab, cv2.CC_STAT_HEIGHT] / wh)
    if area > SAMPLE_MAX_AREA or span > SAMPLE_MAX_SPAN:
        raise ProfileError(f"the colour at ({x}, {y}) is no sticker: it covers {100 * area:.0f} % of the "
                           f"{ww}x{wh} px around it (skin, hair or clothing?); click the middle of a sticker")
