"""Threaded I/O layer for non-async programs: :class:`Client`."""

from .client import Client

__all__ = ["Client"]
