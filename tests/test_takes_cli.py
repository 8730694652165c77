"""``python -m server takes list|info|export``: end to end, round trips, errors."""

from __future__ import annotations

import csv
import io
import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from protocol.names import CHANNEL_NAMES, POINT_NAMES
from server.__main__ import main
from server.takes import TakeReader
from server.takes.convert import csv_columns, f32str
from server.takes.demo import write_demo_take

ROOT = Path(__file__).resolve().parent.parent


def f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", v))[0]


@pytest.fixture(scope="module")
def takes_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("takes")
    write_demo_take(d / "alpha.frtake", 40, width=160, height=120, fps=30.0)
    raw = (d / "alpha.frtake").read_bytes()
    (d / "cut.frtake").write_bytes(raw[: len(raw) // 2 + 7])
    (d / "junk.frtake").write_bytes(b"definitely not a take")
    return d


def run_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(["takes", *args])
    out, err = capsys.readouterr()
    return code, out, err


def test_list(takes_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run_cli(["list", str(takes_dir)], capsys)
    assert code == 0, err
    lines = {line.split()[0]: line for line in out.splitlines()[1:]}
    assert set(lines) == {"alpha", "cut", "junk"}
    assert " 40 " in lines["alpha"] and "complete" in lines["alpha"] and "1.30" in lines["alpha"]
    assert "truncated" in lines["cut"]
    assert "corrupt" in lines["junk"] and "bad magic" in lines["junk"]
    code, out, _ = run_cli(["list", str(takes_dir), "--json"], capsys)
    rows = {r["name"]: r for r in map(json.loads, out.splitlines())}
    assert rows["alpha"]["frames"] == 40 and rows["alpha"]["status"] == "complete"
    assert 0 < rows["cut"]["frames"] < 40
    code, _, err = run_cli(["list", str(takes_dir / "nowhere")], capsys)
    assert code == 1 and "no such directory" in err


def test_info(takes_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(["info", str(takes_dir / "alpha.frtake"), "--json"], capsys)
    assert code == 0
    info = json.loads(out)
    assert info["frames"] == 40 and info["status"] == "complete" and info["size"] == [160, 120]
    assert info["points"] == list(POINT_NAMES) and info["channels"] == list(CHANNEL_NAMES)
    assert info["origin"] == "track" and info["frame_states"] == {"tracking": 40}
    code, out, _ = run_cli(["info", str(takes_dir / "cut.frtake")], capsys)
    assert code == 0 and "truncated at byte" in out


def test_export_csv_round_trip(takes_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out_file = tmp_path / "alpha.csv"
    code, out, err = run_cli(["export", str(takes_dir / "alpha.frtake"), "--format", "csv", "--out", str(out_file),
                              "--no-progress"], capsys)
    assert code == 0 and out == "" and err == ""
    rows = list(csv.reader(out_file.open(newline="")))
    assert rows[0] == csv_columns() and "pupil_l_x" in rows[0] and "mouth_open" in rows[0]
    assert len(rows) == 41
    with TakeReader(takes_dir / "alpha.frtake") as r:
        frames = list(r.frames())
    col = {name: i for i, name in enumerate(rows[0])}
    for row, f in zip(rows[1:], frames):
        assert int(row[col["frame"]]) == f.seq and int(row[col["seq"]]) == f.seq
        assert f32(float(row[col["t"]])) == f.t and row[col["state"]] == f.state
        for j, name in enumerate(POINT_NAMES):
            p = f.points[j]
            cell = (row[col[f"{name}_x"]], row[col[f"{name}_y"]])
            assert (cell == ("", "")) if p is None else (f32(float(cell[0])), f32(float(cell[1]))) == (p[0], p[1])
        for j, name in enumerate(CHANNEL_NAMES):
            v, cell = f.channels[j], row[col[name]]
            assert cell == "" if v is None else f32(float(cell)) == v
        assert [f32(float(row[col[k]])) for k in ("face_x", "face_y", "face_w", "face_h")] == list(f.face)


def test_export_jsonl_round_trip_to_stdout(takes_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run_cli(["export", str(takes_dir / "alpha.frtake"), "--format", "jsonl"], capsys)
    assert code == 0 and err == ""  # no progress bar: stderr is not a terminal
    lines = [json.loads(line) for line in out.splitlines()]
    with TakeReader(takes_dir / "alpha.frtake") as r:
        frames = list(r.frames())
    assert len(lines) == len(frames) == 40
    for i, (obj, f) in enumerate(zip(lines, frames)):
        assert set(obj) >= {"frame", "t", "face", "points", "channels"}  # the track command's shape
        assert obj["frame"] == i and f32(obj["t"]) == f.t and obj["state"] == f.state
        assert [f32(v) for v in obj["face"]] == list(f.face)
        assert list(obj["points"]) == list(POINT_NAMES) and list(obj["channels"]) == list(CHANNEL_NAMES)
        for j, name in enumerate(POINT_NAMES):
            p = f.points[j]
            got = obj["points"][name]
            assert got is None if p is None else [f32(got[0]), f32(got[1])] == [p[0], p[1]]
        for j, name in enumerate(CHANNEL_NAMES):
            v = obj["channels"][name]
            assert (v is None) if f.channels[j] is None else f32(v) == f.channels[j]


def test_export_progress_bar_when_asked(takes_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(["export", str(takes_dir / "alpha.frtake"), "--format", "csv",
                            "--out", str(tmp_path / "x.csv"), "--progress"], capsys)
    assert code == 0 and "100.0%" in err and "40 frames" in err


def test_export_truncated_warns_and_exports_whole_frames(takes_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run_cli(["export", str(takes_dir / "cut.frtake"), "--format", "jsonl"], capsys)
    assert code == 0 and "truncated" in err
    n = len(out.splitlines())
    assert 0 < n < 40 and f"its {n} whole frames" in err


def test_export_of_a_take_still_being_recorded_warns(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A take without its clean-stop record (being recorded, or its recorder died) exported silently:
    a half-finished export looked complete."""
    from server.takes.demo import actor_results
    from server.takes.writer import ResultTakeWriter

    w = ResultTakeWriter(tmp_path / "live.frtake", fps=30.0, source="synthetic", width=160, height=120)
    for result in actor_results(12, width=160, height=120, fps=30.0):
        w.add(result)
    w._writer(None).flush()                                   # on disk so far, not closed
    try:
        code, out, err = run_cli(["export", str(tmp_path / "live.frtake"), "--format", "jsonl"], capsys)
        assert code == 0 and len(out.splitlines()) == 12
        assert "is incomplete (still being recorded, or the recording was not stopped cleanly)" in err
        assert "the 12 frames it holds so far" in err
    finally:
        w.close()
    code, _, err = run_cli(["export", str(tmp_path / "live.frtake"), "--format", "jsonl"], capsys)
    assert code == 0 and err == ""                             # closed: complete, no warning


def test_errors_are_messages_not_tracebacks(takes_dir: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run_cli(["info", str(tmp_path / "missing.frtake")], capsys)
    assert code == 1 and err.startswith("error: ") and "no such take" in err and "Traceback" not in err
    code, _, err = run_cli(["export", str(takes_dir / "junk.frtake"), "--format", "csv"], capsys)
    assert code == 1 and "not a FaceRelay take" in err
    # a take corrupt partway: non-zero exit, and --out leaves no half-written file behind
    raw = bytearray((takes_dir / "alpha.frtake").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    bad = tmp_path / "bad.frtake"
    bad.write_bytes(raw)
    out_file = tmp_path / "bad.csv"
    code, _, err = run_cli(["export", str(bad), "--format", "csv", "--out", str(out_file)], capsys)
    assert code == 1 and "corrupt record" in err
    assert not out_file.exists() and not (tmp_path / "bad.csv.part").exists()


def test_subprocess_end_to_end(takes_dir: Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-m", "server", "takes", "export", str(takes_dir / "alpha.frtake"),
                        "--format", "csv"], capture_output=True, text=True, cwd=ROOT, env=env, timeout=60)
    assert p.returncode == 0, p.stderr
    rows = list(csv.reader(io.StringIO(p.stdout)))
    assert len(rows) == 41 and rows[0][:4] == ["frame", "seq", "t", "t_cap"]
    p = subprocess.run([sys.executable, "-m", "server", "takes", "info", str(takes_dir / "junk.frtake")],
                       capture_output=True, text=True, cwd=ROOT, env=env, timeout=60)
    assert p.returncode == 1 and "bad magic" in p.stderr and "Traceback" not in p.stderr


def test_f32str_is_shortest_and_exact() -> None:
    for v in (0.0, 0.1, 123.456, 1 / 3, 1e-7, 65535.0, -2.5, 209.69432):
        s = f32str(v)
        assert f32(float(s)) == f32(v)
        assert len(s) <= len(repr(f32(v)))
    assert f32str(0.1) == "0.1" and f32str(123.456) == "123.456"


def test_export_to_a_folder_names_the_file_after_the_take(takes_dir: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    """QA: --out DIR failed with 'DIR.part: Is a directory'."""
    code, _, err = run_cli(["export", str(takes_dir / "alpha.frtake"), "--format", "jsonl", "--out", str(tmp_path),
                            "--no-progress"], capsys)
    assert code == 0 and err == ""
    assert len((tmp_path / "alpha.jsonl").read_text().splitlines()) == 40
    assert not list(tmp_path.glob("*.part"))


def test_export_to_a_new_folder_and_to_a_missing_one(takes_dir: Path, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """QA: '--out newdir/' wrote a FILE named newdir; a missing parent named the internal .part file."""
    new = tmp_path / "newdir"
    code, _, err = run_cli(["export", str(takes_dir / "alpha.frtake"), "--format", "csv", "--out", f"{new}/",
                            "--no-progress"], capsys)
    assert code == 0 and err == "" and new.is_dir() and (new / "alpha.csv").is_file()
    code, _, err = run_cli(["export", str(takes_dir / "alpha.frtake"), "--format", "csv", "--out",
                            str(tmp_path / "nope" / "x.csv"), "--no-progress"], capsys)
    assert code == 1 and "the folder" in err and "does not exist" in err and ".part" not in err


def test_help_shows_defaults_only_where_they_say_something(capsys: pytest.CaptureFixture[str]) -> None:
    from server.__main__ import main

    for cmd in (["track", "--help"], ["takes", "export", "--help"]):
        with pytest.raises(SystemExit):
            main(cmd)
        text = capsys.readouterr().out
        assert "(default: None)" not in text and "(default: False)" not in text and "(default: True)" not in text
