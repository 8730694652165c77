"""bench/make_unseen.py's parts that need neither MediaPipe nor the network: the photo extraction
from the packages' archives (as fetched into its cache), the reference format and landmark
mapping, and its command line's errors."""

from __future__ import annotations

import importlib.util
import io
import json
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import numpy as np
import pytest
from _scoring import load_scorer

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "bench" / "make_unseen.py"


def _module():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("make_unseen", SCRIPT)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _tar(path: Path, members: dict[str, bytes]) -> None:
    with tarfile.open(path, "w:gz") as t:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            t.addfile(info, io.BytesIO(data))


def _fake_cache(tmp_path: Path, mu, drop: str | None = None) -> Path:  # type: ignore[no-untyped-def]
    """The cache as the fetch leaves it: every package's archive, each member's bytes its own name."""
    packages = tmp_path / "cache" / "packages"
    packages.mkdir(parents=True)
    for _spec, _how, pattern, members in mu.PACKAGES:
        content = {m: m.encode() for m in members if m != drop}
        name = pattern.replace("*", "py3-none-any")
        if name.endswith(".whl"):
            with zipfile.ZipFile(packages / name, "w") as z:
                for m, data in content.items():
                    z.writestr(m, data)
        else:
            _tar(packages / name, content)
    return tmp_path / "cache"


def test_photos_are_extracted_from_the_cached_archives_without_fetching(tmp_path: Path) -> None:
    mu = _module()
    photos = mu.fetch_photos(_fake_cache(tmp_path, mu))
    expected = {Path(m).name: m.encode() for _s, _h, _p, members in mu.PACKAGES for m in members}
    assert len(expected) == 9  # six group photos, two insightface images, the astronaut
    assert {p.name: p.read_bytes() for p in photos.iterdir()} == expected


def test_a_member_missing_from_an_archive_is_a_clear_error(tmp_path: Path) -> None:
    mu = _module()
    drop = "skimage/data/astronaut.png"
    with pytest.raises(SystemExit, match="astronaut.png is not in .*scikit_image"):
        mu.fetch_photos(_fake_cache(tmp_path, mu, drop=drop))


def test_a_damaged_archive_is_a_clear_error(tmp_path: Path) -> None:
    mu = _module()
    cache = _fake_cache(tmp_path, mu)
    tgz = next((cache / "packages").glob("insightface-*"))
    tgz.write_bytes(b"not a tarball")
    with pytest.raises(SystemExit, match="damaged.*delete it") as err:
        mu.fetch_photos(cache)
    assert "\n" not in str(err.value)


def test_reference_frames_have_the_shared_format_and_mapping() -> None:
    mu = _module()
    rng = np.random.default_rng(1)
    lm = rng.uniform(100.0, 400.0, (478, 2))
    fr = mu.reference_frame(25, lm)
    assert fr["i"] == 25 and fr["t"] == 1.0
    x0, y0 = lm[:468].min(axis=0)
    assert fr["face"][:2] == [round(float(x0), 1), round(float(y0), 1)]
    assert set(fr["points"]) == set(mu.LANDMARKS)
    assert fr["points"]["pupil_l"] == [round(float(v), 2) for v in lm[473]]
    brow = (lm[105] + lm[52]) / 2
    assert fr["points"]["brow_r_mid"] == [round(float(v), 2) for v in brow]
    assert mu.reference_frame(3, None) == {"i": 3, "t": 0.12, "face": None, "points": {}}
    json.dumps(fr)  # plain JSON types


def test_the_mapping_names_every_eval_point(shared_eval: Path) -> None:
    load_scorer(shared_eval)  # puts ../shared/eval on the path
    import common  # type: ignore[import-not-found]

    assert set(_module().LANDMARKS) == set(common.POINT_NAMES)


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize(("args", "word"), [
    ([], "--out"),
    (["--out", "X", "--frames", "3"], "--frames"),
    (["--out", "X", "--min-face", "0"], "--min-face"),
    (["--out", "X", "--photos", "/nonexistent/photos"], "--photos"),
    (["--verify", "/nonexistent/clip.mp4"], "--ref"),
])
def test_bad_arguments_are_one_line_errors(args: list[str], word: str) -> None:
    res = _run(*args)
    assert res.returncode == 2, (res.stdout, res.stderr)
    assert "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and word in lines[0], res.stderr


def test_without_mediapipe_it_says_how_to_get_it(tmp_path: Path) -> None:
    if importlib.util.find_spec("mediapipe") is not None:
        pytest.skip("MediaPipe is installed in this Python")
    res = _run("--out", str(tmp_path / "out"))
    assert res.returncode == 1
    assert res.stderr.strip().splitlines() == [
        'make_unseen: needs MediaPipe in this Python: pip install "mediapipe==0.10.14" (own venv)']
    assert not (tmp_path / "out").exists()


def test_painted_markers_sit_on_the_reference_points(tmp_path: Path) -> None:
    """--paint-markers: blue stickers at every reference point (sub-pixel), found there by the
    blue preset; a frame without a reference face is copied unpainted."""
    import cv2

    from server.tracking.markers import load_profile
    from server.tracking.markers.blobs import find_blobs

    mu = _module()
    (tmp_path / "clips" / "x").mkdir(parents=True)
    (tmp_path / "reference").mkdir()
    skin = np.full((512, 512, 3), (150, 170, 210), np.uint8)
    for i in range(2):
        cv2.imwrite(str(tmp_path / "clips" / "x" / f"{i:04d}.jpg"), skin)
    rng = np.random.default_rng(2)
    pts = {n: [float(x), float(y)] for n, (x, y) in zip(
        mu.MARKER_POINTS, rng.uniform(0, 1, (10, 2)) * 0.5 + np.array(
            [[a, b] for a in (0.0, 0.5) for b in (0.0, 0.25, 0.5, 0.75, 1.0)]) * 300 + 100)}
    pts.update(pupil_l=[300.0, 200.0], pupil_r=[210.0, 200.0])
    frames = [{"i": 0, "t": 0.0, "face": [150.0, 120.0, 220.0, 260.0], "points": pts},
              {"i": 1, "t": 0.04, "face": None, "points": {}}]
    (tmp_path / "reference" / "x.json").write_text(json.dumps({"clip": "x", "frames": frames}))
    assert mu.paint_markers(tmp_path) == 1
    painted = cv2.imread(str(tmp_path / "clips_markers" / "x_markers" / "0000.jpg"))
    blobs, _ = find_blobs(painted, (0, 0), 220.0, load_profile("blue"))
    assert len(blobs) == len(mu.MARKER_POINTS)
    for n in mu.MARKER_POINTS:
        d = min(float(np.hypot(b.x - pts[n][0], b.y - pts[n][1])) for b in blobs)
        assert d < 0.5, (n, d)
    plain = cv2.imread(str(tmp_path / "clips_markers" / "x_markers" / "0001.jpg"))
    assert not find_blobs(plain, (0, 0), 220.0, load_profile("blue"))[0]


def test_paint_markers_needs_a_built_set(tmp_path: Path) -> None:
    res = _run("--out", str(tmp_path), "--paint-markers")
    assert res.returncode == 2 and "reference/" in res.stderr and "Traceback" not in res.stderr
