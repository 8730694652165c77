"""Local calibration of channels: a neutral (the actor's resting values) and per-channel ranges.

Calibrated value of channel c with nominal neutral N, nominal range [L, H], measured neutral n and
measured range [lo, hi] (PROTOCOL.md 5.2 gives N, L, H)::

    d = v - n
    out = N + d * (H - N) / (hi - n)   when d > 0   (and hi - n is large enough)
    out = N + d * (N - L) / (n - lo)   when d < 0   (and n - lo is large enough)

so the actor's neutral reads N and their own extremes read the channel's nominal extremes.  Without a
measured range the scale is 1 (only the neutral shifts); without a measured neutral n = N.  Ranges are
applied to expression channels only (mouth, brows, gaze), not to head pose.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Dict, Tuple

#: v1.1 channels (v1.0's, the blink and the smile channels): name -> (lo, hi, neutral).  Must equal protocol/names.py (a test checks it).
CHANNEL_SPECS: Dict[str, Tuple[float, float, float]] = {
    "mouth_open": (0.0, 1.0, 0.0),
    "mouth_wide": (-1.0, 1.0, 0.0),
    "brow_l_raise": (-1.0, 1.0, 0.0),
    "brow_r_raise": (-1.0, 1.0, 0.0),
    "gaze_x": (-1.0, 1.0, 0.0),
    "gaze_x_l": (-1.0, 1.0, 0.0),
    "gaze_x_r": (-1.0, 1.0, 0.0),
    "head_roll": (-90.0, 90.0, 0.0),
    "head_x": (-1.0, 1.0, 0.0),
    "head_y": (-1.0, 1.0, 0.0),
    "head_scale": (0.25, 4.0, 1.0),
    "eye_blink_l": (0.0, 1.0, 0.0),
    "eye_blink_r": (0.0, 1.0, 0.0),
    "mouth_smile_l": (-1.0, 1.0, 0.0),
    "mouth_smile_r": (-1.0, 1.0, 0.0),
}
#: channels that are ratios (1 = neutral): the local neutral divides them instead of being subtracted
RATIO_CHANNELS = ("head_scale",)
#: channels a range calibration rescales
RANGE_CHANNELS = tuple(n for n in CHANNEL_SPECS if not n.startswith("head_"))
#: a measured half-range smaller than this fraction of the nominal one is ignored (no huge gains)
MIN_SPAN_FRACTION = 0.05
MAX_SCALE = 20.0


@dataclass
class Calibration:
    neutral: Dict[str, float] = field(default_factory=dict)
    ranges: Dict[str, Tuple[float, float]] = field(default_factory=dict)

    def is_empty(self) -> bool:
        return not self.neutral and not self.ranges

    def scales(self, name: str) -> Tuple[float, float]:
        """(positive-side scale, negative-side scale) of channel ``name``."""
        spec = CHANNEL_SPECS.get(name)
        rng = self.ranges.get(name)
        if spec is None or rng is None or name not in RANGE_CHANNELS:
            return 1.0, 1.0
        lo_nom, hi_nom, n_nom = spec
        n = self.neutral.get(name, n_nom)
        lo, hi = rng
        pos = neg = 1.0
        if hi_nom > n_nom and hi - n > MIN_SPAN_FRACTION * (hi_nom - n_nom):
            pos = min(MAX_SCALE, (hi_nom - n_nom) / (hi - n))
        if n_nom > lo_nom and n - lo > MIN_SPAN_FRACTION * (n_nom - lo_nom):
            neg = min(MAX_SCALE, (n_nom - lo_nom) / (n - lo))
        return pos, neg

    def apply(self, channels: Dict[str, float]) -> Dict[str, float]:
        if self.is_empty():
            return channels
        out: Dict[str, float] = {}
        for name, v in channels.items():
            spec = CHANNEL_SPECS.get(name)
            n_nom = spec[2] if spec else 0.0
            n = self.neutral.get(name)
            if n is None:
                n = n_nom
            if name in RATIO_CHANNELS and n > 1e-6:
                # a scale reads relative to the neutral's (the head at twice its neutral size reads
                # 2.0; by subtraction a neutral of 2.0 made 1.0 read as 0.0, half-size as nothing)
                out[name] = n_nom * v / n
                continue
            d = v - n
            pos, neg = self.scales(name)
            out[name] = n_nom + d * (pos if d > 0 else neg)
        return out

    def set_neutral(self, means: Dict[str, float]) -> None:
        self.neutral = {str(k): float(v) for k, v in means.items()}

    def set_ranges(self, ranges: Dict[str, Tuple[float, float]]) -> None:
        self.ranges = {k: (float(lo), float(hi)) for k, (lo, hi) in ranges.items() if k in RANGE_CHANNELS}

    def to_text(self) -> str:
        """A compact JSON string (stored in the tag's container)."""
        if self.is_empty():
            return ""
        return json.dumps({"neutral": self.neutral, "ranges": {k: list(v) for k, v in self.ranges.items()}},
                          sort_keys=True, separators=(",", ":"))

    @classmethod
    def from_text(cls, text: str) -> "Calibration":
        """Parse ``to_text`` output; empty or unreadable text gives an empty calibration."""
        if not text or not text.strip():
            return cls()
        try:
            # (json reads NaN / Infinity, which a hand-edited or damaged tag string may hold: they
            # would reach the rig as nan / inf positions; such an entry is dropped)
            obj = json.loads(text)
            neutral = {str(k): float(v) for k, v in dict(obj.get("neutral", {})).items()
                       if _finite(v)}
            ranges = {}
            for k, v in dict(obj.get("ranges", {})).items():
                lo, hi = float(v[0]), float(v[1])
                if _finite(lo) and _finite(hi) and lo <= hi:
                    ranges[str(k)] = (lo, hi)
            return cls(neutral, ranges)
        except (ValueError, TypeError, AttributeError, IndexError, KeyError):
            return cls()


def _finite(v: object) -> bool:
    """A number that is neither NaN nor infinite (what a calibration may hold)."""
    try:
        return math.isfinite(float(v))  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return False
