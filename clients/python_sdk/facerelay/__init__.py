"""FaceRelay client SDK: receive real-time facial motion capture over WebSocket or UDP.

asyncio::

    import facerelay

    async with facerelay.connect("ws://127.0.0.1:8765") as client:
        async for frame in client.frames():
            print(frame.seq, frame.channels.mouth_open, frame.arkit.get("jawOpen"))

threads::

    client = facerelay.Client("udp://127.0.0.1:8766")
    client.start()
    frame = client.latest()   # None until the first frame
    client.close()

The wire protocol (``facerelay.protocol``) is PROTOCOL.md v1; the sans-I/O core is
:class:`facerelay.connection.ClientConnection`.
"""

from ._version import __version__
from .asyncio.client import AsyncClient, connect
from .backoff import Backoff
from .config import ClientConfig
from .connection import ClientConnection, ConnectionState, Stats
from .errors import (
    ClientClosed, ConnectionLost, ControlError, ControlTimeout, FaceRelayError, RecordingError, ServerError,
    VersionMismatch,
)
from .frame import Channels, Frame, Layout, Marker, Point, ServerState, StreamInfo
from .jitter import JitterBuffer, interpolate
from .protocol.names import PROTOCOL_VERSION
from .recording import Record, Recorder, Recording, read_recording, record
from .seq import seq_diff, seq_newer
from .sync.client import Client

__all__ = [
    "__version__", "PROTOCOL_VERSION",
    "connect", "AsyncClient", "Client", "ClientConfig", "Backoff", "ConnectionState", "Stats", "ClientConnection",
    "Frame", "Point", "Marker", "Channels", "Layout", "ServerState", "StreamInfo",
    "FaceRelayError", "VersionMismatch", "ControlError", "ControlTimeout", "ConnectionLost", "ClientClosed",
    "ServerError", "RecordingError",
    "JitterBuffer", "interpolate", "record", "read_recording", "Recorder", "Recording", "Record",
    "seq_diff", "seq_newer",
]
