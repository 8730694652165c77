"""The pupils' full-resolution vertical refinement (``pupils.refine_pupil``) on synthetic eyes with
exact truth: finer sub-pixel tracking than the 48-px work image, x untouched, safe at the border."""

from __future__ import annotations

from collections.abc import Callable
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

import server.tracking.pupils as pupils
from server.tracking.pupils import PupilDetector, refine_pupil
from server.tracking.rois import select_rois

BOX = (100.0, 100.0, 240.0, 240.0)
SKIN = 170


def _face(centres: dict[str, tuple[float, float]], lid_frac: float = 0.0) -> np.ndarray:
    """A 440 px grey frame: skin, brows, two eyes (sclera + a dark iris at sub-pixel ``centres``)
    whose upper lid (skin with a lash line at its edge) covers ``lid_frac`` of the iris diameter."""
    img = np.full((440, 440), SKIN, np.uint8)
    rois = select_rois(BOX, 440, 440)
    f = 16  # sub-pixel drawing: 4 fractional bits
    for side, (px, py) in centres.items():
        x0, y0, rw, rh = rois[f"eye_{side}"]
        ex, ey = int(x0 + 0.5 * rw), int(round(py))
        cv2.line(img, (x0 + 10, y0 + int(0.3 * rh)), (x0 + rw - 10, y0 + int(0.3 * rh)), 90, 5)  # brow
        ri = 0.11 * rw
        cv2.ellipse(img, (ex, ey), (30, 13), 0, 0, 360, 225, -1)
        cv2.circle(img, (int(round(px * f)), int(round(py * f))), int(ri * f), 55, -1,
                   lineType=cv2.LINE_AA, shift=4)
        if lid_frac > 0:
            lid_y = int(round(py - ri + 2 * ri * lid_frac))
            cv2.rectangle(img, (ex - 34, y0 + int(0.45 * rh)), (ex + 34, lid_y), SKIN, -1)
            cv2.line(img, (ex - 30, lid_y), (ex + 30, lid_y), 70, 2)
    return cv2.GaussianBlur(img, (0, 0), 0.8)


def _centres(dy: float = 0.0) -> dict[str, tuple[float, float]]:
    rois = select_rois(BOX, 440, 440)
    return {s: (rois[f"eye_{s}"][0] + 0.5 * rois[f"eye_{s}"][2] + 0.3,
                rois[f"eye_{s}"][1] + 0.68 * rois[f"eye_{s}"][3] + 0.2 + dy) for s in ("r", "l")}


def _detect(img: np.ndarray, monkeypatch: pytest.MonkeyPatch,
            refine: Callable | None = None) -> dict[str, tuple[float, float]]:
    if refine is not None:
        monkeypatch.setattr(pupils, "refine_pupil", refine)
    det = PupilDetector()
    rois = select_rois(BOX, 440, 440)
    for _ in range(3):  # settle the temporal prior
        out = det.detect_pair(img, rois, BOX)
    monkeypatch.undo()
    assert out["r"].pupil is not None and out["l"].pupil is not None
    return {s: out[s].pupil for s in ("r", "l")}  # type: ignore[misc]


@pytest.mark.parametrize("lid", [0.0, 0.2])
def test_refined_pupil_follows_sub_pixel_motion_better_than_the_work_image(
        lid: float, monkeypatch: pytest.MonkeyPatch) -> None:
    """The iris moved down in quarter-pixel steps over 3 px: the refined vertical error scatters
    at most half as much as the 48-px work image's (whose lattice + parabola locks to its ~1.6 px
    pixels), with a lid over the iris too."""
    work, refined = [], []
    for dy in np.arange(0.0, 3.0, 0.25):
        truth = _centres(float(dy))
        img = _face(truth, lid)
        w = _detect(img, monkeypatch, refine=lambda gray, roi, xy, gain=1.0: xy)
        r = _detect(img, monkeypatch)
        work.append(w["r"][1] - truth["r"][1])
        refined.append(r["r"][1] - truth["r"][1])
    work_a, ref_a = np.asarray(work), np.asarray(refined)
    # measured: 0.39x the work image's scatter without a lid, 0.34x with it (0.44x / 0.75x with
    # only the strongest gradients at the work image's blur, before the fourth session)
    assert ref_a.std() < 0.5 * work_a.std()
    # px; IPD here ~70 px.  Without a lid the refined centre is within 0.05 px.  With the lid
    # over 20 % of the iris the refinement follows the lid's edge down (a documented limitation,
    # docs/tracking.md, pupils step 7): it rates every gradient above the threshold, the lid
    # line's too, with a darkness peak tighter than the work image's.  Measured: 1.38 px mean,
    # 1.47 max (0.02 IPD), scatter 0.07 against the work image's 0.20.  (The strongest 240
    # gradients at the work image's blur: 0.38 mean, 0.57 max, scatter 0.15; the present
    # settings won on the real clips: NME pupils 0.0374 -> 0.0346 over the robustness rows.)
    # The bound guards against the lid pulling further than that.
    assert np.abs(ref_a).max() < (0.05 if lid == 0 else 1.6)


def test_refinement_moves_only_the_vertical(monkeypatch: pytest.MonkeyPatch) -> None:
    img = _face(_centres(0.4), 0.1)
    w = _detect(img, monkeypatch, refine=lambda gray, roi, xy, gain=1.0: xy)
    r = _detect(img, monkeypatch)
    for s in ("r", "l"):
        assert r[s][0] == w[s][0]
        assert abs(r[s][1] - w[s][1]) < 2.0


def test_refinement_is_a_no_op_at_the_image_border_and_on_tiny_rois() -> None:
    img = _face(_centres())
    rois = select_rois(BOX, 440, 440)
    assert refine_pupil(img, rois["eye_r"], (2.0, 3.0)) == (2.0, 3.0)
    assert refine_pupil(img, rois["eye_r"], (438.5, 437.0)) == (438.5, 437.0)
    assert refine_pupil(img, (0, 0, 6, 6), (200.0, 200.0)) == (200.0, 200.0)


def test_refinement_on_a_flat_image_keeps_the_pupil() -> None:
    """No gradients (a uniform patch): nothing to rate, the detector's pupil stands."""
    img = np.full((200, 200), 128, np.uint8)
    assert refine_pupil(img, (50, 50, 80, 60), (100.0, 90.0)) == (100.0, 90.0)


@pytest.mark.parametrize("off", [-4.0, 3.0])
def test_refinement_repeats_when_its_best_row_is_at_the_grid_edge(off: float) -> None:
    """The work image's pupil can be further off than the refinement's grid reaches (+-1.5 work
    pixels): one refinement then stops at the grid's edge, and the detector repeats it from
    there (up to REFINE_STEPS times), which reaches the iris centre."""
    truth = _centres(0.3)
    img = _face(truth)
    roi = select_rois(BOX, 440, 440)["eye_r"]
    start = (truth["r"][0], truth["r"][1] + off * roi[2] / 48.0)  # off work pixels vertically
    once = refine_pupil(img, roi, start)
    repeated = PupilDetector()._refine(img, roi, SimpleNamespace(xy=np.array([start]), gain=1.0), 0)
    assert abs(once[1] - truth["r"][1]) > 1.5          # px: stopped near its grid's edge (2.7-4.3)
    assert abs(repeated[1] - truth["r"][1]) < 0.5      # px; measured 0.01-0.3
    assert repeated[0] == start[0]                     # only y is refined
