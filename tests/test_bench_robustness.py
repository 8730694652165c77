"""bench/robustness: the frame transforms and the reference transforms agree, names and
roll conventions follow the scorer, and the pooled score equals score.py's own OVERALL."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))

from robustness.scoring import load_scorer, pool, pred_frame  # noqa: E402
from robustness.transforms import (  # noqa: E402
    EXTRA_TRANSFORMS,
    TILT_TRANSFORMS,
    TRANSFORMS,
    Transform,
    apply_matrix,
    mirror_name,
    parse_names,
    roll_degrees,
    transform_points,
    transform_reference,
)

W, H = 160, 120
GEOMETRIC = [n for n, t in TRANSFORMS.items() if t.matrix is not None]
PHOTOMETRIC = [n for n, t in TRANSFORMS.items() if t.matrix is None and t.matrix_at is None and n != "baseline"]
MOVING = [n for n, t in TRANSFORMS.items() if t.matrix_at is not None]


def dot_image(x: float, y: float, w: int = W, h: int = H) -> np.ndarray:
    """Grey frame with a bright Gaussian dot centred on (x, y) in pixel-centre coordinates."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    g = np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 2.0 ** 2))
    img = (40 + 200 * g).astype(np.uint8)
    return np.dstack([img, img, img])


def centroid(img: np.ndarray) -> tuple[float, float]:
    g = img[..., 1].astype(np.float64) - 40.0
    g[g < 20] = 0
    m = cv2.moments(g)
    return m["m10"] / m["m00"], m["m01"] / m["m00"]


def test_transform_set_covers_the_brief() -> None:
    for name in ("baseline", "mirror", "down0.6", "up1.5", "rot+8", "rot-8", "gamma0.6", "gamma1.6",
                 "contrast0.5", "noise6", "jpeg30", "blur1.5", "warm", "cool"):
        assert name in TRANSFORMS


@pytest.mark.parametrize("name", GEOMETRIC)
@pytest.mark.parametrize("pt", [(40.0, 30.0), (117.3, 85.6), (80.0, 60.0)])
def test_dot_stays_under_its_moved_point(name: str, pt: tuple[float, float]) -> None:
    t = TRANSFORMS[name]
    out = t.apply(dot_image(*pt), 0)
    assert (out.shape[1], out.shape[0]) == t.out_size(W, H)
    expect = apply_matrix(t.matrix(W, H), np.array([pt]))[0]
    got = centroid(out)
    assert abs(got[0] - expect[0]) < 0.15 and abs(got[1] - expect[1]) < 0.15, (got, expect)


@pytest.mark.parametrize("name", GEOMETRIC)
def test_reference_points_follow_the_image(name: str) -> None:
    """transform_points (the reference path, with its pixel offset) lands on the image's dot."""
    t = TRANSFORMS[name]
    for offset in (0.0, 0.5):
        pt = (63.2, 47.9)  # centre convention
        ref_pt = {"mouth_top": [pt[0] + offset, pt[1] + offset]}
        moved, dropped = transform_points(ref_pt, t.matrix(W, H), t.swap_sides, t.out_size(W, H), offset)
        assert dropped == 0
        got = centroid(t.apply(dot_image(*pt), 0))
        x, y = moved["mouth_top"]
        assert abs(x - offset - got[0]) < 0.15 and abs(y - offset - got[1]) < 0.15


@pytest.mark.parametrize("name", PHOTOMETRIC)
def test_photometric_keeps_size_dtype_and_dot(name: str) -> None:
    t = TRANSFORMS[name]
    src = dot_image(70.0, 50.0)
    out = t.apply(src, 3)
    assert out.shape == src.shape and out.dtype == np.uint8
    assert not np.array_equal(out, src) or name in ("fps/2", "mono")  # (the dot image is grey already)
    # the dot is still the brightest blob at the same place
    g = cv2.GaussianBlur(out[..., 1], (0, 0), 2.0)
    y, x = np.unravel_index(int(np.argmax(g)), g.shape)
    assert abs(x - 70) <= 1 and abs(y - 50) <= 1


def test_photometric_directions() -> None:
    flat = np.full((8, 8, 3), 100, np.uint8)
    assert TRANSFORMS["gamma0.6"].apply(flat, 0).mean() > 100
    assert TRANSFORMS["gamma1.6"].apply(flat, 0).mean() < 100
    ramp = np.tile(np.arange(0, 256, 4, dtype=np.uint8), (4, 1))
    ramp = np.dstack([ramp] * 3)
    assert TRANSFORMS["contrast0.5"].apply(ramp, 0).std() < 0.6 * ramp.std()
    warm = TRANSFORMS["warm"].apply(flat, 0)[0, 0]
    cool = TRANSFORMS["cool"].apply(flat, 0)[0, 0]
    assert warm[2] > warm[0] and cool[0] > cool[2]  # BGR: warm = red over blue
    noisy = TRANSFORMS["noise6"].apply(flat, 0).astype(float)
    assert 5.0 < noisy.std() < 7.0
    # deterministic per frame index, different between frames
    assert np.array_equal(TRANSFORMS["noise6"].apply(flat, 5), TRANSFORMS["noise6"].apply(flat, 5))
    assert not np.array_equal(TRANSFORMS["noise6"].apply(flat, 5), TRANSFORMS["noise6"].apply(flat, 6))


def test_mirror_names() -> None:
    pairs = {"pupil_l": "pupil_r", "brow_l_inner": "brow_r_inner", "brow_r_outer": "brow_l_outer",
             "brow_l_mid": "brow_r_mid", "mouth_l": "mouth_r", "eye_l_inner": "eye_r_inner",
             "eye_r_outer": "eye_l_outer", "mouth_top": "mouth_top", "mouth_inner_bottom": "mouth_inner_bottom"}
    for a, b in pairs.items():
        assert mirror_name(a) == b and mirror_name(b) == a


def face_points(roll_deg: float = 5.0) -> dict[str, list[float]]:
    """An unmirrored face: actor's left on the image right, tilted by roll_deg."""
    base = {"pupil_l": (95, 50), "pupil_r": (65, 50), "brow_l_inner": (88, 40), "brow_l_mid": (97, 38),
            "brow_l_outer": (106, 41), "brow_r_inner": (72, 40), "brow_r_mid": (63, 38),
            "brow_r_outer": (54, 41), "mouth_l": (92, 90), "mouth_r": (68, 90), "mouth_top": (80, 85),
            "mouth_bottom": (80, 97), "mouth_inner_top": (80, 89), "mouth_inner_bottom": (80, 93),
            "eye_l_inner": (88, 51), "eye_l_outer": (103, 50), "eye_r_inner": (72, 51), "eye_r_outer": (57, 50)}
    a = np.radians(roll_deg)
    c = np.array([80.0, 60.0])
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return {k: list(rot @ (np.array(v, float) - c) + c) for k, v in base.items()}


def test_mirror_keeps_sides_anatomical_and_flips_roll() -> None:
    pts = face_points(5.0)
    t = TRANSFORMS["mirror"]
    moved, _ = transform_points(pts, t.matrix(W, H), True, (W, H), 0.0)
    # still an unmirrored-looking face: the actor's left pupil on the image right
    assert moved["pupil_l"][0] > moved["pupil_r"][0]
    assert moved["eye_l_outer"][0] > moved["eye_l_inner"][0] > moved["eye_r_inner"][0] > moved["eye_r_outer"][0]
    assert moved["brow_l_outer"][0] > moved["brow_l_inner"][0]
    assert moved["mouth_l"][0] > moved["mouth_r"][0]
    r0 = roll_degrees(np.array(pts["pupil_l"]), np.array(pts["pupil_r"]))
    r1 = roll_degrees(np.array(moved["pupil_l"]), np.array(moved["pupil_r"]))
    assert r0 == pytest.approx(5.0, abs=1e-6) and r1 == pytest.approx(-5.0, abs=0.05)  # 0.01 px rounding


def test_rotation_adds_roll_and_scale_keeps_it() -> None:
    pts = face_points(0.0)
    for name, droll in (("rot+8", -8.0), ("rot-8", 8.0), ("up1.5", 0.0), ("down0.6", 0.0)):
        t = TRANSFORMS[name]
        moved, _ = transform_points(pts, t.matrix(W, H), False, t.out_size(W, H), 0.0)
        # counter-clockwise on screen (y down) raises the image-right pupil: roll goes negative
        r = roll_degrees(np.array(moved["pupil_l"]), np.array(moved["pupil_r"]))
        assert r == pytest.approx(droll, abs=0.05), name


def test_points_leaving_the_image_are_dropped_and_counted() -> None:
    t = Transform("shift", "test", lambda f, i: f, lambda w, h: np.array([[1.0, 0, 70.0], [0, 1.0, 0]]))
    pts = face_points(0.0)
    moved, dropped = transform_points(pts, t.matrix(W, H), False, (W, H), 0.0)
    assert dropped == sum(v[0] + 70 > W - 0.5 for v in pts.values()) > 0
    assert "pupil_r" in moved and "pupil_l" not in moved  # 95 + 70 leaves a 160 px frame, 65 + 70 does not
    ref = {"clip": "x", "width": W, "height": H, "fps": 25.0,
           "frames": [{"i": i, "t": i / 25, "face": [50, 30, 60, 80], "points": pts, "signals": {}}
                      for i in range(4)]}
    out, stats = transform_reference(ref, t)
    assert stats.frames_dropped_pupil_out == 4 and out["frames"] == []


def test_transform_reference_keeps_format_and_temporal_subsets() -> None:
    pts = face_points(3.0)
    ref = {"clip": "x", "width": W, "height": H, "fps": 25.0,
           "frames": [{"i": i, "t": i / 25, "face": [50, 30, 60, 80], "points": pts, "signals": {}}
                      for i in range(12)] + [{"i": 12, "t": 0.48, "face": None, "points": {}, "signals": {}}]}
    out, stats = transform_reference(ref, TRANSFORMS["up1.5"], max_frames=11)
    assert (out["width"], out["height"]) == (240, 180) and stats.frames_kept == 11
    assert out["frames"][0]["face"] == pytest.approx([75.25, 45.25, 90.0, 120.0], abs=0.06)
    half, s2 = transform_reference(ref, TRANSFORMS["fps/2"])
    assert [f["i"] for f in half["frames"]] == [0, 2, 4, 6, 8, 10, 12] and s2.frames_skipped_temporal == 6
    assert half["frames"][-1]["face"] is None
    assert ref["frames"][0]["points"] is pts  # the input is not modified


def test_mono_is_a_grey_image_of_the_frame() -> None:
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (12, 16, 3), dtype=np.uint8)
    out = TRANSFORMS["mono"].apply(frame, 0)
    assert out.shape == frame.shape and out.dtype == np.uint8
    assert (out[..., 0] == out[..., 1]).all() and (out[..., 1] == out[..., 2]).all()
    np.testing.assert_array_equal(out[..., 0], cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))


def test_sidelight_falls_off_to_the_right() -> None:
    flat = np.full((4, 11, 3), 200, np.uint8)
    out = TRANSFORMS["sidelight"].apply(flat, 0)
    assert out.dtype == np.uint8 and out.shape == flat.shape
    assert (out[:, 0] == 200).all() and (out[:, -1] == 100).all()
    assert (np.diff(out[0, :, 1].astype(int)) <= 0).all()


def test_autoexposure_swings_the_gain_over_time() -> None:
    flat = np.full((3, 5, 3), 200, np.uint8)
    t = TRANSFORMS["autoexposure"]
    levels = [int(t.apply(flat, i)[0, 0, 0]) for i in range(101)]
    assert levels[0] == levels[50] == levels[100] == 200  # full gain at the period's ends
    assert levels[25] == levels[75] == 140                # x 0.7 half way
    assert all(a >= b for a, b in zip(levels[:26], levels[1:26]))  # falls, then rises
    assert all(a <= b for a, b in zip(levels[25:50], levels[26:51]))


def test_parse_names() -> None:
    tilt = list(TILT_TRANSFORMS)
    assert parse_names("all", TRANSFORMS) == [n for n in TRANSFORMS if n not in tilt and n not in EXTRA_TRANSFORMS]
    assert len(parse_names("all", TRANSFORMS)) == 20 and parse_names(None, TRANSFORMS) == parse_names("all", TRANSFORMS)
    assert parse_names("tilt", TRANSFORMS) == ["baseline", *tilt]
    assert parse_names("all,tilt", TRANSFORMS) == [n for n in TRANSFORMS if n not in EXTRA_TRANSFORMS]
    assert parse_names("mono", TRANSFORMS) == ["baseline", "mono"]  # by name only
    assert parse_names("rot+30,mirror", TRANSFORMS) == ["baseline", "rot+30", "mirror"]
    assert parse_names("mirror,jpeg30", TRANSFORMS) == ["baseline", "mirror", "jpeg30"]
    with pytest.raises(ValueError, match="unknown transform"):
        parse_names("mirror,nope", TRANSFORMS)


def test_pool_matches_score_py(shared_data: Path, shared_eval: Path, tmp_path: Path) -> None:
    """Perturbed reference points as predictions: our pooled summary == score.py's OVERALL,
    and the transformed reference of a mirror is scored as the scorer expects (self = 0)."""
    score, common = load_scorer(shared_eval)
    rng = np.random.default_rng(0)
    per = {}
    for ref_path in sorted((shared_data / "reference").glob("*.json"))[:2]:
        ref, _ = transform_reference(common.load_reference(str(ref_path)), TRANSFORMS["mirror"],
                                     common.signals)
        (tmp_path / "ref").mkdir(exist_ok=True)
        (tmp_path / "ref" / ref_path.name).write_text(json.dumps(ref))
        rows = []
        for f in ref["frames"]:
            pts = {k: list(np.asarray(v) + rng.normal(0, 2.0, 2)) for k, v in f["points"].items()}
            rows.append({"frame": f["i"], "t": f["t"], "face": f["face"], "points": pts})
        common.write_pred_jsonl(str(tmp_path / f"{ref_path.stem}.jsonl"), rows)
        pred = {r["frame"]: pred_frame(r, common.POINT_NAMES) for r in rows}
        per[ref_path.stem] = score.score_clip(ref, pred)
        self_score = score.summarise(score.score_clip(ref, {f["i"]: pred_frame(
            {"face": f["face"], "points": f["points"]}, common.POINT_NAMES) for f in ref["frames"]}))
        assert self_score["nme"]["pupils"] == 0.0 and self_score["det"] == 1.0
    ours = pool(score, common, per)
    out = tmp_path / "score.json"
    subprocess.run([sys.executable, str(shared_eval / "score.py"), "--pred", str(tmp_path),
                    "--ref", str(tmp_path / "ref"), "--json", str(out)], check=True, capture_output=True)
    theirs = json.loads(out.read_text())["overall"]
    assert ours["det"] == theirs["det"] and ours["fp_frames"] == theirs["fp_frames"]
    for g in common.GROUPS:
        assert ours["nme"][g] == pytest.approx(theirs["nme"][g], abs=1e-12)
    for k in score.CORR:
        assert (ours["r"][k] is None and theirs["r"][k] is None) or ours["r"][k] == pytest.approx(theirs["r"][k])


def test_floor_shifts_are_exact_translations() -> None:
    from robustness.transforms import FLOOR_TRANSFORMS

    assert len(FLOOR_TRANSFORMS) >= 2
    img = dot_image(80.0, 60.0)
    for name in FLOOR_TRANSFORMS:
        t = TRANSFORMS[name]
        dx, dy = (int(round(v)) for v in t.matrix(W, H)[:, 2])
        out = t.apply(img, 0)
        # inside, pixel for pixel the same image moved by whole pixels: no resampling blur
        assert np.array_equal(out[10 + dy:100 + dy, 10 + dx:140 + dx], img[10:100, 10:140])


def test_with_ref_pupils_and_noise_floor() -> None:
    sys.path.insert(0, str(ROOT / "bench"))
    import bench_robustness as br

    ref = {"frames": [{"i": 0, "face": [0, 0, 1, 1], "points": {"pupil_l": [9, 9], "pupil_r": [1, 1]}},
                      {"i": 1, "face": None, "points": {}}]}
    pred = {0: {"face": None, "points": {"pupil_l": [8, 8], "mouth_l": [3, 3]}},
            1: {"face": None, "points": {"pupil_l": [5, 5]}}, 2: {"face": None, "points": {}}}
    out = br.with_ref_pupils(ref, pred)
    assert out[0]["points"] == {"pupil_l": [9, 9], "pupil_r": [1, 1], "mouth_l": [3, 3]}
    assert out[1] == pred[1] and out[2] == pred[2]  # no reference face / no prediction: unchanged
    assert pred[0]["points"]["pupil_l"] == [8, 8]  # input untouched
    rows = {n: {"det": 1.0, "fp_frames": 0, "nme": {"pupils": v, "brows": None, "mouth": 0.05},
                "r": {"mouth_open": v, "mouth_wide": None, "brow": None, "gaze": None, "roll": None}}
            for n, v in (("baseline", 0.1), ("shift1x0", 0.2), ("shift0x1", 0.3), ("mirror", 0.9))}
    floor = br.noise_floor(rows)
    assert floor["nme_pup"] == pytest.approx(0.1) and floor["r_open"] == pytest.approx(0.1)
    assert floor["det"] == 0.0 and "nme_brow" not in floor


def test_outlier_fractions() -> None:
    from robustness.scoring import OUTLIER_IPD, outlier_fractions

    out = outlier_fractions({"pupils": [0.01, OUTLIER_IPD + 0.01, 0.5, 0.1], "brows": []})
    assert out == {"pupils": 0.5, "brows": None}


def test_config_option_is_validated(shared_data: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--config takes TrackerConfig fields; a bad one is a clear error before any tracking."""
    import bench_robustness  # bench/ is on sys.path (above)

    rc = bench_robustness.main(["--shared", str(shared_data.parent), "--transforms", "baseline",
                                "--config", '{"face": {"haar_every": 0}}'])
    assert rc == 2
    assert "--config" in capsys.readouterr().err


def test_the_moving_rows_exist_and_are_by_name_only() -> None:
    assert set(MOVING) == {"lean", "sway", "sway+3", "sway+7", "sway+11"}
    assert not set(MOVING) & set(parse_names("all", TRANSFORMS)) and not set(MOVING) & set(parse_names("tilt", TRANSFORMS))
    assert "lean" in parse_names("lean", TRANSFORMS)
    assert parse_names("sways", TRANSFORMS) == ["baseline", "sway", "sway+3", "sway+7", "sway+11"]


@pytest.mark.parametrize("phase", [3, 7, 11])
def test_a_phase_shifted_sway_is_the_sway_later_in_its_cycle(phase: int) -> None:
    """sway+P's frame i moves exactly as sway's frame i + P: the same motion, another draw."""
    for i in (0, 5, 33):
        assert np.allclose(TRANSFORMS[f"sway+{phase}"].matrix_for(W, H, i), TRANSFORMS["sway"].matrix_for(W, H, i + phase))
    assert not np.allclose(TRANSFORMS[f"sway+{phase}"].matrix_for(W, H, 0), TRANSFORMS["sway"].matrix_for(W, H, 0))


@pytest.mark.parametrize("name", MOVING)
@pytest.mark.parametrize("i", [0, 7, 30, 90])
def test_a_moving_row_moves_image_and_reference_alike(name: str, i: int) -> None:
    """Per frame: the dot lands where the frame's matrix sends it, and the reference's point there."""
    t = TRANSFORMS[name]
    pt = (50.0, 60.0)
    expect = apply_matrix(t.matrix_for(W, H, i), np.array([pt]))[0]
    got = centroid(t.apply(dot_image(*pt), i))
    assert abs(got[0] - expect[0]) < 0.15 and abs(got[1] - expect[1]) < 0.15, (got, expect)
    ref = {"width": W, "height": H, "frames": [{"i": i, "t": 0.0, "face": [30.0, 40.0, 40.0, 40.0], "points": {
        "pupil_l": [pt[0] + 5, pt[1]], "pupil_r": [pt[0] - 5, pt[1]], "mouth_top": [pt[0], pt[1]]}}]}
    out, _ = transform_reference(ref, t, offset=0.0)
    x, y = out["frames"][0]["points"]["mouth_top"]
    assert abs(x - expect[0]) < 0.006 and abs(y - expect[1]) < 0.006  # (rounded to 0.01 px)


def test_lean_ends_past_the_edge() -> None:
    """After the ramp, a point at 0.8 of the width has left the image (dropped from the reference)."""
    t = TRANSFORMS["lean"]
    m = t.matrix_for(W, H, 10_000)
    assert apply_matrix(m, np.array([[0.8 * W, 10.0]]))[0][0] > W
    assert t.matrix_for(W, H, 0)[0, 2] == 0.0


def test_moved_box_moves_the_stabilised_box_and_is_undone() -> None:
    """bench_robustness.moved_box: within it every face tracker's box comes out moved; after it
    the method is the original again (the bench's workers run many tasks)."""
    import bench_robustness as br
    from server.tracking.face import FaceTracker

    from server.sources.synthetic import SyntheticActor

    original = FaceTracker.update
    frame = cv2.cvtColor(SyntheticActor(640, 480, 30.0, seed=0).render(0)[0], cv2.COLOR_BGR2GRAY)
    plain = FaceTracker().update(frame, 0.0)
    assert plain is not None
    with br.moved_box((3.0, -2.0)):
        moved = FaceTracker().update(frame, 0.0)
    assert FaceTracker.update is original
    assert moved is not None
    assert moved.box == pytest.approx((plain.box[0] + 3.0, plain.box[1] - 2.0, plain.box[2], plain.box[3]))
    assert moved.raw == plain.raw  # this frame's Haar box, as detected
    with br.moved_box((0.0, 0.0)):
        assert FaceTracker.update is original  # nothing to move: not patched


def test_box_offsets_option_is_parsed() -> None:
    import bench_box_offsets as bo

    assert bo.parse_offsets("0,0 1,0 -1,-2.5") == [(0.0, 0.0), (1.0, 0.0), (-1.0, -2.5)]
    for bad in ("", "1", "1,2,3", "a,b"):
        with pytest.raises(ValueError):
            bo.parse_offsets(bad)


@pytest.mark.data
def test_box_offsets_bench_runs(shared_data: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import bench_box_offsets as bo

    rc = bo.main(["--shared", str(shared_data.parent), "--clips", "lp_d0", "--offsets", "0,0 2,0"])
    out = capsys.readouterr().out
    assert rc == 0
    rows = [line.split() for line in out.splitlines() if line.startswith(("0,0", "2,0", "mean", "range"))]
    assert [r[0] for r in rows] == ["0,0", "2,0", "mean", "range"]
    assert all(len(r) == 12 for r in rows)  # the label and the 11 metrics
    assert float(rows[0][1]) == 1.0  # lp_d0's face found on every frame at either position
