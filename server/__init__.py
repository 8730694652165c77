"""FaceRelay server: sources -> tracking -> hub -> transports."""

__version__ = "0.1.0"
