"""The brows do not hang on one pixel of the face box (real clip, ../shared/data).

The brow detector's choices were hard: one coarse blob was the anchor, and any blob shorter
than MIN_SPAN lost whenever a longer one existed.  On lp_d3's frown and squint (frames
240-295) the brow breaks into pieces and forehead folds run long, so moving the face box by a
single pixel flipped which band was the brow for tens of frames: the clip's r brow went from
0.73 to 0.53-0.67 (live tracking).  With the anchor a mixture of the largest coarse blobs and a
short blob weighted by its length (``brows.SOFT_ANCHORS``, ``NARROW_POWER``) it stays at
0.74-0.78.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from _scoring import ScoredClip
from server.tracking.pipeline import Tracker

#: the box moved by these pixels (x, y); measured r brow 0.768 / 0.756 / 0.739 (0.552 / 0.525 /
#: 0.546 with the hard choices)
OFFSETS = [(1.0, 0.0), (-1.0, 0.0), (0.0, -1.0)]
R_BROW_MIN = 0.70


@pytest.mark.data
@pytest.mark.slow
@pytest.mark.parametrize("offset", OFFSETS)
def test_lp_d3_brows_survive_a_one_pixel_move_of_the_face_box(shared_data: Path, shared_eval: Path,
                                                             offset: tuple[float, float]) -> None:
    clip = ScoredClip(shared_data, shared_eval, "lp_d3")
    tracker = Tracker()
    update = tracker.face.update
    dx, dy = offset

    def moved(*args, **kwargs):  # type: ignore[no-untyped-def]
        obs = update(*args, **kwargs)
        if obs is None:
            return None
        x, y, w, h = obs.box
        return dataclasses.replace(obs, box=(x + dx, y + dy, w, h))

    tracker.face.update = moved  # type: ignore[method-assign]
    r = clip.r((i, tracker.process(f, i / clip.fps)) for i, f in enumerate(clip.frames))
    assert r["brow"] > R_BROW_MIN, r
