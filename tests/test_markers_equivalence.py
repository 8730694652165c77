"""The speed-ups of the marker stage change nothing: new code == the straightforward reference.

``find_blobs`` cleans up and traces only the padded bounding box of the colour pixels, and the
namer computes its hypothesis distances in a cheaper form.  Both must give exactly what the plain
whole-ROI / 2-norm formulations give (references below: the code before the speed-ups), on
randomised scenes that include blobs touching the ROI edge, speckle, the opening branch (big
faces) and two-colour profiles, and on a synthetic actor's marker motion.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from server.sources.synthetic import SyntheticActor
from server.tracking.markers import MarkerColor, MarkerProfile, MarkerTracker, load_profile
from server.tracking.markers.blobs import BlobStats, _blob_from_contour, _split_pairs, color_mask, find_blobs
from server.tracking.markers.naming import MarkerNamer, _greedy_match, _role_allows
from server.tracking.result import PointObs

_K3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))


@pytest.fixture(autouse=True)
def _no_cover_rule(monkeypatch):
    """The random scenes are often mostly marker colour; the rule that such a colour is the face's own
    (``blobs.MAX_COVER``, tested in test_tracking_track_inputs.py) came after these speed-ups and is
    not what they compare: it is off here."""
    import server.tracking.markers.blobs as blobs_module

    monkeypatch.setattr(blobs_module, "MAX_COVER", 1.0)


def _ref_find_blobs(roi, offset, face_width, profile):
    """Whole-ROI reference: HSV, threshold, open/close and contours on the full ROI."""
    stats = BlobStats()
    hsv = cv2.cvtColor(roi, cv2.COLOR_BGR2HSV)
    d_min, d_max = profile.min_size * face_width, profile.max_size * face_width
    combined, blobs = None, []
    for color in profile.colors:
        mask = color_mask(hsv, color)
        if d_min >= 4.0:
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _K3)
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _K3)
        combined = mask if combined is None else cv2.bitwise_or(combined, mask)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        stats.contours += len(contours)
        found = [b for b in (_blob_from_contour(cnt, d_min, d_max, profile, stats) for cnt in contours) if b is not None]
        for x, y, d in _split_pairs(found, stats):
            blobs.append((x + offset[0], y + offset[1], d, color.role, color.name))
    return blobs, combined, stats


def _scene(rng: np.random.Generator, h: int, w: int, colors_bgr: list[tuple[int, int, int]]) -> np.ndarray:
    img = np.empty((h, w, 3), np.uint8)
    img[:] = (rng.integers(60, 140), rng.integers(90, 170), rng.integers(150, 220))   # skin-ish
    img = cv2.add(img, rng.integers(0, 25, (h, w, 3), dtype=np.uint8))
    for _ in range(int(rng.integers(0, 14))):
        c = colors_bgr[int(rng.integers(len(colors_bgr)))]
        # centres anywhere, also on / beyond the edges
        centre = (int(rng.integers(-5, w + 5)), int(rng.integers(-5, h + 5)))
        axes = (int(rng.integers(1, 12)), int(rng.integers(1, 12)))
        cv2.ellipse(img, centre, axes, float(rng.uniform(0, 180)), 0, 360, c, -1, cv2.LINE_AA)
    # isolated speckle pixels of marker colour
    n = int(rng.integers(0, 30))
    ys, xs = rng.integers(0, h, n), rng.integers(0, w, n)
    img[ys, xs] = colors_bgr[0]
    return img


def _profiles() -> list[MarkerProfile]:
    two = MarkerProfile(name="two", colors=[
        MarkerColor(name="blue", lo=(96, 130, 50), hi=(124, 255, 255), role="brows"),
        MarkerColor(name="red", lo=(170, 120, 60), hi=(8, 255, 255), role="mouth")])
    return [load_profile("blue"), two]


@pytest.mark.parametrize("face_width", [120.0, 300.0, 520.0])   # 520: d_min >= 4, the opening runs
def test_find_blobs_identical_to_whole_roi_reference(face_width: float) -> None:
    rng = np.random.default_rng(int(face_width))
    compared = 0
    for profile in _profiles():
        for _ in range(40):
            h, w = int(rng.integers(12, 160)), int(rng.integers(12, 160))
            frame = _scene(rng, h + 20, w + 20, [(200, 60, 20), (30, 20, 210), (190, 80, 40)])
            y0, x0 = int(rng.integers(0, 20)), int(rng.integers(0, 20))
            roi = frame[y0:y0 + h, x0:x0 + w]          # a view, as the tracker passes it
            stats = BlobStats()
            # cv2.fitEllipse jitters the points of a degenerate contour with OpenCV's global RNG:
            # the same seed before both runs makes them see the same jitter
            cv2.setRNGSeed(1234)
            blobs, mask = find_blobs(roi, (x0, y0), face_width, profile, stats)
            cv2.setRNGSeed(1234)
            ref_blobs, ref_mask, ref_stats = _ref_find_blobs(roi, (x0, y0), face_width, profile)
            assert np.array_equal(mask, ref_mask)
            assert [(b.x, b.y, b.diameter, b.role, b.color) for b in blobs] == ref_blobs
            assert (stats.contours, stats.too_small, stats.too_large, stats.bad_shape, stats.split) == \
                (ref_stats.contours, ref_stats.too_small, ref_stats.too_large, ref_stats.bad_shape, ref_stats.split)
            compared += len(ref_blobs)
    assert compared > 50   # the scenes did contain accepted blobs


def test_find_blobs_empty_and_full_masks() -> None:
    profile = load_profile("blue")
    empty = np.full((40, 50, 3), (90, 120, 180), np.uint8)
    blobs, mask = find_blobs(empty, (0, 0), 200.0, profile)
    assert blobs == [] and mask.shape == (40, 50) and not mask.any()
    full = np.full((40, 50, 3), (200, 60, 20), np.uint8)   # all marker colour, touching every edge
    cv2.setRNGSeed(99)
    blobs, mask = find_blobs(full, (3, 4), 200.0, profile)
    cv2.setRNGSeed(99)
    ref_blobs, ref_mask, _ = _ref_find_blobs(full, (3, 4), 200.0, profile)
    assert np.array_equal(mask, ref_mask) and mask.all()
    assert [(b.x, b.y, b.diameter) for b in blobs] == [r[:3] for r in ref_blobs]


def _ref_nearest(namer: MarkerNamer, xy, roles, frame):
    """The namer's motion-hypothesis NN as first written (4-D 2-norms, dict priors)."""
    mem = namer.memory
    names = [n for n in mem.xy if mem.age.get(n, 99) <= namer.max_age]
    if not names or len(xy) == 0:
        return {}
    allowed = np.array([[_role_allows(r, n) for r in roles] for n in names])
    gate = namer.gate * frame.ipd
    p_img = np.array([mem.xy[n] for n in names])
    p_face = frame.to_image(np.array([mem.uv[n] for n in names]))
    fresh = np.array([mem.age[n] == 0 for n in names])
    shifts = (xy[None, :, :] - p_img[fresh][:, None, :]).reshape(-1, 2)
    shifts = shifts[np.linalg.norm(shifts, axis=1) < 1.0 * frame.ipd]
    hyps = np.concatenate([p_face[None], p_img[None], p_img[None] + shifts[:, None, :]], axis=0)
    dist = np.linalg.norm(hyps[:, :, None, :] - xy[None, None, :, :], axis=3)
    dist = np.where(allowed[None], dist, np.inf)
    best = dist.min(axis=2)
    inl = best < gate
    score = inl.sum(axis=1) - np.where(inl, best, 0.0).sum(axis=1) / (gate * (len(names) + 1))
    h = int(np.argmax(score))
    prior = {n: (float(hyps[h, i, 0]), float(hyps[h, i, 1])) for i, n in enumerate(names)}
    return _ref_greedy(xy, tuple(names), prior, gate, allowed)


def _ref_greedy(cands, names, prior, gate, allowed=None):
    named = [i for i, n in enumerate(names) if n in prior]
    if not named or len(cands) == 0:
        return {}
    p = np.array([prior[names[i]] for i in named])
    d = np.linalg.norm(cands[None, :, :] - p[:, None, :], axis=2)
    if allowed is not None:
        d = np.where(allowed[named], d, np.inf)
    out, used = {}, set()
    for flat in np.argsort(d, axis=None):
        i, j = divmod(int(flat), d.shape[1])
        if not d[i, j] <= gate:
            break
        name = names[named[i]]
        if name in out or j in used:
            continue
        out[name] = j
        used.add(j)
    return out


def test_greedy_match_identical_to_reference() -> None:
    rng = np.random.default_rng(5)
    names = tuple(f"p{i}" for i in range(8))
    for _ in range(300):
        cands = rng.uniform(0, 100, (int(rng.integers(0, 12)), 2))
        if rng.random() < 0.3 and len(cands) > 1:
            cands[1] = cands[0]                       # exact ties
        prior = {n: tuple(rng.uniform(0, 100, 2)) for n in names if rng.random() < 0.8}
        allowed = rng.random((len(names), len(cands))) < 0.8 if rng.random() < 0.5 else None
        gate = float(rng.uniform(5, 60))
        assert _greedy_match(cands, names, prior, gate, allowed) == _ref_greedy(cands, names, prior, gate, allowed)


@pytest.mark.parametrize("jitter", [0.0, 3.0])
def test_tracker_naming_identical_to_reference(jitter: float, monkeypatch: pytest.MonkeyPatch) -> None:
    """A whole synthetic sequence (with pupils, so the prior runs too) named by the new and the
    reference hypothesis search gives the same markers, frame by frame."""
    actor = SyntheticActor(markers="blue", seed=7)
    rng = np.random.default_rng(11)
    frames = []
    for i in range(0, min(len(actor), 120)):
        frame, truth = actor.render(i)
        box = tuple(v + float(rng.normal(0, jitter)) for v in truth.face_box)   # a wobbly face box
        pupils = {k: PointObs(*truth.points[k]) for k in ("pupil_l", "pupil_r")} if i % 3 else None
        frames.append((frame, box, pupils))

    def run() -> list:
        cv2.setRNGSeed(4321)   # fitEllipse's jitter of degenerate contours (see above)
        tracker = MarkerTracker(load_profile("blue"))
        out = []
        for frame, box, pupils in frames:
            det = tracker.detect(frame, box, None, pupils)
            out.append(([(m.id, m.x, m.y, m.name) for m in det.markers], det.state,
                        sorted((k, p.x, p.y) for k, p in det.pupils.items())))
        return out

    new = run()
    monkeypatch.setattr(MarkerNamer, "_nearest", _ref_nearest)
    ref = run()
    assert new == ref
    assert sum(st == "ok" for _, st, _ in new) > 0.8 * len(new)
    assert not math.isnan(sum(x for ms, _, _ in new for _, x, _, _ in ms))
