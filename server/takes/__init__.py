"""Takes: recorded performances (the broadcast protocol frames) - record, replay, export.

See docs/takes.md for the file format and the seams with the live server and ``track``.
"""

from .convert import frame_to_track_dict, restamp, result_from_frame
from .format import FORMAT_VERSION, SUFFIX, TakeError, TakeHeader
from .reader import TakeReader, TakeStats, open_take
from .recorder import TakeRecorder
from .replay import TakeSource, open_replay_source, resolve_take
from .writer import ResultTakeWriter, TakeWriter, write_take_from_results

__all__ = [
    "FORMAT_VERSION",
    "SUFFIX",
    "ResultTakeWriter",
    "TakeError",
    "TakeHeader",
    "TakeReader",
    "TakeRecorder",
    "TakeSource",
    "TakeStats",
    "TakeWriter",
    "frame_to_track_dict",
    "open_replay_source",
    "open_take",
    "resolve_take",
    "restamp",
    "result_from_frame",
    "write_take_from_results",
]
