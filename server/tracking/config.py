"""Tracker configuration (pydantic: it crosses the boundary from CLI / settings / UI).

Every constant here is expressed relative to the face (fractions of the face-box width or
of the inter-pupil distance) so that it holds at any resolution and any face size.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class FaceConfig(_Section):
    """Haar face detector + tracker."""

    cascade: str = Field("haarcascade_frontalface_alt.xml",
                         description="cascade file name (in cv2.data.haarcascades) or a path")
    #: full-frame detection: smallest face as a fraction of the shorter image side
    min_face_frac: float = Field(0.12, gt=0.0, le=1.0)
    #: full-frame detection runs on an image scaled so that the smallest face is this many px
    detect_min_px: int = Field(28, ge=20, le=200)
    #: tracking: the search window is scaled so that the current face is this many px wide
    track_px: int = Field(36, ge=24, le=256)
    #: tracking: Haar pyramid step within the scale range
    track_scale_factor: float = Field(1.08, gt=1.0, le=1.5)
    #: tracking: search window = box grown by this fraction of its width on every side
    search_margin: float = Field(0.35, ge=0.05, le=2.0)
    #: tracking: accepted face size relative to the current one, both ways (1.25 = +-25%)
    scale_range: float = Field(1.25, gt=1.0, le=3.0)
    #: Haar runs on every Nth tracked frame; in between, the box is carried by the face's
    #: phase-correlation shift (1 = Haar on every frame, the default: see docs/tracking.md)
    haar_every: int = Field(1, ge=1, le=16)
    #: a full-frame re-detection runs at least this often while tracking (seconds; 0 = never)
    redetect_interval_s: float = Field(3.0, ge=0.0)
    #: the periodic check looks only for faces at least this fraction of the tracked width
    #: (a larger face elsewhere), on a frame scaled so that size is ``detect_min_px``
    larger_frac: float = Field(0.8, gt=0.0, le=2.0)
    #: a miss in the tracking window is searched again in a window grown by this (face widths)
    #: around the velocity-predicted box before any full-frame search (fast head moves)
    lost_margin: float = Field(1.0, ge=0.05, le=3.0)
    #: while Haar misses (within ``hold_s``), the box follows the last detected face's
    #: appearance when its normalised cross-correlation is at least this (1 = never)
    bridge_min_score: float = Field(0.7, ge=0.0, le=1.0)
    #: missed detections in the tracking window are bridged (box held) for this long
    hold_s: float = Field(0.25, ge=0.0)
    #: Haar neighbours required (higher = fewer false faces)
    min_neighbors: int = Field(3, ge=1, le=20)
    #: stabilisation (One-Euro on the box): cut-off at rest (Hz) for position / size, and
    #: how fast the cut-off rises with speed (per face width per second)
    min_cutoff: float = Field(1.0, gt=0.0)
    scale_cutoff: float = Field(0.5, gt=0.0)
    beta: float = Field(8.0, ge=0.0)
    #: stabilisation: the box only moves by the part of a change beyond this fraction of
    #: its width (position) / this relative size change (scale)
    deadband_pos: float = Field(0.01, ge=0.0, le=0.5)
    deadband_scale: float = Field(0.02, ge=0.0, le=0.5)
    #: stabilisation: the filtered box is never further than this (face widths) behind the
    #: detection: about 2 sigma of the Haar box jitter (sigma 1.1-1.4 % W measured on the dev
    #: clips), so most noise stays filtered while a fast head move is followed (0 = no bound)
    max_lag: float = Field(0.03, ge=0.0, le=1.0)
    #: equalise the histogram of the search window (robust to exposure, small cost)
    equalize: bool = True
    #: no face for this long (seconds; a new source counts from its first frame): the
    #: whole-frame search (17-60 ms a frame on a 640 x 480 room) is idle-gated.  It then runs
    #: when the scene changed since the last fruitless search (a thumbnail cell of 16 x 16 px
    #: moved by ``idle_change`` grey levels), at most every ``idle_min_gap_s``, and anyway every
    #: ``idle_interval_s``; the frames in between are "no face" at once (``idle_skips``).
    #: ``idle_interval_s`` 0 turns the gate off (a whole-frame search on every faceless frame)
    idle_after_s: float = Field(1.0, ge=0.0)
    idle_interval_s: float = Field(0.5, ge=0.0)
    idle_min_gap_s: float = Field(0.1, ge=0.0)
    idle_change: float = Field(12.0, ge=0.0, le=255.0)


class PupilConfig(_Section):
    #: the CDF threshold keeps this darkest fraction of the (eye) pixels
    cdf_fraction: float = Field(0.05, gt=0.0, lt=1.0)
    #: maximum search threshold (fraction of the min..max range)
    peak_fraction: float = Field(0.95, gt=0.0, le=1.0)
    #: work size: the eye ROI is scaled so that its width is this many px
    work_px: int = Field(48, ge=16, le=256)


class BrowConfig(_Section):
    work_px: int = Field(48, ge=16, le=256)


class MouthConfig(_Section):
    work_px: int = Field(64, ge=16, le=256)
    #: move the mouth's top / bottom towards the head's turn, read from the brows' inner ends
    #: (``server/tracking/yaw.py``); off: the detector's points as they are
    yaw_parallax: bool = True


class TrackerConfig(_Section):
    """The whole tracking core's configuration."""

    mode: Literal["markerless", "markers"] = "markerless"
    #: marker profile: preset name (blue/green/magenta/yellow) or a profile file path
    markers: str = "blue"
    face: FaceConfig = Field(default_factory=FaceConfig)
    pupils: PupilConfig = Field(default_factory=PupilConfig)
    brows: BrowConfig = Field(default_factory=BrowConfig)
    mouth: MouthConfig = Field(default_factory=MouthConfig)
    #: run the post-processing (smoothing, fixation, channels) when it is available
    postprocess: bool = True
    #: options handed to the post-processor (its own config model validates them)
    processing: dict[str, Any] = Field(default_factory=dict)
    #: frames smaller than this (either side, px) are rejected as "no face"
    min_frame_px: int = Field(48, ge=8)
