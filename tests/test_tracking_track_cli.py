"""``python -m server track`` end to end: scorer-format JSON Lines, clear errors for bad inputs."""

from __future__ import annotations

import json
from pathlib import Path

import cv2

from protocol.names import POINT_NAMES
from server.__main__ import main
from server.sources.synthetic import SyntheticActor


def _video(path: Path, n: int = 12, markers: str | None = None) -> Path:
    actor = SyntheticActor(320, 240, 25.0, seed=2, markers=markers)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (320, 240))
    assert writer.isOpened()
    for i in range(n):
        writer.write(actor.render(i)[0])
    writer.release()
    return path


def test_track_writes_scorer_jsonl(tmp_path: Path, capsys) -> None:
    video = _video(tmp_path / "clip.mp4")
    out = tmp_path / "out"
    assert main(["track", str(video), "--out", str(out), "--quiet", "--annotate"]) == 0
    rows = [json.loads(line) for line in (out / "clip.jsonl").read_text().splitlines()]
    assert [r["frame"] for r in rows] == list(range(12))
    assert rows[1]["t"] == 0.04
    assert sum(r["face"] is not None for r in rows) >= 11
    r = rows[-1]
    assert set(r) == {"frame", "t", "face", "points", "channels", "held", "held_points"}
    assert r["held"] is False and r["held_points"] == []
    assert set(r["points"]) == set(POINT_NAMES)
    assert len(r["face"]) == 4 and len(r["points"]["pupil_l"]) == 2
    assert r["points"]["pupil_l"][0] > r["points"]["pupil_r"][0]
    assert (out / "clip.annotated.mp4").stat().st_size > 0
    err = capsys.readouterr().err
    assert "12 frames" in err and "ms/frame" in err


def test_single_input_to_jsonl_file(tmp_path: Path) -> None:
    video = _video(tmp_path / "a.mp4", 3)
    dest = tmp_path / "x.jsonl"
    assert main(["track", str(video), "--out", str(dest), "--quiet"]) == 0
    assert len(dest.read_text().splitlines()) == 3


def test_bad_inputs_clear_error_others_processed(tmp_path: Path, capsys) -> None:
    good = _video(tmp_path / "good.mp4", 3)
    corrupt = tmp_path / "corrupt.mp4"
    corrupt.write_bytes(b"this is not a video" * 100)
    empty_dir = tmp_path / "empty"
    empty_dir.mkdir()
    out = tmp_path / "out"
    rc = main(["track", str(tmp_path / "missing.mp4"), str(corrupt), str(empty_dir), str(good),
               "--out", str(out), "--quiet"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "missing.mp4: no such file" in err
    assert "corrupt.mp4" in err and "empty" in err and "3 of 4 inputs failed" in err
    assert len((out / "good.jsonl").read_text().splitlines()) == 3


def test_image_folder_input(tmp_path: Path) -> None:
    actor = SyntheticActor(320, 240, 25.0, seed=3)
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"{i:04d}.png"), actor.render(i)[0])
    assert main(["track", str(folder), "--out", str(tmp_path / "o"), "--quiet"]) == 0
    rows = (tmp_path / "o" / "frames.jsonl").read_text().splitlines()
    assert len(rows) == 3


def test_haar_every_option(tmp_path: Path, capsys) -> None:
    import argparse

    import pytest

    from server.cli import track

    video = _video(tmp_path / "clip.mp4", n=16)
    out = tmp_path / "out"
    assert main(["track", str(video), "--out", str(out), "--quiet", "--haar-every", "4"]) == 0
    rows = [json.loads(line) for line in (out / "clip.jsonl").read_text().splitlines()]
    assert sum(r["face"] is not None for r in rows) >= 15
    parser = argparse.ArgumentParser()
    track.add_arguments(parser)
    args = parser.parse_args([str(video), "--out", str(out), "--haar-every", "3"])
    assert track.make_tracker(args).face.haar_every == 3
    args = parser.parse_args([str(video), "--out", str(out)])
    assert track.make_tracker(args).face.haar_every == 1
    with pytest.raises(SystemExit):
        parser.parse_args([str(video), "--out", str(out), "--haar-every", "0"])
    assert "must be 1..16" in capsys.readouterr().err


# ---- QA (fifteenth session): the command's contract around its outputs and options ------------

def _marker_video(path: Path, n: int = 8, colour: str = "blue") -> Path:
    return _video(path, n, markers=colour)


def _rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_markers_option_implies_marker_mode(tmp_path: Path, capsys) -> None:
    """Before: --markers without --mode markers silently tracked marker-less."""
    video = _marker_video(tmp_path / "m.mp4")
    assert main(["track", str(video), "--out", str(tmp_path / "m.jsonl"), "--quiet", "--markers", "blue"]) == 0
    rows = _rows(tmp_path / "m.jsonl")
    assert all(r["points"]["brow_l_mid"] is not None for r in rows if r["face"] is not None)
    err = capsys.readouterr().err
    assert "brow markers in" in err and "mouth markers in" in err and "warning" not in err


def test_contradicting_marker_options_are_errors(tmp_path: Path, capsys) -> None:
    video = _video(tmp_path / "a.mp4", 2)
    out = str(tmp_path / "o.jsonl")
    assert main(["track", str(video), "--out", out, "--markers", "blue", "--sample", "5,5"]) == 2
    assert "--sample and --markers" in capsys.readouterr().err
    assert main(["track", str(video), "--out", out, "--mode", "markerless", "--sample", "5,5"]) == 2
    assert "--mode markerless" in capsys.readouterr().err
    assert not Path(out).exists()


def test_marker_mode_that_finds_no_markers_warns(tmp_path: Path, capsys) -> None:
    """A wrong profile: the faces are found, the markers never; before, the run looked like a success."""
    video = _marker_video(tmp_path / "y.mp4", colour="yellow")
    assert main(["track", str(video), "--out", str(tmp_path / "y.jsonl"), "--quiet", "--markers", "blue"]) == 0
    err = capsys.readouterr().err
    assert "brow markers in 0 " in err and "warning: y.mp4: no markers were found in any frame" in err


def test_unwritable_out_is_a_one_line_error(tmp_path: Path, capsys) -> None:
    video = _video(tmp_path / "a.mp4", 2)
    (tmp_path / "taken").write_text("a file where a folder is wanted")
    assert main(["track", str(video), "--out", str(tmp_path / "taken"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "error: cannot write" in err and "Traceback" not in err
    (tmp_path / "a2").mkdir()
    (tmp_path / "a2" / "a.jsonl").mkdir()
    assert main(["track", str(video), "--out", str(tmp_path / "a2"), "--quiet"]) == 1
    assert "it is a folder" in capsys.readouterr().err


def test_outputs_that_would_collide_are_refused(tmp_path: Path, capsys) -> None:
    (tmp_path / "x").mkdir()
    (tmp_path / "y").mkdir()
    a, b = _video(tmp_path / "x" / "clip.mp4", 2), _video(tmp_path / "y" / "clip.mp4", 2)
    assert main(["track", str(a), str(b), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "would both be written to" in capsys.readouterr().err
    assert main(["track", str(a), str(a), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert main(["track", str(a), str(tmp_path / "nothing.mp4"), "--out", str(tmp_path / "two.jsonl")]) == 2
    assert "names one .jsonl file, but there are 2 inputs" in capsys.readouterr().err
    assert not (tmp_path / "o").exists() and not (tmp_path / "two.jsonl").exists()


def test_an_interrupted_run_leaves_no_output_that_looks_complete(tmp_path: Path, monkeypatch, capsys) -> None:
    from server.cli import track

    video = _video(tmp_path / "a.mp4", 6)
    real = track.result_row

    def interrupt_at_frame_3(index: int, result: object) -> dict:
        if index == 3:
            raise KeyboardInterrupt
        return real(index, result)

    monkeypatch.setattr(track, "result_row", interrupt_at_frame_3)
    assert main(["track", str(video), "--out", str(tmp_path / "o"), "--quiet", "--causal", "--annotate",
                 "--take"]) == 130
    assert "interrupted" in capsys.readouterr().err
    assert list((tmp_path / "o").iterdir()) == []  # no .jsonl, no .part, no video, no take


def test_image_folder_with_an_unreadable_first_image(tmp_path: Path) -> None:
    """One annotated video frame per row (a black one for an unreadable image), and --fps sets t."""
    actor = SyntheticActor(320, 240, 25.0, seed=3)
    folder = tmp_path / "frames"
    folder.mkdir()
    (folder / "0000.png").write_bytes(b"not a png")
    for i in range(1, 4):
        cv2.imwrite(str(folder / f"{i:04d}.png"), actor.render(i)[0])
    out = tmp_path / "o"
    assert main(["track", str(folder), "--out", str(out), "--quiet", "--annotate", "--fps", "10"]) == 0
    rows = _rows(out / "frames.jsonl")
    assert [r["t"] for r in rows] == [0.0, 0.1, 0.2, 0.3] and rows[0]["face"] is None
    cap = cv2.VideoCapture(str(out / "frames.annotated.mp4"))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    assert len(frames) == len(rows) and frames[0].max() < 20 < frames[1].max()


def test_summary_counts_the_held_unmeasured_frames(tmp_path: Path, capsys) -> None:
    """A face that vanishes (a cut to a textured room): its last box is held for ``hold_s`` and
    nothing is measured on it; the summary says how many frames that was."""
    import numpy as np

    actor = SyntheticActor(320, 240, 25.0, seed=2)
    room = np.repeat(np.repeat(np.random.default_rng(1).integers(0, 255, (30, 40, 3), dtype=np.uint8), 8, 0), 8, 1)
    path = tmp_path / "cut.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (320, 240))
    for i in range(8):
        writer.write(actor.render(i)[0])
    for _ in range(12):
        writer.write(room)
    writer.release()
    out = tmp_path / "out"
    assert main(["track", str(path), "--out", str(out)]) == 0
    rows = [json.loads(line) for line in (out / "cut.jsonl").read_text().splitlines()]
    faces = [r["face"] is not None for r in rows]
    held = sum(faces[8:])
    assert all(faces[1:8]) and 0 < held < 12 and not faces[-1]
    assert f"({held} of them held, unmeasured: the face not seen)" in capsys.readouterr().err
    # the rows say which they are: a consumer can tell a held face from a measured one
    assert [r["held"] for r in rows] == [False] * 8 + [True] * held + [False] * (12 - held)
    assert all(set(r["held_points"]) == {n for n, p in r["points"].items() if p is not None}
               for r in rows[8:8 + held])
    assert all(r["held_points"] == [] for r in rows[1:8])
