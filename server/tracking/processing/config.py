"""Configuration of the processing stage (smoothing, fixation, confidence): a pydantic boundary model."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

Smoothing = Literal["one_euro", "buffer", "none"]


class ProcessingConfig(BaseModel):
    """Every tunable of :class:`~server.tracking.processing.PostProcessor`.

    Smoothing is applied per point in source pixels (see ``filters.py``); the One-Euro
    speed term is measured in *face widths per second*, so one setting works at any
    distance from the camera.  Fixation thresholds are in face widths as well.
    """

    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)

    @field_validator("link_cutoffs", mode="before")
    @classmethod
    def _link_from_bool(cls, v: object) -> object:
        if isinstance(v, bool):  # the earlier boolean option
            return "face" if v else "none"
        return v

    smoothing: Smoothing = Field("one_euro", description="one_euro (default) | buffer (paper's memory buffer) | none")
    # One-Euro filter (Casiez et al. 2012), driven by the real frame timestamps.
    min_cutoff: float = Field(0.5, gt=0.0, le=100.0, description="One-Euro cutoff at rest, Hz (with linked cut-offs 0.5 Hz + beta 7 gives the jitter 0.7 Hz + beta 10 gave unlinked)")
    beta: float = Field(7.0, ge=0.0, le=1000.0,
                        description="One-Euro speed coefficient, Hz per (face width / s)")
    marker_min_cutoff: float = Field(
        30.0, gt=0.0, le=1000.0,
        description="One-Euro cutoff at rest for points measured from colour markers (sub-pixel ellipse "
                    "centres: their noise is ~10x below the marker-less detectors', so the rest cut-off that "
                    "gives the same output jitter is far higher; 30 Hz is nearly pass-through at 25-30 fps)")
    motion_noise_sigmas: float = Field(
        2.0, ge=0.0, le=10.0,
        description="head motion (fitted to the points, moves filter state and held points) is shrunk by "
                    "this many standard errors, so detector noise does not move a still head's points")
    link_cutoffs: Literal["features", "face", "none"] = Field(
        "features",
        description="One-Euro linked cut-offs (the rows of a group share the frame's largest cut-off, so "
                    "points that the expression signals subtract lag alike): 'features' = pupils with "
                    "brows (brow raise = brow - pupil), the mouth points, the eye corners; 'face' = all "
                    "points in one group (the earlier default: a saccade or a mouth move opened every "
                    "point); 'none' = every point alone.  true/false are read as 'face'/'none'")
    pupil_beta: float = Field(
        25.0, ge=0.0, le=1000.0,
        description="One-Euro speed coefficient of the pupils, Hz per (face width / s): a saccade is a fast, "
                    "short, large move relative to the head and must open the pupil filter at once")
    pupil_d_cutoff: float = Field(
        10.0, gt=0.0, le=100.0,
        description="cut-off of the pupils' speed estimate, Hz (high: the speed responds within a frame); the "
                    "pupils' speed is the norm of their mean head-relative velocity (conjugate eye movement), "
                    "so independent detector noise averages down")
    ipd_tau_s: float = Field(
        0.0, ge=0.0, le=60.0,
        description="time constant (s) with which the modelled inter-pupil distance relaxes to the detected one; "
                    "frame to frame it follows the face scale (the brows' horizontal spans), so the pupil "
                    "detectors' noise does not enter the signals divided by the IPD (server/tracking/"
                    "pupil_model.py); 0 (default: it costs r brow on lp_d3 and ~0.01 r gaze; 0.5 gains r mouth_wide "
                    "+0.03) or smoothing 'none' = the detected IPD as it is")
    d_cutoff: float = Field(1.0, gt=0.0, le=100.0, description="cutoff of the One-Euro speed estimate, Hz")
    # The mouth group's own One-Euro parameters.  Measured on the four reference clips: the mouth
    # detector's frame-to-frame noise on still-mouth frames is white with sigma ~0.018 (x) / 0.026 (y)
    # IPD per frame, while the reference mouth's own (head-removed) speed is 0.29 IPD/s median, 1.0 p90
    # (speech / jaw: several Hz).  At 0.5 Hz the rest lag is 1/(2 pi fc) = 0.32 s; filtering the
    # reference + that noise puts the error minimum at 3-6 Hz.  The detector's noise speed (after the
    # 1 Hz speed low-pass) is as large as the median signal speed, so beta opens the cut-off on noise
    # about as often as on motion: it added jitter and no accuracy, hence a constant 3 Hz low-pass.
    mouth_min_cutoff: float | None = Field(
        3.0, gt=0.0, le=100.0,
        description="One-Euro cut-off at rest of the mouth points, Hz (None = min_cutoff).  3 Hz: the "
                    "mouth moves at several Hz; its rest lag 53 ms instead of 0.32 s at 0.5 Hz")
    # The mouth's top/bottom points (mouth_open) apart from its corners (mouth_wide): the two signals'
    # errors and spectra differ.  Measured on the four dev clips (raw detector signal vs the
    # reference): mouth_open's error is half white (lag-1 autocorrelation 0.40-0.61, 28% of its
    # power above 5 Hz; white would be 67%) and the signal is fast (speech), so a constant low-pass
    # of the raw mouth_open plateaus at 5-8 Hz (mean r 0.905 at 1 Hz, 0.955 at 3, 0.960 at 5, 0.959
    # at 8, 0.948 unfiltered); mouth_wide's error is slow (lag-1 0.43-0.94, 17% above 5 Hz) on a
    # slow signal, and its low-pass plateaus at 2-3 Hz (0.742 / 0.741; 0.737 at 5) - the common
    # ``mouth_min_cutoff`` 3 Hz.  5 Hz = the low end of mouth_open's plateau (the most white noise
    # removed for the same r).  The two pairs are separate link groups, so each keeps its own.
    mouth_open_min_cutoff: float | None = Field(
        5.0, gt=0.0, le=100.0,
        description="One-Euro cut-off at rest of the mouth's top/bottom points (mouth_open), Hz (None = "
                    "mouth_min_cutoff); linked apart from the corners (mouth_wide).  5 Hz: mouth_open's "
                    "error is half white on a fast signal (raw low-pass r plateau 5-8 Hz), mouth_wide's "
                    "is slow on a slow signal (plateau 2-3 Hz, mouth_min_cutoff)")
    # The brows' own rest cut-off.  Measured on the four dev clips (raw detector brow raise vs the
    # reference, per clip and side): the detector's error is NOT white - its lag-1 autocorrelation
    # is 0.48-0.91 (a slow bias while the detector sits on one edge), so a low-pass removes little
    # of it and only adds lag.  A constant low-pass of the raw raise raises r with the cut-off on
    # all 8 clip-sides up to a plateau at 8-15 Hz (mean r 0.37 at 0.5 Hz, 0.64 at 3, 0.68 at 8,
    # 0.69 unfiltered); white noise of the same size would have put the optimum at 2-5 Hz.  The
    # brows are linked with the pupils (the raise subtracts them), so the pupils' rest cut-off
    # follows; above ~8 Hz that starts to cost the pupil signals (roll), hence 8 Hz (time
    # constant 20 ms, under a frame).  Marker points keep ``marker_min_cutoff``.
    brow_min_cutoff: float | None = Field(
        8.0, gt=0.0, le=100.0,
        description="One-Euro cut-off at rest of the brow points, Hz (None = min_cutoff).  8 Hz: the brow "
                    "detector's error is slow (lag-1 autocorrelation 0.5-0.9), which a low-pass cannot "
                    "remove, so smoothing only lagged the raise (r brow 0.63 at 0.5 Hz, 0.66 at 8 Hz)")
    mouth_beta: float | None = Field(
        0.0, ge=0.0, le=1000.0,
        description="One-Euro speed coefficient of the mouth points, Hz per (face width / s) (None = beta). "
                    "0: the mouth detector's speed estimate is noise-dominated, so beta only added jitter")
    # Memory buffer (paper 3.3.6): moving average of the last N samples.
    buffer_size: int = Field(5, ge=1, le=120, description="memory-buffer length in frames")
    # Fixation.
    hold_frames: int = Field(8, ge=0, le=1000, description="frames a dropped-out point is held before it is dropped")
    hold_seconds: float = Field(0.5, ge=0.0, le=60.0, description="seconds a dropped-out point is held at most")
    mouth_hold_seconds: float | None = Field(
        0.1, ge=0.0, le=60.0,
        description="seconds a dropped-out mouth point is held at most (None = hold_seconds; the shorter "
                    "of the two applies).  0.1 s (a few frames): fixation bridges a brief dropout, marked "
                    "not valid, instead of the mouth vanishing; shorter than the other groups because the "
                    "mouth changes shape within a few frames and its detector drops out on particular "
                    "shapes (pale smiles), so a long-held shape is a biased guess.  0 = never hold (scores "
                    "better on the dev clips: NME 0.053 vs 0.058, but channels go missing on dropouts)")
    conf_floor: float = Field(0.2, ge=0.0, le=1.0, description="detector conf below this counts as a dropout")
    jump_max: float = Field(0.2, gt=0.0, le=10.0,
                            description="largest plausible single-frame move of a point relative to the face "
                                        "box, in face widths; a larger one is treated as a dropout")
    mouth_corner_jump_max: float | None = Field(
        0.05, gt=0.0, le=10.0,
        description="jump_max of the mouth corners, in face widths per frame (None = jump_max): a corner moves "
                    "at most ~0.02 W a frame (the reference mouth's 90th-percentile speed, 1 IPD/s, at 25 fps), "
                    "while the lip colour's extremes jump further onto a cheek patch or a pale lip end for a "
                    "frame; a real fast move is accepted on its second frame (jump_confirm).  The top / bottom "
                    "keep jump_max: a jaw drops faster (0.05 for all four cost r mouth_open)")
    jump_confirm: int = Field(2, ge=1, le=100,
                              description="consecutive consistent 'jumped' observations that are accepted as a "
                                          "real relocation")
    held_conf: float = Field(0.5, ge=0.0, le=1.0,
                             description="confidence factor of a held point at the start of its hold; it then "
                                         "decays linearly to 0 at the hold limit")
    blink_gaze: bool = Field(
        True,
        description="while both pupils are held because the pupil detector does not vouch for them (a "
                    "blink, both eyes squeezed), move the held pair sideways by the detections' common "
                    "horizontal offset from it: the eyes move together, so their mean follows a saccade "
                    "made during the blink, while the pupil distance and the heights stay held.  Causal "
                    "post-processing only: the two-way smoothing of offline track / --lookahead "
                    "(PostProcessor.two_way) ignores it (it fills the gap from both sides, which measured "
                    "better)")
    closed_eyes: bool = Field(
        True,
        description="channels of closing eyes: while an eye reads closed (eye_blink_X, 0..1), its brow height "
                    "and gaze are measured from where its pupil was when last open (carried by the head's "
                    "motion), blended by the blink value, and a winking eye's gaze follows the open eye; so a "
                    "blink no longer reads as a brow raise, nor a wink as a wandering eye.  The points and the "
                    "face frame (roll, scale) stay the detectors' (server/tracking/processing/closed_eyes.py)")
    two_way_cutoff_scale: float = Field(
        0.25, gt=0.0, le=1.0,
        description="factor on the rest cut-offs of the rows with a speed term (beta > 0: pupils, brows, eye "
                    "corners, by default not the mouth, whose mouth_beta is 0) when the post-processor runs in "
                    "the two-way smoothing of offline track / --lookahead (PostProcessor.two_way): the mean of "
                    "a forward and a backward run has no lag, so it can smooth more than the causal live run, "
                    "whose cut-offs trade noise against lag; a fast move still opens those rows' filters, "
                    "while a constant low-pass (the mouth) would attenuate speech-rate motion; 0.25 (0.5 until "
                    "the twenty-seventh session): NME brows and pupils, r mouth_wide and r gaze better on the "
                    "robustness rows, r roll alike (docs/tracking.md, Smoothing)")
    two_way_marker_cutoff_scale: float = Field(
        0.5, gt=0.0, le=1.0,
        description="the same factor for the rows measured from colour markers (with a speed term): their "
                    "noise is ~10x below the detectors', so smoothing them more only attenuates their motion "
                    "(at 0.25, marker NME brows 0.0028 -> 0.0031 on every robustness row)")
    mouth_despike: bool = Field(
        True,
        description="offline track and --lookahead only (they know the next frame): each marker-less mouth "
                    "point's offset from the corners' midpoint is the median over the frame and its two "
                    "neighbours, so a lip edge the detector gets wrong for a single frame (the chin's flush, "
                    "the philtrum) is taken out before the smoothing spreads it; a steady change of shape "
                    "passes unchanged (server/tracking/processing/despike.py); off with smoothing 'none' (the "
                    "detector's points)")
    brow_despike: bool = Field(
        True,
        description="offline track and --lookahead only, as mouth_despike: each marker-less brow point's offset "
                    "from the pupils' midpoint is the median over the frame and its two neighbours (the brow "
                    "raise is measured from the pupils), when both pupils are vouched for in all three frames "
                    "(server/tracking/processing/despike.py)")
    # Timestamps.
    max_gap_s: float = Field(1.0, gt=0.0, le=3600.0,
                             description="a timestamp gap larger than this restarts the filters")
