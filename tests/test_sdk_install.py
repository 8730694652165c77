"""The SDK installs alone: a fresh venv gets only websockets, msgpack, pydantic (no numpy, no OpenCV)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SDK = ROOT / "clients" / "python_sdk"
NO_INDEX = ("Could not find a version", "No matching distribution", "Failed to establish a new connection",
            "Temporary failure in name resolution", "Network is unreachable", "ProxyError")

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

CHECK = r"""
import importlib.metadata as md, importlib.util as u, json, pathlib, sys
import facerelay
from facerelay.protocol import codec
root = pathlib.Path(facerelay.__file__).parent
hello = codec.decode(pathlib.Path(sys.argv[1]).read_bytes(), max_size=codec.MAX_SERVER_MESSAGE)
print(json.dumps({
    "version": facerelay.__version__,
    "numpy": u.find_spec("numpy") is not None,
    "cv2": u.find_spec("cv2") is not None,
    "py_typed": (root / "py.typed").is_file(),
    "protocol": (root / "protocol" / "codec.py").is_file(),
    "hello": hello.type,
    "location": str(root),
    "requires": sorted(r.split(";")[0].split(">")[0].split("=")[0].split("<")[0].strip().lower()
                       for r in (md.requires("facerelay") or []) if "extra ==" not in r),
}))
"""


def test_fresh_venv_install(tmp_path: Path) -> None:
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    proc = subprocess.run([str(py), "-m", "pip", "install", "--no-cache-dir", str(SDK)],
                          capture_output=True, text=True, timeout=480)
    if proc.returncode != 0:
        out = proc.stdout + proc.stderr
        if any(s in out for s in NO_INDEX):
            pytest.skip(f"pip cannot reach a package index: {out.strip().splitlines()[-1][:200]}")
        pytest.fail(f"pip install failed:\n{out[-3000:]}")
    check = subprocess.run([str(py), "-c", CHECK, str(ROOT / "protocol" / "vectors" / "hello.msgpack")],
                           capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert check.returncode == 0, check.stderr
    info = json.loads(check.stdout)
    assert info["numpy"] is False and info["cv2"] is False
    assert info["py_typed"] and info["protocol"] and info["hello"] == "hello"
    assert info["location"].startswith(str(venv))
    assert info["requires"] == ["msgpack", "pydantic", "websockets"]
    freeze = subprocess.run([str(py), "-m", "pip", "list", "--format=json"], capture_output=True, text=True,
                            timeout=60)
    names = {p["name"].lower().replace("_", "-") for p in json.loads(freeze.stdout)}
    assert not names & {"numpy", "opencv-python", "opencv-contrib-python-headless", "opencv-python-headless"}
