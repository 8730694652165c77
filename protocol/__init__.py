"""FaceRelay wire protocol v1: names, messages, codec.  See PROTOCOL.md."""
