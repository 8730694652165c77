"""C4D plugin: every file parses as Python 3.9, imports only the standard library and itself, the core
never imports c4d, no top-level third-party package names, and the description files agree."""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

import pytest

from fake_c4d.paths import LIB_DIR, PLUGIN_DIR

PY_FILES = sorted(list(PLUGIN_DIR.rglob("*.py")) + list(PLUGIN_DIR.rglob("*.pyp")))
OWN = {"facerelay_c4d_core", "facerelay_c4d_adapter"}
C4D_MODULES = {"c4d", "maxon"}
STDLIB = set(sys.stdlib_module_names)


def _imports(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name.split(".")[0], 0
        elif isinstance(node, ast.ImportFrom):
            yield node.lineno, (node.module or "").split(".")[0], node.level


def test_plugin_has_python_files():
    names = {p.name for p in PY_FILES}
    assert {"facerelay_c4d.pyp", "receiver.py", "tag.py", "msgpack_lite.py", "smoke_test_c4dpy.py"} <= names


@pytest.mark.parametrize("path", PY_FILES, ids=[str(p.relative_to(PLUGIN_DIR)) for p in PY_FILES])
def test_parses_as_python_3_9(path: Path):
    src = path.read_text(encoding="utf-8")
    tree = ast.parse(src, filename=str(path), feature_version=(3, 9))
    # feature_version does not catch every newer construct: check the ones 3.9 lacks at run time
    for node in ast.walk(tree):
        assert not isinstance(node, getattr(ast, "Match", ())), "match statement in %s" % path
        if isinstance(node, ast.With) and len(node.items) > 1 and src.splitlines()[node.lineno - 1].rstrip().endswith("("):
            pytest.fail("parenthesised context managers in %s:%d" % (path, node.lineno))
    # `X | Y` in annotations is fine only with postponed evaluation
    if re.search(r":\s*\w[\w\[\], ]*\s\|\s", src) or re.search(r"->\s*\w[\w\[\], ]*\s\|\s", src):
        assert "from __future__ import annotations" in src, "PEP 604 unions need postponed annotations (3.9)"


@pytest.mark.parametrize("path", PY_FILES, ids=[str(p.relative_to(PLUGIN_DIR)) for p in PY_FILES])
def test_imports_only_stdlib_c4d_and_itself(path: Path):
    tree = ast.parse(path.read_text(encoding="utf-8"), feature_version=(3, 9))
    in_core = LIB_DIR / "facerelay_c4d_core" in path.parents
    for lineno, top, level in _imports(tree):
        if level > 0 or top == "__future__":
            continue
        where = "%s:%d" % (path.relative_to(PLUGIN_DIR), lineno)
        if in_core:
            assert top not in C4D_MODULES, "the core must not import c4d (%s)" % where
        assert top in STDLIB or top in OWN or top in C4D_MODULES, "non-stdlib import %r at %s" % (top, where)


def test_no_top_level_third_party_package_names():
    lib_entries = {p.name for p in LIB_DIR.iterdir()}
    assert lib_entries <= OWN, lib_entries
    # nothing importable as a top-level third-party name: only the two private packages in lib/,
    # and the plugin folder itself holds no modules besides the .pyp and the c4dpy smoke test
    root_modules = {p.name for p in PLUGIN_DIR.iterdir() if p.suffix in (".py", ".pyp") or (p / "__init__.py").exists()}
    assert root_modules == {"facerelay_c4d.pyp", "smoke_test_c4dpy.py"}, root_modules


# ------------------------------------------------------------------------- description files

RES = PLUGIN_DIR / "res"


def _h_ids():
    text = (RES / "description" / "tfacerelay.h").read_text()
    return {m.group(1): int(m.group(2)) for m in re.finditer(r"^\s*(FR_\w+)\s*=\s*(\d+),", text, re.M)}


def test_header_matches_python_ids():
    from fake_c4d.paths import core_on_path

    core_on_path()
    src = (LIB_DIR / "facerelay_c4d_adapter" / "ids.py").read_text()
    py = {m.group(1): int(m.group(2)) for m in re.finditer(r"^(FR_\w+) = (\d+)", src, re.M)}
    assert py == _h_ids() and py
    plugin_ids = [int(v) for v in re.findall(r"^PLUGIN_ID_\w+ = (\d+)", src, re.M)]
    assert all(1000001 <= v <= 1000010 for v in plugin_ids), "placeholder IDs must stay in the test range"


def test_res_and_str_agree():
    res = (RES / "description" / "tfacerelay.res").read_text()
    assert res.count("{") == res.count("}")
    assert re.search(r"CONTAINER Tfacerelay\s*\{\s*NAME Tfacerelay;\s*INCLUDE Texpression;", res)
    used = set(re.findall(r"\b(FR_\w+)\b", res))
    h = _h_ids()
    assert used <= set(h), used - set(h)
    groups = {n for n in h if n.startswith("FR_GROUP_")}
    assert groups <= used
    strings = [RES / "strings_us" / "description" / "tfacerelay.str",
               RES / "strings_en-US" / "description" / "tfacerelay.str"]
    assert strings[0].read_text() == strings[1].read_text()
    text = strings[0].read_text()
    assert text.strip().startswith("STRINGTABLE Tfacerelay") and text.count("{") == text.count("}")
    named = set(re.findall(r"^\s*(FR_\w+)\s+\"", text, re.M))
    assert used <= named, used - named  # every parameter and cycle entry has a label
    assert '"FaceRelay"' in text
    assert "_DUMMY_ELEMENT_" in (RES / "c4d_symbols.h").read_text()
    png = (RES / "icons" / "tfacerelay.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


# --------------------------------------------------------------------- a real Python 3.9 run

_PY39_PROBE = r"""
import json, sys
sys.path.insert(0, sys.argv[1])  # tests/ (for the fake c4d)
from fake_c4d import c4d_fake
from fake_c4d.scene import Scene, load_plugin
c4d, module = load_plugin()
from facerelay_c4d_core.messages import parse_message
from facerelay_c4d_core.msgpack_lite import DecodeError
vectors = sys.argv[2]
m = json.load(open(vectors + "/manifest.json"))
for v in m["valid"]:
    parse_message(open(vectors + "/" + v["file"], "rb").read(), max_size=2 ** 20)
codes = 0
for v in m["invalid"]:
    try:
        parse_message(open(vectors + "/" + v["file"], "rb").read(), max_size=v["max_size"])
    except DecodeError as exc:
        codes += exc.code == v["error"]
s = Scene(c4d)
s.press(s.ids.FR_FILL_DEFAULT)
print("OK", sys.version_info[:2], codes, len(m["invalid"]), s.tag[s.ids.FR_MAPPING].count("->"))
"""


def _python39():
    import glob
    import os
    import shutil

    cands = [os.environ.get("FACERELAY_PY39", "")] + sorted(glob.glob("/root/.pyenv/versions/3.9*/bin/python3.9"))
    cands += sorted(glob.glob(os.path.expanduser("~/.pyenv/versions/3.9*/bin/python3.9")))
    which = shutil.which("python3.9")
    if which and ".pyenv/shims" not in which:
        cands.append(which)
    return next((c for c in cands if c and os.path.isfile(c)), None)


def test_plugin_runs_on_a_real_python_3_9():
    import subprocess

    py = _python39()
    if py is None:
        pytest.skip("no CPython 3.9 interpreter here (set FACERELAY_PY39 to one)")
    from fake_c4d.paths import ROOT, VECTORS

    out = subprocess.run([py, "-c", _PY39_PROBE, str(ROOT / "tests"), str(VECTORS)], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.startswith("OK (3, 9) "), out.stdout
    right, total, rows = (int(x) for x in out.stdout.split()[-3:])
    assert right == total > 0 and rows >= 5  # every invalid vector's code; default mapping rows


def test_readme_status_list_matches_the_status_strings():
    """Every status the receiver can show (first part of the status line) is listed in the README."""
    from fake_c4d.paths import core_on_path

    core_on_path()
    from facerelay_c4d_core import status as S

    readme = (PLUGIN_DIR.parent / "README.md").read_text(encoding="utf-8")
    udp, ws = dict(transport="udp", address="127.0.0.1:8766"), dict(transport="ws", address="127.0.0.1:8765")
    shown = [
        S.StatusInfo(phase=S.CONNECTING, **udp),
        S.StatusInfo(phase=S.WAITING, **udp),
        S.StatusInfo(phase=S.WAITING, detail="nothing listens on the server's UDP port", **udp),
        S.StatusInfo(phase=S.NO_DATA, seconds_since_data=4.2, **udp),
        S.StatusInfo(phase=S.INCOMPATIBLE, detail="server speaks protocol 2.0, this plugin speaks 1.x", **udp),
        S.StatusInfo(phase=S.STOPPED, **udp),
    ]
    for info in shown:
        head = S.format_status(info).split(" | ")[0]
        assert "`%s`" % head in readme, head
    retry = S.format_status(S.StatusInfo(phase=S.RETRYING, detail="<reason>", **ws))
    assert "`%s`" % retry in readme
    connected = S.StatusInfo(phase=S.CONNECTED, tracking_state="tracking", fps=29.8, last_seq=1234, **udp)
    assert "`%s`" % S.format_status(connected) in readme
    src = (LIB_DIR / "facerelay_c4d_core" / "transport.py").read_text(encoding="utf-8")
    assert "nothing listens on the server's UDP port" in src  # the text the UDP poll raises
