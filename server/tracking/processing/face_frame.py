"""Relative positions: points in a face-aligned frame, so head motion does not leak into expressions.

The face frame has its origin between the pupils, its ``u`` axis along the pupil line
pointing from the actor's right pupil to the actor's left pupil (image-rightward for an
upright, unmirrored face), its ``v`` axis perpendicular pointing DOWN the face (so ``v`` keeps
the image's y-down convention), and its unit is the inter-pupil distance (IPD).  Roll is
therefore removed and translation and scale cancel: a point's (u, v) is unchanged when the
whole face is shifted, scaled or rotated in the image.

When a pupil is missing, the centres of the two eyes' corners define the frame instead (as
the evaluation's normaliser does).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from server.tracking.result import PointObs


@dataclass(frozen=True, slots=True)
class FaceFrame:
    """A similarity transform from source pixels to face units (IPD), roll removed."""

    ox: float
    oy: float
    ax: float  # unit vector along the pupil line (actor's right -> left)
    ay: float
    ipd: float  # pixels
    source: str  # "pupils" | "eye_corners"

    @property
    def roll_deg(self) -> float:
        """Roll of the pupil line; positive = actor's left pupil lower in the image."""
        return math.degrees(math.atan2(self.ay, self.ax))

    def to_face(self, x: float, y: float) -> tuple[float, float]:
        dx, dy = x - self.ox, y - self.oy
        return ((dx * self.ax + dy * self.ay) / self.ipd, (-dx * self.ay + dy * self.ax) / self.ipd)

    def to_image(self, u: float, v: float) -> tuple[float, float]:
        s = self.ipd
        return (self.ox + s * (u * self.ax - v * self.ay), self.oy + s * (u * self.ay + v * self.ax))

    def to_face_array(self, xy: np.ndarray) -> np.ndarray:
        """(n, 2) pixels -> (n, 2) face units."""
        d = np.asarray(xy, dtype=np.float64) - (self.ox, self.oy)
        rot = np.array([[self.ax, -self.ay], [self.ay, self.ax]])
        return d @ rot / self.ipd


def _xy(points: Mapping[str, PointObs], name: str) -> tuple[float, float] | None:
    p = points.get(name)
    if p is None or not (math.isfinite(p.x) and math.isfinite(p.y)):
        return None
    return (p.x, p.y)


def face_frame(points: Mapping[str, PointObs], min_ipd: float = 1.0) -> FaceFrame | None:
    """The face frame of ``points`` (pupils, else eye-corner centres), or None if neither is usable."""
    left, right, source = _xy(points, "pupil_l"), _xy(points, "pupil_r"), "pupils"
    if left is None or right is None:
        c = [_xy(points, n) for n in ("eye_l_inner", "eye_l_outer", "eye_r_inner", "eye_r_outer")]
        if any(v is None for v in c):
            return None
        left = ((c[0][0] + c[1][0]) / 2, (c[0][1] + c[1][1]) / 2)  # type: ignore[index]
        right = ((c[2][0] + c[3][0]) / 2, (c[2][1] + c[3][1]) / 2)  # type: ignore[index]
        source = "eye_corners"
    dx, dy = left[0] - right[0], left[1] - right[1]
    ipd = math.hypot(dx, dy)
    if ipd < min_ipd:
        return None
    return FaceFrame((left[0] + right[0]) / 2, (left[1] + right[1]) / 2, dx / ipd, dy / ipd, ipd, source)


def relative_positions(points: Mapping[str, PointObs],
                       frame: FaceFrame | None = None) -> dict[str, tuple[float, float]]:
    """Every finite point of ``points`` in face units (u along the pupil line, v down the face).

    Empty when no face frame can be built.
    """
    frame = frame or face_frame(points)
    if frame is None:
        return {}
    out: dict[str, tuple[float, float]] = {}
    for name, p in points.items():
        if math.isfinite(p.x) and math.isfinite(p.y):
            out[name] = frame.to_face(p.x, p.y)
    return out
