"""The neutral face: the feature values at which every expression channel reads 0.

Features are measured in the face-aligned frame (units of inter-pupil distance, IPD):

- ``mouth_gap``: outer-lip gap, ``v(mouth_bottom) - v(mouth_top)`` (along the face's down axis);
- ``mouth_width``: ``|mouth_l - mouth_r|``;
- ``brow_l`` / ``brow_r``: height of ``brow_X_mid`` above ``pupil_X`` along the face's up axis;
- ``gaze_l`` / ``gaze_r``: the raw per-eye gaze (see ``gaze.py``) when looking straight;
- ``smile_l`` / ``smile_r``: height of ``mouth_l`` / ``mouth_r`` above the mouth's vertical centre
  (the mean of ``mouth_top`` and ``mouth_bottom``) along the face's up axis;
- ``roll_deg``: roll of the pupil line;
- ``head_cx`` / ``head_cy``: face-box centre as a fraction of the image width / height;
- ``head_size``: face-box width as a fraction of the image width (None = not known yet; the
  first face seen then sets it, see :class:`PostProcessor`).

Population neutral (used until :meth:`PostProcessor.calibrate_neutral` personalises it)
----------------------------------------------------------------------------------------
Measured by :func:`measure_population_neutral` on ``../shared/data/reference/*.json``
(4 clips, 831 frames, MediaPipe-FaceMesh reference points): a frame counts as neutral-ish
when its inner lips are closed (inner gap < 0.03 IPD; 395 frames); per clip the median of
each feature over those frames is taken, and the clips are averaged with equal weight so a
long clip does not dominate.  Result (per-clip medians in brackets, d0/d12/d18/d3)::

    mouth_width 0.786 IPD  [0.834 0.789 0.733 0.787]
    mouth_gap   0.238 IPD  [0.294 0.235 0.188 0.234]
    brow (l, r) 0.347 / 0.337 IPD -> symmetric 0.34
    gaze (l, r) +0.044 / -0.019  -> symmetric +-0.03 (the pupil sits slightly outward of the
                corner midpoint when looking straight; a mirror-symmetric value generalises
                better than two per-eye numbers from four clips)
    smile (l, r) 0.035 / 0.027 IPD -> symmetric 0.03  [l: 0.036 0.047 0.034 0.021]
    eye width   0.436 IPD (|eye_l_inner - eye_l_outer|, median of all 831 frames)
    face box    2.23 IPD wide (the reference's face box, median of all frames)

The test ``tests/test_processing_neutral.py`` re-measures these on the shared data and
checks the constants below against them.  Head roll, head centre: 0 deg and the image
centre.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Iterable, Mapping

import numpy as np

from server.tracking.result import PointObs

#: population eye width (corner to corner) in IPD, used for ROI-based gaze
EYE_WIDTH_IPD = 0.437
#: population face-box width in IPD, used when a result has pupils but no face box
FACE_W_PER_IPD = 2.23

FEATURES: tuple[str, ...] = ("mouth_gap", "mouth_width", "brow_l", "brow_r", "gaze_l", "gaze_r", "roll_deg",
                             "head_cx", "head_cy", "head_size", "smile_l", "smile_r")


@dataclass(slots=True)
class Neutral:
    """Feature values of the neutral face (see the module docstring for units)."""

    mouth_gap: float = 0.238
    mouth_width: float = 0.786
    brow_l: float = 0.34
    brow_r: float = 0.34
    gaze_l: float = 0.03
    gaze_r: float = -0.03
    roll_deg: float = 0.0
    head_cx: float = 0.5
    head_cy: float = 0.5
    head_size: float | None = None
    smile_l: float = 0.03
    smile_r: float = 0.03
    source: str = "population"  # "population" | "calibrated" | "dict"
    frames: int = 0  # frames averaged (0 for the population neutral)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Neutral":
        """Build from :meth:`to_dict` output; unknown keys or non-numeric values raise ValueError."""
        known = {f.name for f in fields(cls)}
        extra = set(data) - known
        if extra:
            raise ValueError(f"unknown neutral field(s) {sorted(extra)}; expected some of {sorted(known)}")
        out = cls()
        for k, v in data.items():
            if k == "source":
                out.source = str(v)
            elif k == "frames":
                out.frames = int(v)
            elif k == "head_size" and v is None:
                out.head_size = None
            else:
                try:
                    fv = float(v)
                except (TypeError, ValueError) as exc:
                    raise ValueError(f"neutral field {k!r} must be a number, got {v!r}") from exc
                if not math.isfinite(fv):
                    raise ValueError(f"neutral field {k!r} must be finite, got {v!r}")
                setattr(out, k, fv)
        return out


POPULATION_NEUTRAL = Neutral()


def population_neutral() -> Neutral:
    """A fresh copy of the population-average neutral."""
    return replace(POPULATION_NEUTRAL)


class NeutralAccumulator:
    """Averages the features of the next ``frames`` face frames into a :class:`Neutral`.

    A feature missing in some frames is averaged over the frames that have it; one never
    measured keeps the value of the neutral it started from.
    """

    def __init__(self, frames: int, base: Neutral) -> None:
        if frames < 1:
            raise ValueError(f"calibration needs at least 1 frame, got {frames}")
        self.target = int(frames)
        self.base = base
        self.seen = 0
        self._sums: dict[str, float] = {}
        self._counts: dict[str, int] = {}

    @property
    def done(self) -> bool:
        return self.seen >= self.target

    def add(self, features: Mapping[str, float | None]) -> None:
        self.seen += 1
        for k, v in features.items():
            if v is not None and math.isfinite(v):
                self._sums[k] = self._sums.get(k, 0.0) + v
                self._counts[k] = self._counts.get(k, 0) + 1

    def result(self) -> Neutral:
        out = replace(self.base, source="calibrated", frames=self.seen)
        for k, s in self._sums.items():
            setattr(out, k, s / self._counts[k])
        return out


def _p(points: Mapping[str, Any], name: str) -> tuple[float, float] | None:
    v = points.get(name)
    if v is None:
        return None
    if isinstance(v, PointObs):
        return (v.x, v.y)
    return (float(v[0]), float(v[1]))


def measure_population_neutral(clips: Iterable[Iterable[Mapping[str, Any]]],
                               closed_gap: float = 0.03) -> dict[str, float]:
    """The population neutral from reference clips (each an iterable of frames with a ``points`` dict).

    Per clip: frames with inner lip gap < ``closed_gap`` IPD, median of each feature; then the
    mean over clips.  Also returns ``eye_width`` and ``face_w_per_ipd`` (over all frames) and
    ``frames`` / ``neutral_frames`` counts.  Pure numpy, used by the test and to document the numbers.
    """
    per_clip: list[dict[str, float]] = []
    eye_w: list[float] = []
    face_w: list[float] = []
    n_frames = n_neutral = 0
    for clip in clips:
        rows: list[dict[str, float]] = []
        for fr in clip:
            pts = fr.get("points") or {}
            pl, pr = _p(pts, "pupil_l"), _p(pts, "pupil_r")
            if pl is None or pr is None:
                continue
            n_frames += 1
            ipd = math.dist(pl, pr)
            if ipd < 1.0:
                continue
            ax, ay = (pl[0] - pr[0]) / ipd, (pl[1] - pr[1]) / ipd

            def v(name: str) -> float | None:
                q = _p(pts, name)
                return None if q is None else (-(q[0] - pr[0]) * ay + (q[1] - pr[1]) * ax) / ipd

            el, eo = _p(pts, "eye_l_inner"), _p(pts, "eye_l_outer")
            if el is not None and eo is not None:
                eye_w.append(math.dist(el, eo) / ipd)
            if fr.get("face"):
                face_w.append(float(fr["face"][2]) / ipd)
            it, ib = _p(pts, "mouth_inner_top"), _p(pts, "mouth_inner_bottom")
            if it is None or ib is None or math.dist(it, ib) / ipd >= closed_gap:
                continue
            n_neutral += 1
            row: dict[str, float] = {}
            ml, mr = _p(pts, "mouth_l"), _p(pts, "mouth_r")
            if ml is not None and mr is not None:
                row["mouth_width"] = math.dist(ml, mr) / ipd
            vt, vb = v("mouth_top"), v("mouth_bottom")
            if vt is not None and vb is not None:
                row["mouth_gap"] = vb - vt
                for side in ("l", "r"):
                    vc = v(f"mouth_{side}")
                    if vc is not None:
                        row[f"smile_{side}"] = 0.5 * (vt + vb) - vc
            for side in ("l", "r"):
                vb_ = v(f"brow_{side}_mid")
                vp = v(f"pupil_{side}")
                if vb_ is not None and vp is not None:
                    row[f"brow_{side}"] = vp - vb_
            from server.tracking.processing.gaze import gaze_from_corners  # local: gaze imports us

            for side, (c0n, c1n) in (("l", ("eye_l_inner", "eye_l_outer")), ("r", ("eye_r_outer", "eye_r_inner"))):
                c0, c1, pp = _p(pts, c0n), _p(pts, c1n), _p(pts, f"pupil_{side}")
                if c0 is not None and c1 is not None and pp is not None:
                    g = gaze_from_corners(pp, c0, c1)
                    if g is not None:
                        row[f"gaze_{side}"] = g
            rows.append(row)
        if rows:
            keys = sorted({k for r in rows for k in r})
            per_clip.append({k: float(np.median([r[k] for r in rows if k in r])) for k in keys})
    out: dict[str, float] = {}
    for k in sorted({k for c in per_clip for k in c}):
        out[k] = float(np.mean([c[k] for c in per_clip if k in c]))
    out["eye_width"] = float(np.median(eye_w)) if eye_w else float("nan")
    out["face_w_per_ipd"] = float(np.median(face_w)) if face_w else float("nan")
    out["frames"] = float(n_frames)
    out["neutral_frames"] = float(n_neutral)
    out["clips"] = float(len(per_clip))
    return out
