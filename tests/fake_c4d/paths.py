"""Where the Cinema 4D plugin lives, and putting its private lib folder on sys.path for core tests."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PLUGIN_DIR = ROOT / "clients" / "c4d_plugin" / "facerelay_c4d"
LIB_DIR = PLUGIN_DIR / "lib"
PYP = PLUGIN_DIR / "facerelay_c4d.pyp"
VECTORS = ROOT / "protocol" / "vectors"


def core_on_path() -> None:
    if str(LIB_DIR) not in sys.path:
        sys.path.insert(0, str(LIB_DIR))
