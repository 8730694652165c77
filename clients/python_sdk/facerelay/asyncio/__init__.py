"""asyncio I/O layer: :func:`connect` and :class:`AsyncClient`."""

from .client import AsyncClient, connect

__all__ = ["AsyncClient", "connect"]
