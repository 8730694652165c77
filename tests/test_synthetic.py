"""Tests of the synthetic actor: determinism, Haar detectability, ground truth where drawn, markers."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from protocol.names import POINT_NAMES
from server.sources.synthetic import (
    EYE_HALF_W,
    IPD,
    MARKER_PRESETS_BGR,
    MARKER_PRESETS_HSV,
    ActorTruth,
    SyntheticActor,
)

CASCADE = cv2.CascadeClassifier(cv2.data.haarcascades + "haarcascade_frontalface_alt.xml")


def _faces(img: np.ndarray) -> np.ndarray:
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    h = img.shape[0]
    faces = CASCADE.detectMultiScale(gray, scaleFactor=1.1, minNeighbors=3, minSize=(h // 5, h // 5))
    return np.asarray(faces).reshape(-1, 4)


def _iou(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    ax0, ay0, aw, ah = a
    bx0, by0, bw, bh = b
    ix = max(0.0, min(ax0 + aw, bx0 + bw) - max(ax0, bx0))
    iy = max(0.0, min(ay0 + ah, by0 + bh) - max(ay0, by0))
    inter = ix * iy
    return inter / (aw * ah + bw * bh - inter)


def _px(img: np.ndarray, pt: tuple[float, float]) -> np.ndarray:
    return img[int(round(pt[1])), int(round(pt[0]))].astype(np.float64)


def _lip_i(bgr: np.ndarray) -> float:
    """The paper's lip transform I = (2G - 2R - 0.5B) / 4 (lower = more lip-like)."""
    b, g, r = bgr
    return (2 * g - 2 * r - 0.5 * b) / 4.0


def _toward(p: tuple[float, float], q: tuple[float, float], d: float) -> tuple[float, float]:
    v = np.subtract(q, p)
    v = v / np.linalg.norm(v)
    return (p[0] + d * v[0], p[1] + d * v[1])


@pytest.fixture(scope="module")
def actor() -> SyntheticActor:
    return SyntheticActor()


@pytest.fixture(scope="module")
def script_truths(actor: SyntheticActor) -> list[ActorTruth]:
    return [actor.render(i)[1] for i in range(0, actor.n_frames, 2)]


def test_determinism() -> None:
    a, b = SyntheticActor(seed=3, markers="green"), SyntheticActor(seed=3, markers="green")
    for i in (0, 77, 301):
        ia, ta = a.render(i)
        ib, tb = b.render(i)
        assert ia.dtype == np.uint8 and ia.shape == (480, 640, 3)
        assert np.array_equal(ia, ib)
        assert ta == tb
    other = SyntheticActor(seed=4, markers="green").render(77)[0]
    assert not np.array_equal(a.render(77)[0], other)
    # rendering frames out of order does not change them
    assert np.array_equal(a.render(0)[0], SyntheticActor(seed=3, markers="green").render(0)[0])


def test_truth_has_every_protocol_point(actor: SyntheticActor) -> None:
    _, truth = actor.render(10)
    assert set(truth.points) == set(POINT_NAMES)
    for key in ("mouth_open", "mouth_wide", "brow_l_raise", "brow_r_raise", "gaze_x_l", "gaze_x_r",
                "blink_l", "blink_r", "head_roll", "head_x", "head_y", "head_scale"):
        assert key in truth.params
    assert truth.t == pytest.approx(10 / actor.fps)
    assert truth.markers == {}


def test_haar_detects_one_face_every_frame_640(actor: SyntheticActor) -> None:
    ious = []
    for i in range(actor.n_frames):
        img, truth = actor.render(i)
        faces = _faces(img)
        assert len(faces) == 1, f"frame {i}: {len(faces)} faces, params {truth.params}"
        ious.append(_iou(tuple(faces[0]), truth.face_box))
    assert min(ious) > 0.5, f"worst IoU {min(ious):.2f} at frame {int(np.argmin(ious))}"


@pytest.mark.parametrize("size,step", [((320, 240), 5), ((1280, 720), 16)])
def test_haar_detects_one_face_other_sizes(size: tuple[int, int], step: int) -> None:
    a = SyntheticActor(*size, seed=1, markers={"brows": "blue", "mouth": "green"})
    for i in range(0, a.n_frames, step):
        img, truth = a.render(i)
        assert img.shape == (size[1], size[0], 3)
        faces = _faces(img)
        assert len(faces) == 1, f"{size} frame {i}: {len(faces)} faces"
        assert _iou(tuple(faces[0]), truth.face_box) > 0.5


def test_points_lie_on_what_they_name(actor: SyntheticActor, script_truths: list[ActorTruth]) -> None:
    checked = 0
    for truth in script_truths[::4]:
        p = truth.params
        img, _ = actor.render(truth.frame)
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float64)
        pts = truth.points
        cheek = _toward(pts["mouth_l"], pts["eye_l_outer"], 0.45 * math.dist(pts["mouth_l"], pts["eye_l_outer"]))
        skin = _px(img, cheek)
        assert _lip_i(skin) / skin.sum() > -0.11                  # skin is not lip-coloured
        for tag in ("l", "r"):
            if p[f"blink_{tag}"] < 0.2:
                assert gray[int(round(pts[f"pupil_{tag}"][1])), int(round(pts[f"pupil_{tag}"][0]))] < 60
            brow = _px(img, pts[f"brow_{tag}_mid"]).mean()
            assert brow < 0.55 * _px(img, cheek).mean()
        for name, toward in (("mouth_top", "mouth_bottom"), ("mouth_bottom", "mouth_top"),
                             ("mouth_l", "mouth_r"), ("mouth_r", "mouth_l")):
            inside = _toward(pts[name], pts[toward], 2.5)
            lip = _px(img, inside)
            assert _lip_i(lip) / lip.sum() < -0.15, (truth.frame, name, lip)
            outside = _toward(pts[name], pts[toward], -3.0)
            out_px = _px(img, outside)
            assert _lip_i(out_px) / out_px.sum() > _lip_i(lip) / lip.sum() + 0.05, (truth.frame, name, out_px)
        checked += 1
    assert checked >= 10


def test_eye_corners_bound_the_opening() -> None:
    a = SyntheticActor(noise=0.0, lighting=False, script="neutral")
    img, truth = a.render_params({"gaze_x_l": 0.5, "gaze_x_r": 0.5}, 0)
    pts = truth.points
    for tag in ("l", "r"):
        inner, outer = pts[f"eye_{tag}_inner"], pts[f"eye_{tag}_outer"]
        mid_sclera = _toward(inner, outer, 0.2 * math.dist(inner, outer)) if tag == "l" else \
            _toward(outer, inner, 0.2 * math.dist(inner, outer))
        # gaze towards the actor's left leaves sclera on the eye's image-left part
        assert _px(img, mid_sclera).min() > 180
        beyond = _toward(inner, outer, -3.0)
        assert _px(img, beyond).mean() < 180


def test_actor_left_convention_and_roll_sign() -> None:
    a = SyntheticActor(script="neutral")
    _, t = a.render_params({}, 0)
    p = t.points
    assert p["pupil_l"][0] > p["pupil_r"][0]
    assert p["eye_l_inner"][0] > p["eye_r_inner"][0] and p["eye_l_outer"][0] > p["eye_l_inner"][0]
    assert p["brow_l_mid"][0] > p["brow_r_mid"][0] and p["mouth_l"][0] > p["mouth_r"][0]
    assert p["pupil_l"][1] == pytest.approx(p["pupil_r"][1])
    _, t = a.render_params({"head_roll": 10.0}, 0)
    pl, pr = t.points["pupil_l"], t.points["pupil_r"]
    assert pl[1] > pr[1]
    assert math.degrees(math.atan2(pl[1] - pr[1], pl[0] - pr[0])) == pytest.approx(10.0)
    # gaze +1 moves both pupils towards the actor's left (image right)
    _, g = a.render_params({"gaze_x_l": 0.5, "gaze_x_r": 0.5}, 0)
    assert g.points["pupil_l"][0] > p["pupil_l"][0] and g.points["pupil_r"][0] > p["pupil_r"][0]


def test_truth_matches_channel_definitions() -> None:
    """Parameters mean what protocol.names.CHANNELS says, measured on the truth points."""
    a = SyntheticActor(script="neutral")
    _, n = a.render_params({}, 0)
    ipd = math.dist(n.points["pupil_l"], n.points["pupil_r"])
    assert ipd == pytest.approx(IPD * a.unit)
    _, t = a.render_params({"mouth_open": 1.0}, 0)
    gap0 = n.points["mouth_bottom"][1] - n.points["mouth_top"][1]
    assert t.points["mouth_bottom"][1] - t.points["mouth_top"][1] - gap0 == pytest.approx(0.5 * ipd)
    _, t = a.render_params({"mouth_wide": 1.0}, 0)
    w0 = n.points["mouth_l"][0] - n.points["mouth_r"][0]
    assert t.points["mouth_l"][0] - t.points["mouth_r"][0] == pytest.approx(1.3 * w0)
    _, t = a.render_params({"brow_l_raise": 1.0, "brow_r_raise": -1.0}, 0)
    assert n.points["brow_l_mid"][1] - t.points["brow_l_mid"][1] == pytest.approx(0.15 * ipd)
    assert t.points["brow_r_mid"][1] - n.points["brow_r_mid"][1] == pytest.approx(0.15 * ipd)
    _, t = a.render_params({"gaze_x_l": 1.0}, 0)
    assert t.points["pupil_l"][0] - n.points["pupil_l"][0] == pytest.approx(EYE_HALF_W * a.unit)
    eye_half = 0.5 * (t.points["eye_l_outer"][0] - t.points["eye_l_inner"][0])
    assert t.points["pupil_l"][0] == pytest.approx(t.points["eye_l_outer"][0])  # +1 = at the corner
    assert eye_half == pytest.approx(EYE_HALF_W * a.unit)


def test_rendering_follows_parameters() -> None:
    """The pixels change where the parameters say: open mouth is dark inside, raised brow moves."""
    a = SyntheticActor(noise=0.0, lighting=False, script="neutral")
    img, t = a.render_params({"mouth_open": 0.8}, 0)
    mid = np.mean([t.points["mouth_inner_top"], t.points["mouth_inner_bottom"]], axis=0)
    assert _px(img, tuple(mid)).mean() < 80
    neutral, n = a.render_params({}, 0)
    raised, r = a.render_params({"brow_l_raise": 1.0}, 0)
    assert _px(raised, r.points["brow_l_mid"]).mean() < 70
    assert _px(raised, n.points["brow_l_mid"]).mean() > _px(neutral, n.points["brow_l_mid"]).mean() + 40
    closed, c = a.render_params({"blink_l": 1.0}, 0)
    assert _px(closed, c.points["pupil_l"]).mean() > 60          # lid skin, not the pupil
    assert _px(closed, c.points["pupil_r"]).mean() < 60          # the other eye stays open


@pytest.mark.parametrize("colours", ["magenta", "yellow", {"brows": "blue", "mouth": "green"}])
def test_markers_drawn_at_truth_in_preset_colour(colours: str | dict[str, str]) -> None:
    a = SyntheticActor(seed=2, markers=colours)
    names = {"brows": colours, "mouth": colours} if isinstance(colours, str) else colours
    for i in (0, 40, 170, 430):
        img, truth = a.render(i)
        assert len(truth.markers) == 10
        hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
        for name, (x, y) in truth.markers.items():
            preset = names["brows" if name.startswith("brow") else "mouth"]
            h0, s0, _ = MARKER_PRESETS_HSV[preset]
            px = hsv[int(round(y)), int(round(x))].astype(int)
            dh = min(abs(px[0] - h0), 180 - abs(px[0] - h0))
            assert dh <= 8 and px[1] > 0.6 * s0, (i, name, px.tolist(), (h0, s0))
            assert truth.marker_colors["brows" if name.startswith("brow") else "mouth"] == MARKER_PRESETS_BGR[preset]


def _colour_mask(img: np.ndarray, preset: str) -> np.ndarray:
    h0 = MARKER_PRESETS_HSV[preset][0]
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    dh = np.abs(hsv[..., 0].astype(int) - h0)
    dh = np.minimum(dh, 180 - dh)
    return ((dh <= 10) & (hsv[..., 1] > 120) & (hsv[..., 2] > 60)).astype(np.uint8)


def test_marker_blobs_match_truth_and_layout() -> None:
    for layout, count in (("3+3+4", 10), ("2+2+2", 6)):
        a = SyntheticActor(seed=5, markers="green", marker_layout=layout)
        img, truth = a.render(100)
        assert len(truth.markers) == count
        n, _, _, cents = cv2.connectedComponentsWithStats(_colour_mask(img, "green"))
        blobs = cents[1:]
        assert len(blobs) == count
        for pos in truth.markers.values():
            assert np.min(np.linalg.norm(blobs - np.array(pos), axis=1)) < 1.0


def test_hidden_markers_absent_in_range() -> None:
    a = SyntheticActor(seed=0, markers="magenta", hidden_markers={"brow_l_mid": (10, 20), "mouth_top": (15, 15)})
    for i, hidden in ((9, set()), (10, {"brow_l_mid"}), (15, {"brow_l_mid", "mouth_top"}), (20, {"brow_l_mid"}),
                      (21, set())):
        img, truth = a.render(i)
        assert set(truth.points) - set(truth.markers) - hidden == set(POINT_NAMES) - set(a.marker_names)
        mask = _colour_mask(img, "magenta")
        for name in a.marker_names:
            x, y = truth.points[name]
            on = mask[int(round(y)), int(round(x))]
            assert on == (name not in hidden), (i, name)


def test_distractor_is_marker_coloured_outside_the_face() -> None:
    a = SyntheticActor(seed=0, markers="yellow", distractor=True)
    img, truth = a.render(60)
    assert truth.distractor is not None
    x, y, w, h = truth.distractor
    mask = _colour_mask(img, "yellow")
    assert mask[int(y + h / 2), int(x + w / 2)] == 1
    n, _, _, _ = cv2.connectedComponentsWithStats(mask)
    assert n - 1 == len(truth.markers) + 1
    fx, fy, fw, fh = truth.face_box
    assert x + w < fx + 0.05 * fw or x > fx + 0.95 * fw       # beside the face, not on it
    assert SyntheticActor(markers="yellow").render(60)[1].distractor is None


def test_script_covers_every_expression(script_truths: list[ActorTruth]) -> None:
    def col(k: str) -> np.ndarray:
        return np.array([t.params[k] for t in script_truths])

    bl, br = col("brow_l_raise"), col("brow_r_raise")
    assert np.any((bl > 0.8) & (br > 0.8))
    assert np.any((bl > 0.8) & (br < 0.1)) and np.any((br > 0.8) & (bl < 0.1))
    assert np.any((bl < -0.6) & (br < -0.6))
    assert col("mouth_open").max() > 0.7
    assert col("mouth_wide").max() > 0.85 and col("mouth_wide").min() < -0.85
    for g in ("gaze_x_l", "gaze_x_r"):
        assert col(g).max() > 0.5 and col(g).min() < -0.5
    assert col("blink_l").max() > 0.95 and col("blink_r").max() > 0.95
    assert np.any((col("blink_l") > 0.9) & (col("blink_r") < 0.1))
    assert col("head_roll").max() > 12 and col("head_roll").min() < -12
    assert np.ptp(col("head_x")) > 60 and np.ptp(col("head_y")) > 20
    assert np.ptp(col("head_scale")) > 0.2
    assert np.ptp(col("light_gain")) > 0.3 and np.ptp(col("light_grad_x")) > 0.6


def test_neutral_script_only_noise() -> None:
    a = SyntheticActor(script="neutral", noise=2.0)
    i0, t0 = a.render(0)
    i1, t1 = a.render(31)
    assert t0.params == t1.params and t0.points == t1.points
    diff = np.abs(i0.astype(int) - i1.astype(int))
    assert 0.5 < diff.mean() < 4.0 and diff.max() < 30
    quiet = SyntheticActor(script="neutral", noise=0.0)
    assert np.array_equal(quiet.render(0)[0], quiet.render(31)[0])


def test_length_fps_and_iteration() -> None:
    a30, a60 = SyntheticActor(fps=30), SyntheticActor(fps=60)
    assert 10 * 30 <= a30.n_frames <= 20 * 30
    assert a60.n_frames == 2 * a30.n_frames
    # the same instant renders the same face at both frame rates
    assert a60.render(100)[1].points == a30.render(50)[1].points
    small = SyntheticActor(64, 48, fps=2.0, script="neutral")
    frames = list(small)
    assert len(frames) == small.n_frames and frames[0][0].shape == (48, 64, 3)


def test_bad_arguments_raise_clear_errors() -> None:
    with pytest.raises(ValueError, match="colour"):
        SyntheticActor(markers="purple")
    with pytest.raises(ValueError, match="script"):
        SyntheticActor(script="nope")
    with pytest.raises(ValueError, match="layout"):
        SyntheticActor(marker_layout="1+1")
    with pytest.raises(ValueError, match="hidden marker"):
        SyntheticActor(markers="blue", hidden_markers={"pupil_l": (0, 3)})
    with pytest.raises(ValueError, match="size"):
        SyntheticActor(0, 480)
    with pytest.raises(ValueError, match="unknown actor parameters"):
        SyntheticActor().render_params({"smile": 1.0})
    with pytest.raises(ValueError, match="finite"):
        SyntheticActor().render_params({"mouth_open": float("nan")})
