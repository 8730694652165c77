"""Where the benches find the shared development data, resolved as ``tests/conftest.py`` does:
``$FACERELAY_SHARED`` when set, else ``shared`` beside the checkout (``../shared``).  Standard
library only (``bench_peers.py`` and ``make_lid_reference.py`` run in a MediaPipe venv)."""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: how help texts name the folder
WHERE = "$FACERELAY_SHARED or ../shared"


def shared_dir() -> Path:
    """The shared folder (``data/``, ``eval/``): ``$FACERELAY_SHARED``, else ``ROOT.parent / "shared"``."""
    return Path(os.environ.get("FACERELAY_SHARED", ROOT.parent / "shared")).resolve()
