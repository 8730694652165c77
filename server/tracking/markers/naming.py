"""Naming marker blobs onto face points: face-aligned frame, geometric ordering, identity over time.

All decisions are taken in face coordinates ``(u, v)``: inter-pupil distances (IPD) from the
eye-line centre, ``u`` along the eye line towards the image right (the actor's LEFT), ``v``
perpendicular to it, up the face.  Head translation, scale and roll cancel in this frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable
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
        """The frame a face box implies: the eye-line centre at the box's eye position, turned by
        ``roll`` about the box centre (the box of a tilted head is its own, upright one)."""
        x, y, w, h = box
        ax, ay = math.cos(roll), math.sin(roll)
        # the eye position's offset from the box centre, in the face's (across, up) axes
        du, dv = (BOX_EYE_X - 0.5) * w, (0.5 - BOX_EYE_Y) * h
        ox = x + 0.5 * w + du * ax + dv * ay
        oy = y + 0.5 * h + du * ay - dv * ax
        return cls(ox, oy, ax, ay, BOX_IPD * w, False)

    def to_face(self, pts: np.ndarray) -> np.ndarray:
        """(N, 2) source pixels -> (N, 2) face coordinates (u, v)."""
        d = pts - (self.ox, self.oy)
        u = (d[:, 0] * self.ax + d[:, 1] * self.ay) / self.ipd
        v = (d[:, 0] * self.ay - d[:, 1] * self.ax) / self.ipd
        return np.stack([u, v], axis=1)

    def to_image(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) face coordinates -> (N, 2) source pixels (inverse of :meth:`to_face`)."""
        u, v = uv[:, 0] * self.ipd, uv[:, 1] * self.ipd
        return np.stack([self.ox + u * self.ax + v * self.ay, self.oy + u * self.ay - v * self.ax], axis=1)

    @property
    def roll(self) -> float:
        return math.atan2(self.ay, self.ax)


def _greedy_match(cands: np.ndarray, names: tuple[str, ...], prior: dict[str, tuple[float, float]],
                  gate: float, allowed: np.ndarray | None = None) -> dict[str, int]:
    """Nearest-neighbour assignment: closest (name, candidate) pairs first, each used once, within gate.

    ``allowed`` (len(names) x len(cands) bool), when given, forbids some pairs (colour roles).
    """
    named = [i for i, n in enumerate(names) if n in prior]
    if not named or len(cands) == 0:
        return {}
    p = np.array([prior[names[i]] for i in named])
    return _greedy_pairs(cands, [names[i] for i in named], p,
                         gate, None if allowed is None else allowed[named])


def _greedy_pairs(cands: np.ndarray, names: list[str], p: np.ndarray, gate: float,
                  allowed: np.ndarray | None) -> dict[str, int]:
    """:func:`_greedy_match` on prior positions ``p`` (len(names) x 2) given as an array."""
    dx = cands[None, :, 0] - p[:, None, 0]
    dy = cands[None, :, 1] - p[:, None, 1]
    d = np.sqrt(dx * dx + dy * dy)   # (names, cands); the same values as a 2-norm over (dx, dy)
    if allowed is not None:
        d = np.where(allowed, d, np.inf)
    ncand = d.shape[1]
    order = np.argsort(d, axis=None)
    # pairs within the gate only: the sorted distances are cut at the first one beyond it
    k = int(np.searchsorted(d.ravel()[order], gate, side="right"))
    out: dict[str, int] = {}
    used: set[int] = set()
    for flat in order[:k].tolist():
        i, j = divmod(flat, ncand)
        name = names[i]
        if name in out or j in used:
            continue
        out[name] = j
        used.add(j)
        if len(out) == len(names):
            break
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
        top, bot = uv[assign["mouth_top"]], uv[assign["mouth_bottom"]]
        # top above bottom, both near the mouth's midline
        if top[1] <= bot[1] or abs(top[0] - bot[0]) > 0.3:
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
    """Last known position (image and face coordinates) of each named marker, and its age in frames."""

    xy: dict[str, tuple[float, float]]
    uv: dict[str, tuple[float, float]]
    age: dict[str, int]


def _role_allows(role: str, name: str) -> bool:
    return role == "all" or (role == "brows") == name.startswith("brow_")


class MarkerNamer:
    """Assigns blob indices to layout point names, keeping identity across frames.

    Per unit (actor's left brow, right brow, mouth):
    1. nearest-neighbour against the last known positions of the unit's markers (image space,
       compensated for the head's global shift, gate ``gate`` IPD) -- if it names the whole
       unit consistently, done;
    2. else geometric ordering of the blobs in the unit's face region (complete unit, or the
       mouth with one point missing);
    3. else the partial nearest-neighbour result (the missing marker stays missing);
    4. else, only when the unit has no recent history, the template positions.
    The face frame matters only for regions and ordering; identity does not depend on it, so a
    face box that lags for a few frames does not shuffle or drop the markers.
    """

    def __init__(self, layout: Layout, max_age: int = 8, gate: float = 0.16) -> None:
        self.layout = layout
        self.max_age = max_age
        self.gate = gate
        self.memory = Memory({}, {}, {})
        # the layout's units, looked up once (per frame they are only read)
        self._bl, self._br, self._mn = layout.unit(BROW_L), layout.unit(BROW_R), layout.unit(MOUTH)
        self._has_brows, self._has_mouth = bool(layout.brows), bool(layout.mouth)

    def reset(self) -> None:
        self.memory = Memory({}, {}, {})

    def regions(self, uv: np.ndarray, roles: list[str], frame: FaceFrame) -> tuple[list[int], list[int]]:
        """Indices of candidates in the brow and mouth regions, by colour role and position."""
        slack = 0.0 if frame.from_pupils else 0.25
        u, v = uv[:, 0], uv[:, 1]
        au = np.abs(u)
        in_brow = ((v >= BROW_V[0] - slack) & (v <= BROW_V[1] + slack) & (au <= BROW_U + slack)).tolist()
        in_mouth = ((v >= MOUTH_V[0] - slack) & (v <= MOUTH_V[1] + slack) & (au <= MOUTH_U + slack)).tolist()
        brows, mouth = [], []
        for j, role in enumerate(roles):
            if in_brow[j] and role in ("all", "brows") and self._has_brows:
                brows.append(j)
            elif in_mouth[j] and role in ("all", "mouth") and self._has_mouth:
                mouth.append(j)
        return brows, mouth

    # ---- identity from the previous frames --------------------------------------------------
    def _nearest(self, xy: np.ndarray, roles: list[str], frame: FaceFrame) -> dict[str, int]:
        """NN against the remembered markers, moved by the best of several motion hypotheses.

        Hypotheses: the face frame's own motion (remembered face coordinates mapped through
        this frame), no motion, and every shift that carries a just-seen marker onto a blob.
        The one that brings most remembered markers within the gate of a blob wins (ties: the
        smaller total distance), so neither a lagging face box nor a fast head move breaks identity.
        """
        mem = self.memory
        names = [n for n in mem.xy if mem.age.get(n, 99) <= self.max_age]
        if not names or len(xy) == 0:
            return {}
        if all(r == "all" for r in roles):
            allowed = None  # every blob may be every point
        else:
            allowed = np.array([[_role_allows(r, n) for r in roles] for n in names])
        gate = self.gate * frame.ipd
        p_img = np.array([mem.xy[n] for n in names])
        p_face = frame.to_image(np.array([mem.uv[n] for n in names]))
        fresh = [i for i, n in enumerate(names) if mem.age[n] == 0]
        shifts = (xy[None, :, :] - p_img[fresh][:, None, :]).reshape(-1, 2)
        sx, sy = shifts[:, 0], shifts[:, 1]
        shifts = shifts[np.sqrt(sx * sx + sy * sy) < 1.0 * frame.ipd]
        hyps = np.concatenate([p_face[None], p_img[None], p_img[None] + shifts[:, None, :]], axis=0)
        # (H, names, cands) squared distances; sqrt only of the per-name minimum (monotone, so
        # the same values as the minimum of the 2-norms)
        dx = hyps[:, :, None, 0] - xy[None, None, :, 0]
        dy = hyps[:, :, None, 1] - xy[None, None, :, 1]
        np.multiply(dx, dx, out=dx)
        np.multiply(dy, dy, out=dy)
        d2 = np.add(dx, dy, out=dx)
        if allowed is not None:
            d2 = np.where(allowed[None], d2, np.inf)
        best = np.sqrt(d2.min(axis=2))
        inl = best < gate
        score = inl.sum(axis=1) - np.where(inl, best, 0.0).sum(axis=1) / (gate * (len(names) + 1))
        h = int(np.argmax(score))
        return _greedy_pairs(xy, names, hyps[h], gate, allowed)

    def assign(self, xy: np.ndarray, uv: np.ndarray, roles: list[str], frame: FaceFrame) -> dict[str, int]:
        nn = self._nearest(xy, roles, frame)
        brow_idx, mouth_idx = self.regions(uv, roles, frame)
        bl, br, mn = self._bl, self._br, self._mn
        left_idx: list[int] = []
        right_idx: list[int] = []
        if brow_idx:
            if len(brow_idx) == len(bl) + len(br):
                s = sorted(brow_idx, key=lambda j: uv[j, 0])
                right_idx, left_idx = s[: len(br)], s[len(br):]
            else:
                left_idx = [j for j in brow_idx if uv[j, 0] >= 0.0]
                right_idx = [j for j in brow_idx if uv[j, 0] < 0.0]
        units = (
            (bl, left_idx, lambda i: _order_brow_side(i, uv, bl, True) if len(i) == len(bl) else None),
            (br, right_idx, lambda i: _order_brow_side(i, uv, br, False) if len(i) == len(br) else None),
            (mn, mouth_idx, lambda i: _order_mouth(i, uv, mn)),
        )
        out: dict[str, int] = {}
        for names, idx, order in units:
            if not names:
                continue
            got = self._unit(names, idx, uv, nn, order)
            if set(got.values()) & set(out.values()):
                continue  # a blob claimed by an earlier unit: leave this unit missing
            out.update(got)
        if not _order_ok(out, uv):
            # each unit passed alone, so the brow sides crossed: drop the brows, not invent them
            out = {k: v for k, v in out.items() if k.startswith("mouth")}
        self._remember(out, xy, uv)
        return out

    def _unit(self, names: tuple[str, ...], idx: list[int], uv: np.ndarray, nn: dict[str, int],
              order: Callable[[list[int]], dict[str, int] | None]) -> dict[str, int]:
        u_nn = {n: nn[n] for n in names if n in nn}
        if len(u_nn) == len(names) and _order_ok(u_nn, uv):
            return u_nn
        history = any(self.memory.age.get(n, 99) <= self.max_age for n in names)
        geo = order(idx) if idx else None
        # a complete (or recognisable) set named by geometry beats a partial NN result: after a
        # fast move or dropped frames NN may recognise only some markers, while stray blobs are
        # kept out of the unit's region by the size, shape and region filters
        if geo and _order_ok(geo, uv):
            return geo
        if u_nn and _order_ok(u_nn, uv):
            return u_nn
        if history or not idx:
            # recent history but nothing matches it and geometry cannot name the blobs:
            # report the unit missing rather than guess from the template
            return {}
        m = _greedy_match(uv[idx], names, self.layout.template, 2.0 * self.gate)
        tm = {n: idx[j] for n, j in m.items()}
        if len(names) >= 2 and len(tm) < 2:
            return {}  # a lone blob is not named from the template alone
        return tm if _order_ok(tm, uv) else {}

    def _remember(self, out: dict[str, int], xy: np.ndarray, uv: np.ndarray) -> None:
        for n in self.layout.points:
            if n in out:
                j = out[n]
                self.memory.xy[n] = (float(xy[j, 0]), float(xy[j, 1]))
                self.memory.uv[n] = (float(uv[j, 0]), float(uv[j, 1]))
                self.memory.age[n] = 0
            elif n in self.memory.age:
                self.memory.age[n] += 1
