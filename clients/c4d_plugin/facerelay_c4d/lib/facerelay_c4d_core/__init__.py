"""FaceRelay client core for the Cinema 4D plugin: no ``c4d`` import anywhere in this package.

Pure Python, standard library only, Python 3.9-compatible.  Modules:

- ``msgpack_lite``: bounds-checked msgpack decoder (the protocol's subset) and a small encoder;
- ``messages``: protocol v1 message validation (hello, frame, state, ack, error, ...) and client messages;
- ``seqnum``: serial-number arithmetic and the per-stream sequence tracker (UDP loss/reorder);
- ``websocket``: a minimal RFC 6455 client (handshake, frame parser, masked frames);
- ``transport``: UDP (default) and WebSocket connections with one ``poll``/``send`` interface;
- ``receiver``: the single background receiver (latest frame, record buffer, doorbell, reconnection);
- ``mapping``, ``calibration``: channel -> target rows, gain/offset/clamp/smoothing, neutral and ranges;
- ``bake``: recorded frames -> keys per target at document frames, key reduction;
- ``status``: the status line shown in the tag.
"""

__version__ = "0.1.0"
CLIENT_NAME = "c4d-plugin/" + __version__
