"""Naming marker blobs onto face points: face-aligned frame, geometric ordering, identity over time.

All decisions are taken in face coordinates ``(u, v)``: inter-pupil distances (IPD) from the
eye-line centre, ``u`` along the eye line towards the image right (the actor's LEFT), ``v``
perpendicular to it, up the face.  Head translation, scale and roll cancel in this frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from server.tracking.markers.layout import BROW_L, BROW_R, MOUTH, Layout

# Haar (haarcascade_frontalface_alt) box proportions, measured against the reference pupils on
# the four marker clips (mean over every 3rd frame): eye-line centre at (0.50 w, 0.39 h), IPD 0.36 w.
BOX_EYE_X, BOX_EYE_Y, BOX_IPD = 0.50, 0.39, 0.36

# Regions (face coordinates) where brow / mouth markers may be; generous because the face-box
# frame is only approximate.  ``slack`` widens them when the frame comes from the box alone.
BROW_V = (-0.10, 1.00)
BROW_U = 1.45
MOUTH_V = (-2.40, -0.62)
MOUTH_U = 1.10


@dataclass(frozen=True, slots=True)
class FaceFrame:
    """A similarity frame on the face: origin (eye-line centre), unit 'across' axis, IPD in px."""

    ox: float
    oy: float
    ax: float   # across axis (image-rightward along the eye line), unit
    ay: float
    ipd: float
    from_pupils: bool

    @classmethod
    def from_pupils_xy(cls, left: tuple[float, float], right: tuple[float, float]) -> "FaceFrame | None":
        dx, dy = left[0] - right[0], left[1] - right[1]
        ipd = math.hypot(dx, dy)
        if ipd < 4.0 or dx <= 0:  # degenerate or swapped pupils: not a usable frame
            return None
        return cls((left[0] + right[0]) / 2, (left[1] + right[1]) / 2, dx / ipd, dy / ipd, ipd, True)

    @classmethod
    def from_box(cls, box: tuple[float, float, float, float], roll: float = 0.0) -> "FaceFrame":
        x, y, w, h = box
        return cls(x + BOX_EYE_X * w, y + BOX_EYE_Y * h, math.cos(roll), math.sin(roll), BOX_IPD * w, False)

    def to_face(self, pts: np.ndarray) -> np.ndarray:
        """(N, 2) source pixels -> (N, 2) face coordinates (u, v)."""
        d = pts - (self.ox, self.oy)
        u = (d[:, 0] * self.ax + d[:, 1] * self.ay) / self.ipd
        v = (d[:, 0] * self.ay - d[:, 1] * self.ax) / self.ipd
        return np.stack([u, v], axis=1)

    @property
    def roll(self) -> float:
        return math.atan2(self.ay, self.ax)


def _greedy_match(cands: np.ndarray, names: tuple[str, ...], prior: dict[str, tuple[float, float]],
                  gate: float) -> dict[str, int]:
    """Nearest-neighbour assignment: closest (name, candidate) pairs first, each used once, within gate."""
    named = [n for n in names if n in prior]
    if not named or len(cands) == 0:
        return {}
    p = np.array([prior[n] for n in named])
    d = np.linalg.norm(cands[None, :, :] - p[:, None, :], axis=2)  # (names, cands)
    out: dict[str, int] = {}
    used: set[int] = set()
    for flat in np.argsort(d, axis=None):
        i, j = divmod(int(flat), d.shape[1])
        if d[i, j] > gate:
            break
        if named[i] in out or j in used:
            continue
        out[named[i]] = j
        used.add(j)
    return out


def _order_ok(assign: dict[str, int], uv: np.ndarray) -> bool:
    """Geometric sanity of an assignment: brows ordered along u, mouth corners outside, top above bottom."""
    def u(n: str) -> float | None:
        return float(uv[assign[n], 0]) if n in assign else None

    brow_seq = [u(n) for n in BROW_R[::-1] + BROW_L]   # r_outer, r_mid, r_inner, l_inner, l_mid, l_outer
    seq = [x for x in brow_seq if x is not None]
    if any(b <= a for a, b in zip(seq, seq[1:])):
        return False
    ml, mr = u("mouth_l"), u("mouth_r")
    if ml is not None and mr is not None and ml <= mr:
        return False
    for mid in ("mouth_top", "mouth_bottom"):
        um = u(mid)
        if um is None:
            continue
        if (ml is not None and um >= ml) or (mr is not None and um <= mr):
            return False
    if "mouth_top" in assign and "mouth_bottom" in assign:
        if uv[assign["mouth_top"], 1] <= uv[assign["mouth_bottom"], 1]:
            return False
    return True


def _order_brow_side(idx: list[int], uv: np.ndarray, names: tuple[str, ...], left: bool) -> dict[str, int]:
    """Complete side: inner -> outer is increasing u on the actor's left, decreasing on the right."""
    order = sorted(idx, key=lambda j: uv[j, 0], reverse=not left)
    return dict(zip(names, order))


def _order_mouth(idx: list[int], uv: np.ndarray, names: tuple[str, ...]) -> dict[str, int] | None:
    """Name mouth blobs by geometry: corners are the u-extremes, top/bottom split by v.

    Handles complete sets and, for the 4-point layout, one missing point (a pair with nearly
    equal u is top+bottom; otherwise the extremes are the corners).
    """
    n = len(idx)
    if n == 0:
        return {}
    by_u = sorted(idx, key=lambda j: uv[j, 0])
    has_corners = "mouth_l" in names and "mouth_r" in names
    mids = [m for m in ("mouth_top", "mouth_bottom") if m in names]
    if n == len(names):
        if has_corners:
            out = {"mouth_r": by_u[0], "mouth_l": by_u[-1]}
            rest = sorted(by_u[1:-1], key=lambda j: -uv[j, 1])  # highest v (up) first
            out.update(zip(mids, rest))
            return out
        if not ("mouth_l" in names or "mouth_r" in names):
            return dict(zip(mids, sorted(idx, key=lambda j: -uv[j, 1])))
        return None
    if has_corners and len(mids) == 2 and n == 3:
        u = uv[by_u, 0]
        span = u[-1] - u[0]
        gaps = np.diff(u)
        k = int(np.argmin(gaps))
        if gaps[k] < 0.25 * span:      # two blobs one above the other: top + bottom + one corner
            pair = [by_u[k], by_u[k + 1]]
            other = by_u[2] if k == 0 else by_u[0]
            top, bot = sorted(pair, key=lambda j: -uv[j, 1])
            corner = "mouth_l" if uv[other, 0] > uv[pair, 0].mean() else "mouth_r"
            return {"mouth_top": top, "mouth_bottom": bot, corner: other}
        r, mid, l = by_u
        line_v = (uv[r, 1] + uv[l, 1]) / 2
        return {"mouth_r": r, "mouth_l": l, ("mouth_top" if uv[mid, 1] > line_v else "mouth_bottom"): mid}
    return None


@dataclass(slots=True)
class Memory:
    """Last known face coordinates of each named marker and how many frames ago it was seen."""

    uv: dict[str, tuple[float, float]]
    age: dict[str, int]


class MarkerNamer:
    """Assigns blob indices to layout point names, keeping identity across frames."""

    def __init__(self, layout: Layout, max_age: int = 8, gate: float = 0.16) -> None:
        self.layout = layout
        self.max_age = max_age
        self.gate = gate
        self.memory = Memory({}, {})

    def reset(self) -> None:
        self.memory = Memory({}, {})

    def regions(self, uv: np.ndarray, roles: list[str], frame: FaceFrame) -> tuple[list[int], list[int]]:
        """Indices of candidates in the brow and mouth regions, by colour role and position."""
        slack = 0.0 if frame.from_pupils else 0.25
        brows, mouth = [], []
        for j, (u, v) in enumerate(uv):
            role = roles[j]
            in_brow = BROW_V[0] - slack <= v <= BROW_V[1] + slack and abs(u) <= BROW_U + slack
            in_mouth = MOUTH_V[0] - slack <= v <= MOUTH_V[1] + slack and abs(u) <= MOUTH_U + slack
            if in_brow and role in ("all", "brows") and self.layout.brows:
                brows.append(j)
            elif in_mouth and role in ("all", "mouth") and self.layout.mouth:
                mouth.append(j)
        return brows, mouth

    def assign(self, uv: np.ndarray, roles: list[str], frame: FaceFrame) -> dict[str, int]:
        brow_idx, mouth_idx = self.regions(uv, roles, frame)
        out: dict[str, int] = {}
        prior = {n: p for n, p in self.memory.uv.items() if self.memory.age.get(n, 99) <= self.max_age}

        # ---- brows: split sides, then each side --------------------------------------------
        bl, br = self.layout.unit(BROW_L), self.layout.unit(BROW_R)
        if brow_idx:
            if len(brow_idx) == len(bl) + len(br):
                s = sorted(brow_idx, key=lambda j: uv[j, 0])
                right_idx, left_idx = s[: len(br)], s[len(br):]
            else:
                left_idx = [j for j in brow_idx if uv[j, 0] >= 0.0]
                right_idx = [j for j in brow_idx if uv[j, 0] < 0.0]
            for names, idx, left in ((bl, left_idx, True), (br, right_idx, False)):
                if names:
                    out.update(self._unit(names, idx, uv, prior,
                                          lambda i, n=names, lf=left: _order_brow_side(i, uv, n, lf)
                                          if len(i) == len(n) else None))
        # ---- mouth -------------------------------------------------------------------------
        mn = self.layout.unit(MOUTH)
        if mn and mouth_idx:
            out.update(self._unit(mn, mouth_idx, uv, prior, lambda i: _order_mouth(i, uv, mn)))
        if not _order_ok(out, uv):
            # each unit passed alone, so the brow sides crossed: drop the brows, not invent them
            out = {k: v for k, v in out.items() if k.startswith("mouth")}
        self._remember(out, uv)
        return out

    def _unit(self, names: tuple[str, ...], idx: list[int], uv: np.ndarray,
              prior: dict[str, tuple[float, float]], order) -> dict[str, int]:
        """One unit (a brow or the mouth): NN to last frame, else geometric order, else template."""
        if not idx:
            return {}
        sub = uv[idx]
        nn: dict[str, int] | None = None
        if any(n in prior for n in names):
            m = _greedy_match(sub, names, prior, self.gate)
            nn = {n: idx[j] for n, j in m.items()}
            if len(nn) == len(names) and _order_ok(nn, uv):
                return nn
        geo = order(idx)
        if geo is not None and _order_ok(geo, uv):
            # a complete or recognisable set: trust geometry, unless a blob is far from every
            # remembered point (a stray blob standing in for a missing marker)
            if nn is None or self._geo_plausible(geo, uv, prior):
                return geo
        if nn and _order_ok(nn, uv):
            return nn
        m = _greedy_match(sub, names, self.layout.template, 2.0 * self.gate)
        tm = {n: idx[j] for n, j in m.items()}
        return tm if _order_ok(tm, uv) else {}

    def _geo_plausible(self, geo: dict[str, int], uv: np.ndarray, prior: dict[str, tuple[float, float]]) -> bool:
        far = 2.5 * self.gate
        for n, j in geo.items():
            if n in prior and math.dist(prior[n], uv[j]) > far:
                return False
        return True

    def _remember(self, out: dict[str, int], uv: np.ndarray) -> None:
        for n in self.layout.points:
            if n in out:
                j = out[n]
                self.memory.uv[n] = (float(uv[j, 0]), float(uv[j, 1]))
                self.memory.age[n] = 0
            elif n in self.memory.age:
                self.memory.age[n] += 1
