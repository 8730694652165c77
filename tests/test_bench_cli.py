"""The bench/ scripts' command lines: a bad argument or missing data is a one-line error on stderr
and a non-zero exit (2 for a bad argument, 1 for missing data), never a traceback or a silent
success.  Every case stops before any benchmarking (argument checks, or an empty shared folder)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
BENCH = ROOT / "bench"


def _run(script: str, *args: str, shared: Path | None = None,
         pre: str | None = None) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    if shared is not None:
        env["FACERELAY_SHARED"] = str(shared)
    if pre is None:
        cmd = [sys.executable, str(BENCH / script), *args]
    else:  # run the script after ``pre`` (e.g. hiding a module), as ``python bench/<script>`` would
        cmd = [sys.executable, "-c", f"{pre}; import runpy, sys; sys.argv = {[script, *args]!r}; "
               f"sys.path.insert(0, {str(BENCH)!r}); runpy.run_path({str(BENCH / script)!r}, run_name='__main__')"]
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)


def _one_line_error(res: subprocess.CompletedProcess[str], code: int, *words: str) -> str:
    assert "Traceback" not in res.stderr, res.stderr
    assert res.returncode == code, (res.returncode, res.stdout, res.stderr)
    # (OpenCV's / FFmpeg's own log lines, "[ WARN:0@..." or "[mov,mp4 @ 0x...] ...", are not the bench's)
    lines = [ln for ln in res.stderr.strip().splitlines() if not ln.startswith("[")]
    assert len(lines) == 1, res.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


BAD_ARGS = [
    ("bench_markers.py", ["speed", "--frames", "0"], "--frames"),
    ("bench_markers.py", ["speed", "--repeat", "0"], "--repeat"),
    ("bench_markers.py", ["modes", "--rounds", "0"], "--rounds"),
    ("bench_markers.py", ["speed", "--profile", "nosuch"], "nosuch"),
    ("bench_markers.py", ["modes", "--profile", "nosuch"], "nosuch"),
    ("bench_blinks.py", ["nosuch"], "lp_d0"),           # lists the valid clips
    ("bench_blinks.py", ["--jobs", "0"], "--jobs"),
    ("bench_blinks.py", ["--transforms", ""], "--transforms"),
    ("bench_blinks.py", ["--json", "/nonexistent/dir/x.json", "lp_d0"], "--json"),
    ("bench_robustness.py", ["--mode", "markers", "--markers", "nosuch"], "nosuch"),
    ("bench_robustness.py", ["--clips", ""], "--clips"),
    ("bench_robustness.py", ["--jobs", "0"], "--jobs"),
    ("bench_robustness.py", ["--transforms", ""], "--transforms"),
    ("bench_idle.py", ["--seconds", "1"], "warm-up"),
    ("bench_idle.py", ["--seconds", "0.5", "--fps", "10"], "warm-up"),
    ("bench_idle.py", ["--size", "0x0"], "0x0"),
    ("bench_idle.py", ["--fps", "0"], "--fps"),
    ("bench_synthetic.py", ["--frames", "0"], "--frames"),
    ("bench_synthetic.py", ["--frames", "-2"], "--frames"),
    ("bench_synthetic.py", ["--haar-step", "0"], "--haar-step"),
    ("bench_filters.py", ["--frames", "0"], "--frames"),
    ("bench_peers.py", ["--haar-every", "0"], "--haar-every"),
    ("bench_peers.py", ["--haar-every", "-1"], "--haar-every"),
    ("bench_fanout.py", ["--procs", "0"], "--procs"),
    ("bench_fanout.py", ["--ws-port", "70000"], "--ws-port"),
    ("bench_soak.py", ["--max-clients", "0"], "--max-clients"),
    ("bench_soak.py", ["--udp-port", "-1"], "--udp-port"),
]


@pytest.mark.parametrize(("script", "args", "word"), BAD_ARGS, ids=[f"{s}:{' '.join(a)}" for s, a, _ in BAD_ARGS])
def test_bad_argument_is_a_one_line_error_exit_2(script: str, args: list[str], word: str) -> None:
    _one_line_error(_run(script, *args), 2, word)


@pytest.mark.parametrize(("script", "args"), [
    ("bench_markers.py", ["accuracy", "--out", "OUT"]),
    ("bench_markers.py", ["speed"]),
    ("bench_markers.py", ["modes"]),
    ("bench_tracking.py", []),
    ("bench_peers.py", ["--no-mediapipe"]),
    ("bench_blinks.py", []),
    ("make_lid_reference.py", ["--out", "OUT"]),
])
def test_empty_shared_folder_is_a_no_clips_error(tmp_path: Path, script: str, args: list[str]) -> None:
    out = tmp_path / "out"
    res = _run(script, *[str(out) if a == "OUT" else a for a in args], shared=tmp_path / "empty")
    _one_line_error(res, 1, "no clips found")
    assert not out.exists()


def test_robustness_empty_shared_folder_is_an_error(tmp_path: Path) -> None:
    _one_line_error(_run("bench_robustness.py", shared=tmp_path), 1, str(tmp_path))


def test_markers_modes_missing_clip(tmp_path: Path) -> None:
    _one_line_error(_run("bench_markers.py", "modes", str(tmp_path / "missing.mp4")), 1, "missing.mp4")


def test_markers_accuracy_unwritable_out(tmp_path: Path) -> None:
    (tmp_path / "data" / "clips_markers").mkdir(parents=True)
    (tmp_path / "data" / "reference").mkdir()
    (tmp_path / "data" / "clips_markers" / "x_markers.mp4").write_bytes(b"")
    (tmp_path / "data" / "reference" / "x.json").write_text("{}")
    blocker = tmp_path / "file"
    blocker.write_text("")
    _one_line_error(_run("bench_markers.py", "accuracy", "--out", str(blocker / "x"), shared=tmp_path), 2, "--out")


def test_make_lid_reference_refuses_a_missing_clip_and_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "lids.json"
    _one_line_error(_run("make_lid_reference.py", str(tmp_path / "nosuch.mp4"), "--out", str(out)), 1, "nosuch.mp4")
    assert not out.exists()
    bad = tmp_path / "notavideo.mp4"
    bad.write_text("hello")
    _one_line_error(_run("make_lid_reference.py", str(bad), "--out", str(out)), 1, "notavideo.mp4")
    assert not out.exists()


def test_bench_filters_needs_no_pytest() -> None:
    res = _run("bench_filters.py", "--frames", "0", pre="import sys; sys.modules['pytest'] = None")
    assert "ModuleNotFoundError" not in res.stderr and "ImportError" not in res.stderr, res.stderr
    _one_line_error(res, 2, "--frames")


def test_bench_blinks_help_prints_the_docstring_once() -> None:
    res = _run("bench_blinks.py", "--help")
    assert res.returncode == 0, res.stderr
    assert res.stdout.count("Blink-channel accuracy against MediaPipe") == 1
    assert res.stdout.count("knows no eyelids") == 1


@pytest.mark.parametrize("script", ["bench_fanout.py", "bench_soak.py"])
def test_server_benches_offer_ports_and_help(script: str) -> None:
    res = _run(script, "--help")
    assert res.returncode == 0, res.stderr
    assert "--ws-port PORT" in res.stdout and "--udp-port PORT" in res.stdout
    assert "any free port" in res.stdout


def test_shared_helper_follows_facerelay_shared(tmp_path: Path) -> None:
    code = "import sys; sys.path.insert(0, 'bench'); from _shared import shared_dir; print(shared_dir())"
    env = {**os.environ, "FACERELAY_SHARED": str(tmp_path)}
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=30)
    assert res.stdout.strip() == str(tmp_path.resolve())
    env.pop("FACERELAY_SHARED")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=30)
    assert res.stdout.strip() == str((ROOT.parent / "shared").resolve())
