"""Marker layouts: which face points carry a sticker, and where they sit on an average face.

A layout is a subset of the ten marker-capable point names (brows inner/mid/outer per side,
mouth corners, top and bottom) plus, per point, a template position in face coordinates:
``(u, v)`` in inter-pupil distances (IPD) from the pupil midpoint, ``u`` towards the image
right (the actor's left), ``v`` up the face.  The template is only a prior: it gates which
blobs may be a point and names blobs when nothing better (last frame, geometric order) is
available.

Layouts are given as a count string (``"3+3+4"``, ``"2+2+2"``, ``"1+1+2"`` ...: actor's left
brow + actor's right brow + mouth) or as a TOML / JSON layout file (see docs/markers.md)::

    name = "brows-and-corners"
    points = ["brow_l_inner", "brow_l_outer", "brow_r_inner", "brow_r_outer", "mouth_l", "mouth_r"]
    [template]                       # optional overrides, IPD units
    brow_l_inner = [0.25, 0.30]
"""

from __future__ import annotations

import json
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

#: Marker-capable points in canonical order (the protocol's names).
MARKER_POINTS: tuple[str, ...] = (
    "brow_l_inner", "brow_l_mid", "brow_l_outer",
    "brow_r_inner", "brow_r_mid", "brow_r_outer",
    "mouth_l", "mouth_r", "mouth_top", "mouth_bottom",
)
BROW_L = ("brow_l_inner", "brow_l_mid", "brow_l_outer")
BROW_R = ("brow_r_inner", "brow_r_mid", "brow_r_outer")
MOUTH = ("mouth_l", "mouth_r", "mouth_top", "mouth_bottom")

#: Average positions (u, v) in IPD units, pupil midpoint origin, v up.  Measured as the mean
#: over all frames of the four reference clips (MediaPipe FaceMesh points), rounded.
DEFAULT_TEMPLATE: dict[str, tuple[float, float]] = {
    "brow_l_inner": (0.22, 0.30), "brow_l_mid": (0.65, 0.36), "brow_l_outer": (0.88, 0.23),
    "brow_r_inner": (-0.22, 0.30), "brow_r_mid": (-0.65, 0.36), "brow_r_outer": (-0.88, 0.23),
    "mouth_l": (0.40, -1.20), "mouth_r": (-0.40, -1.20),
    "mouth_top": (0.0, -1.07), "mouth_bottom": (0.0, -1.45),
}

_BROW_BY_COUNT = {0: (), 1: ("mid",), 2: ("inner", "outer"), 3: ("inner", "mid", "outer")}
_MOUTH_BY_COUNT = {0: (), 2: ("l", "r"), 3: ("l", "r", "top"), 4: ("l", "r", "top", "bottom")}
_COUNT_RE = re.compile(r"^\s*(\d)\s*\+\s*(\d)\s*\+\s*(\d)\s*$")


class LayoutError(ValueError):
    """A layout string or file that cannot be understood."""


@dataclass(frozen=True)
class Layout:
    """The points a marker set carries, in canonical order, with their template positions."""

    name: str
    points: tuple[str, ...]
    template: dict[str, tuple[float, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.points:
            raise LayoutError("a layout needs at least one point")
        unknown = [p for p in self.points if p not in MARKER_POINTS]
        if unknown:
            raise LayoutError(f"layout {self.name!r}: unknown point(s) {unknown}; allowed: {list(MARKER_POINTS)}")
        if len(set(self.points)) != len(self.points):
            raise LayoutError(f"layout {self.name!r}: a point is listed twice")
        # canonical order, full template
        object.__setattr__(self, "points", tuple(p for p in MARKER_POINTS if p in self.points))
        tpl = {p: DEFAULT_TEMPLATE[p] for p in self.points}
        for k, v in self.template.items():
            if k not in tpl:
                raise LayoutError(f"layout {self.name!r}: template for {k!r}, which is not in the layout")
            if len(v) != 2:
                raise LayoutError(f"layout {self.name!r}: template {k!r} must be [u, v]")
            tpl[k] = (float(v[0]), float(v[1]))
        object.__setattr__(self, "template", tpl)

    def unit(self, names: tuple[str, ...]) -> tuple[str, ...]:
        """The layout's points among ``names`` (e.g. BROW_L), in that order."""
        return tuple(n for n in names if n in self.points)

    @property
    def brows(self) -> tuple[str, ...]:
        return self.unit(BROW_L + BROW_R)

    @property
    def mouth(self) -> tuple[str, ...]:
        return self.unit(MOUTH)


def layout_from_counts(spec: str) -> Layout:
    """``"L+R+M"``: brow marker counts per side (0-3) and mouth count (0, 2, 3, 4)."""
    m = _COUNT_RE.match(spec)
    if not m:
        raise LayoutError(f"layout {spec!r}: expected 'L+R+M' counts (e.g. '3+3+4', '2+2+2') or a layout file")
    left, right, mouth = (int(g) for g in m.groups())
    if left not in _BROW_BY_COUNT or right not in _BROW_BY_COUNT:
        raise LayoutError(f"layout {spec!r}: brow counts must be 0-3")
    if mouth not in _MOUTH_BY_COUNT:
        raise LayoutError(f"layout {spec!r}: mouth count must be 0, 2, 3 or 4")
    pts = ([f"brow_l_{k}" for k in _BROW_BY_COUNT[left]] + [f"brow_r_{k}" for k in _BROW_BY_COUNT[right]]
           + [f"mouth_{k}" for k in _MOUTH_BY_COUNT[mouth]])
    return Layout(name=spec.replace(" ", ""), points=tuple(pts))


def load_layout_file(path: str | Path) -> Layout:
    """Read a TOML (``.toml``) or JSON (``.json``) layout file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise LayoutError(f"cannot read layout file {path}: {exc}") from exc
    try:
        data = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise LayoutError(f"layout file {path}: {exc}") from exc
    if not isinstance(data, dict) or not isinstance(data.get("points"), list):
        raise LayoutError(f"layout file {path}: needs a 'points' list of point names")
    template = data.get("template", {}) or {}
    if not isinstance(template, dict):
        raise LayoutError(f"layout file {path}: 'template' must be a table of name = [u, v]")
    return Layout(name=str(data.get("name", path.stem)), points=tuple(map(str, data["points"])),
                  template={str(k): tuple(v) for k, v in template.items()})


def resolve_layout(spec: str | list[str], base: Path | None = None) -> Layout:
    """A count string, a layout file path (relative to ``base``), or an explicit list of point names."""
    if isinstance(spec, (list, tuple)):
        return Layout(name="custom", points=tuple(spec))
    if _COUNT_RE.match(spec):
        return layout_from_counts(spec)
    path = Path(spec)
    if not path.is_absolute() and base is not None:
        path = base / path
    if path.suffix.lower() in (".toml", ".json"):
        return load_layout_file(path)
    raise LayoutError(f"layout {spec!r}: expected 'L+R+M' counts (e.g. '3+3+4', '2+2+2') or a .toml/.json file")
