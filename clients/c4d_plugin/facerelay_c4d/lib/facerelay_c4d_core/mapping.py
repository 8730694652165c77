"""Mapping: which value (a channel or an ARKit name) drives which target, and how.

A row's value is ``clamp(gain * source + offset, min, max)``, then smoothed once per new frame with
``y += (1 - smooth) * (x - y)`` (smooth 0 = raw, 0.9 = heavy).  Sources are read from the
*calibrated* channels; ARKit values are derived from those (so a calibrated jaw also calibrates
``jawOpen``).  Targets are plain values; the Cinema 4D adapter resolves them to parameters.

Text form, one row a line (``#`` starts a comment)::

    jawOpen      -> morph:jawOpen
    mouth_open   -> userdata:Mouth Open  gain=2 max=1.5
    head_roll    -> rot.b:Head  gain=-1 smooth=0.5
    brow_l_raise -> pos.y:Brow_L  gain=2 offset=10

Target kinds: ``morph:NAME`` (a Pose Morph strength, by morph name), ``userdata:NAME`` (a user-data
field on the tag's object, by name), ``pos.x|pos.y|pos.z|rot.h|rot.p|rot.b:OBJECT`` (a position
component in scene units or a rotation component in degrees; no OBJECT = the tag's object).
"""

from __future__ import annotations

import difflib
import math
import re
from dataclasses import dataclass, replace
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

from .calibration import Calibration
from .frames import FaceFrame

MORPH = "morph"
USERDATA = "userdata"
PSR = "psr"
PSR_COMPONENTS = ("pos.x", "pos.y", "pos.z", "rot.h", "rot.p", "rot.b")
OPTION_KEYS = ("gain", "offset", "min", "max", "smooth")

#: ARKit names of v1.1 in hello order (the server's hello is authoritative at run time; v1.1 appended
#: eyeBlinkLeft/Right and mouthSmileLeft/Right, mouthFrownLeft/Right, a v1.0 server simply has none).
#: The name ARKIT_V1 is kept: v1.x.
ARKIT_V1 = ("jawOpen", "mouthClose", "mouthStretchLeft", "mouthStretchRight", "mouthPucker", "mouthFunnel",
            "browInnerUp", "browOuterUpLeft", "browOuterUpRight", "browDownLeft", "browDownRight",
            "eyeLookOutLeft", "eyeLookInLeft", "eyeLookInRight", "eyeLookOutRight", "eyeBlinkLeft", "eyeBlinkRight",
            "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight")


@dataclass(frozen=True)
class Target:
    kind: str  # MORPH, USERDATA or PSR
    name: str  # morph name, user-data name, or object name ("" = the tag's object)
    component: str = ""  # PSR only: one of PSR_COMPONENTS

    def text(self) -> str:
        if self.kind == PSR:
            return "%s:%s" % (self.component, self.name)
        return "%s:%s" % (self.kind, self.name)

    @staticmethod
    def parse(text: str) -> "Target":
        kind, sep, name = text.strip().partition(":")
        kind = kind.strip().lower()
        name = name.strip()
        if kind in PSR_COMPONENTS:
            return Target(PSR, name, kind)
        if not sep:
            raise ValueError("target %r: expected KIND:NAME (morph:, userdata:, pos.x: ...)" % text.strip())
        if kind in (MORPH, "posemorph", "pose"):
            if not name:
                raise ValueError("morph target needs a morph name")
            return Target(MORPH, name)
        if kind in (USERDATA, "ud"):
            if not name:
                raise ValueError("userdata target needs a field name")
            return Target(USERDATA, name)
        raise ValueError("unknown target kind %r (morph, userdata, %s)" % (kind, ", ".join(PSR_COMPONENTS)))


@dataclass(frozen=True)
class MappingRow:
    source: str
    target: Target
    gain: float = 1.0
    offset: float = 0.0
    lo: Optional[float] = None
    hi: Optional[float] = None
    smooth: float = 0.0

    def shape(self, x: float) -> float:
        y = self.gain * x + self.offset
        if self.lo is not None and y < self.lo:
            y = self.lo
        if self.hi is not None and y > self.hi:
            y = self.hi
        return y

    def text(self) -> str:
        opts = []
        if self.gain != 1.0:
            opts.append("gain=%g" % self.gain)
        if self.offset != 0.0:
            opts.append("offset=%g" % self.offset)
        if self.lo is not None:
            opts.append("min=%g" % self.lo)
        if self.hi is not None:
            opts.append("max=%g" % self.hi)
        if self.smooth:
            opts.append("smooth=%g" % self.smooth)
        return ("%-16s -> %s  %s" % (self.source, self.target.text(), " ".join(opts))).rstrip()


_OPT_SPLIT = re.compile(r"\s+(?=(?:%s)\s*=)" % "|".join(OPTION_KEYS), re.IGNORECASE)
#: ``word=`` in what should be the target: an option key that is none of OPTION_KEYS
_STRAY_OPTION = re.compile(r"\s([A-Za-z_][\w.]*)\s*=")


def parse_row(line: str) -> MappingRow:
    """One text line -> a row; raises ValueError with a readable reason."""
    source, arrow, rest = line.partition("->")
    if not arrow:
        raise ValueError("expected 'SOURCE -> TARGET'")
    source = source.strip()
    if not source or " " in source:
        raise ValueError("source must be one channel or ARKit name")
    pieces = _OPT_SPLIT.split(" " + rest.strip())
    stray = _STRAY_OPTION.search(pieces[0])
    if stray:  # e.g. "gian=2": it would become part of the target's name, never found
        raise ValueError("unknown option %r (options: %s)" % (stray.group(1), ", ".join(OPTION_KEYS)))
    target = Target.parse(pieces[0])
    values: Dict[str, float] = {}
    for piece in pieces[1:]:
        key, _, val = piece.partition("=")
        key = key.strip().lower()
        try:
            num = float(val.strip())
        except ValueError:
            raise ValueError("%s=%r is not a number" % (key, val.strip())) from None
        if not math.isfinite(num):
            raise ValueError("%s must be finite" % key)
        values[key] = num
    smooth = values.get("smooth", 0.0)
    if not 0.0 <= smooth < 1.0:
        raise ValueError("smooth must be at least 0 and below 1 (e.g. 0.9)")
    lo, hi = values.get("min"), values.get("max")
    if target.kind == MORPH:
        lo = 0.0 if lo is None else lo
        hi = 1.0 if hi is None else hi
    if lo is not None and hi is not None and lo > hi:
        raise ValueError("min is above max")
    return MappingRow(source, target, values.get("gain", 1.0), values.get("offset", 0.0), lo, hi, smooth)


def parse_mapping(text: str) -> Tuple[List[MappingRow], List[str]]:
    """Text -> (rows, errors); a bad line is reported as ``line N: reason`` and skipped."""
    rows: List[MappingRow] = []
    errors: List[str] = []
    for i, raw in enumerate((text or "").splitlines(), 1):
        line = raw.split("#", 1)[0].strip() if not raw.lstrip().startswith("#") else ""
        if not line:
            continue
        try:
            rows.append(parse_row(line))
        except ValueError as exc:
            errors.append("line %d: %s" % (i, exc))
    return rows, errors


def format_mapping(rows: Iterable[MappingRow]) -> str:
    return "\n".join(r.text() for r in rows) + "\n"


# --------------------------------------------------------------------------------- defaults


def _norm(s: str) -> str:
    return re.sub(r"[\s_\-.]", "", s).lower()


def match_source(name: str, sources: Sequence[str]) -> Optional[str]:
    """The source a morph / user-data name refers to: exact (ignoring case and ``_ -.`` spaces),
    or a name ending in a source after a separator (``Face.jawOpen``, ``FR_mouth_open``)."""
    n = _norm(name)
    for s in sources:
        if _norm(s) == n:
            return s
    for i, ch in enumerate(name):  # longest tail after a separator first
        if ch in ".:|_ -":
            tail = _norm(name[i + 1:])
            if not tail:
                continue
            for s in sources:
                if _norm(s) == tail:
                    return s
    return None


def default_rows(morph_names: Sequence[str], userdata_names: Sequence[str] = (),
                 sources: Sequence[str] = ()) -> List[MappingRow]:
    """Rows for every morph / user-data field whose name is an ARKit or channel name."""
    from .calibration import CHANNEL_SPECS

    known = list(sources) or list(ARKIT_V1) + list(CHANNEL_SPECS)
    rows: List[MappingRow] = []
    for m in morph_names:
        src = match_source(m, known)
        if src is not None:
            rows.append(MappingRow(src, Target(MORPH, m), lo=0.0, hi=1.0))
    for u in userdata_names:
        src = match_source(u, known)
        if src is not None:
            rows.append(MappingRow(src, Target(USERDATA, u)))
    return rows


# ------------------------------------------------------------------------------------- points


@dataclass(frozen=True)
class PointsConfig:
    """Points drive null objects named ``prefix + point name``: x/y from image pixels."""

    enabled: bool = False
    scale: float = 0.1  # scene units per image pixel
    mirror: bool = False  # flip x (a mirror view)
    prefix: str = "FR_"

    def targets(self, frame: FaceFrame) -> Dict[Target, float]:
        if not self.enabled:
            return {}
        w, h = frame.size
        sx = -self.scale if self.mirror else self.scale
        out: Dict[Target, float] = {}
        for name, (x, y, _conf, _valid) in frame.points.items():
            obj = self.prefix + name
            out[Target(PSR, obj, "pos.x")] = (x - 0.5 * w) * sx
            out[Target(PSR, obj, "pos.y")] = -(y - 0.5 * h) * self.scale
        return out


# ------------------------------------------------------------------------------------- mapper


class Mapper:
    """Evaluates rows on frames; holds smoothing state (one Mapper per tag)."""

    def __init__(self, rows: Sequence[MappingRow], calibration: Optional[Calibration] = None,
                 points: Optional[PointsConfig] = None) -> None:
        self.rows = list(rows)
        self.calibration = calibration or Calibration()
        self.points = points or PointsConfig()
        self._state: Dict[Tuple[str, Target], float] = {}
        self._last_key: Optional[Tuple[int, int]] = None
        self._last: Dict[Target, float] = {}
        self.missing_sources: List[str] = []
        #: sources the server does not have at all (not in its hello), each with a suggestion
        self.unknown_sources: List[str] = []

    def reset(self) -> None:
        self._state.clear()
        self._last_key = None
        self._last = {}

    def sources(self, frame: FaceFrame) -> Dict[str, float]:
        """Calibrated channels plus ARKit values derived from them."""
        channels = self.calibration.apply(frame.channels)
        values = dict(frame.arkit(channels))
        values.update(channels)
        return values

    def evaluate(self, frame: FaceFrame) -> Dict[Target, float]:
        """Target values for ``frame``.  The same frame again returns the same values (smoothing
        advances once per frame); frames without a tracked face hold the last values."""
        key = (frame.stream, frame.seq)
        if key == self._last_key:
            return self._last
        self._last_key = key
        if not frame.tracking:
            return self._last
        values = self.sources(frame)
        out: Dict[Target, float] = dict(self._last)
        missing = []
        for row in self.rows:
            x = values.get(row.source)
            if x is None:
                missing.append(row.source)
                continue
            y = row.shape(x)
            skey = (row.source, row.target)
            prev = self._state.get(skey)
            if prev is not None and row.smooth > 0.0:
                y = prev + (1.0 - row.smooth) * (y - prev)
            self._state[skey] = y
            out[row.target] = y
        out.update(self.points.targets(frame))
        self.missing_sources = sorted(set(missing))
        if frame.source_names:
            known = frame.source_names
            self.unknown_sources = [_with_suggestion(s, known) for s in self.missing_sources if s not in known]
        self._last = out
        return out


def _with_suggestion(name: str, known: Sequence[str]) -> str:
    """``name``, and the closest known name when there is one (``mouht_open (mouth_open?)``)."""
    close = difflib.get_close_matches(name, list(known), n=1, cutoff=0.6)
    return "%s (%s?)" % (name, close[0]) if close else name


def with_rows(mapper: Mapper, rows: Sequence[MappingRow]) -> Mapper:
    """A new mapper with other rows and the same calibration/points (smoothing restarts)."""
    return Mapper(rows, mapper.calibration, replace(mapper.points))
