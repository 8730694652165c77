"""FaceRelay for Cinema 4D: a tag that drives a face rig live from a FaceRelay server.

Copy this whole folder into Cinema 4D's plugins folder and restart (see README.md).  Everything the
plugin needs is inside this folder: ``lib/facerelay_c4d_core`` (no c4d import: protocol, transport,
mapping, baking) and ``lib/facerelay_c4d_adapter`` (the Cinema 4D side).  Standard library only.
"""

import os
import sys

_PLUGIN_DIR = os.path.dirname(os.path.abspath(__file__))
_LIB = os.path.join(_PLUGIN_DIR, "lib")
if _LIB not in sys.path:
    sys.path.insert(0, _LIB)

import c4d  # noqa: E402,F401  (Cinema 4D's module; listed so load errors show up here)

from facerelay_c4d_adapter import plugin  # noqa: E402


def PluginMessage(id, data):
    """Cinema 4D calls this for C4DPL_* messages (thread stop on reload / end of program)."""
    return plugin.plugin_message(id, data)


if __name__ == "__main__":
    plugin.register(_PLUGIN_DIR)
