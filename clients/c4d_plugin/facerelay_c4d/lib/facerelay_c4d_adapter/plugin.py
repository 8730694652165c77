"""Registration and the module-level PluginMessage handler (called from facerelay_c4d.pyp)."""

from __future__ import annotations

import logging
import os
import sys
from typing import Any

import c4d

from . import ids
from .bridge import BRIDGE, FaceRelayMessageData
from .tag import FaceRelayTag

log = logging.getLogger("facerelay_c4d")

TAG_NAME = "FaceRelay"
#: our private packages; dropped from sys.modules on plugin reload so the new code is imported
PRIVATE_PACKAGES = ("facerelay_c4d_core", "facerelay_c4d_adapter")


def load_icon(plugin_dir: str) -> Any:
    path = os.path.join(plugin_dir, "res", "icons", "tfacerelay.png")
    if not os.path.isfile(path):
        return None
    bmp = c4d.bitmaps.BaseBitmap()
    result = bmp.InitWith(path)
    ok = result[0] if isinstance(result, tuple) else result
    return bmp if ok == c4d.IMAGERESULT_OK else None


def register(plugin_dir: str) -> bool:
    """Register the tag and the message plugin; True when both succeeded."""
    ok_tag = c4d.plugins.RegisterTagPlugin(
        id=ids.PLUGIN_ID_TAG, str=TAG_NAME, info=c4d.TAG_EXPRESSION | c4d.TAG_VISIBLE, g=FaceRelayTag,
        description=ids.DESCRIPTION, icon=load_icon(plugin_dir))
    ok_msg = c4d.plugins.RegisterMessagePlugin(
        id=ids.PLUGIN_ID_MESSAGE, str="", info=0, dat=FaceRelayMessageData())
    if not (ok_tag and ok_msg):
        log.error("facerelay: registration failed (tag %s, message %s)", ok_tag, ok_msg)
    return bool(ok_tag and ok_msg)


def stop_threads() -> bool:
    return BRIDGE.shutdown()


def plugin_message(msg_id: int, data: Any) -> bool:
    """Stop the receiver thread when plugins reload or Cinema 4D ends."""
    if msg_id in (c4d.C4DPL_ENDACTIVITY, c4d.C4DPL_ENDPROGRAM):
        stop_threads()
        return True
    if msg_id == c4d.C4DPL_RELOADPYTHONPLUGINS:
        stop_threads()
        for name in list(sys.modules):
            if name.split(".")[0] in PRIVATE_PACKAGES:
                del sys.modules[name]
        return True
    return False
