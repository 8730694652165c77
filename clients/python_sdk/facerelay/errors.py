"""Exceptions raised by the FaceRelay SDK."""

from __future__ import annotations

from typing import Any


class FaceRelayError(Exception):
    """Base class of every exception the SDK raises on purpose."""


class VersionMismatch(FaceRelayError):
    """The server speaks an incompatible protocol major version (fatal: no reconnection is tried).

    ``server_version`` is the server's ``v`` (``[major, minor]``) when it could be read,
    ``client_version`` the protocol version this SDK speaks.
    """

    def __init__(self, message: str, server_version: Any = None, client_version: tuple[int, int] = (1, 0)) -> None:
        super().__init__(message)
        self.server_version = server_version
        self.client_version = client_version


class ServerError(FaceRelayError):
    """The server sent an ``error`` that is not the answer to a control request.

    ``code`` is the protocol error code (``unauthorized``, ``too_slow``, ...), ``fatal`` whether
    the server dropped the connection or subscription after it.
    """

    def __init__(self, code: str, message: str, fatal: bool = False) -> None:
        super().__init__(f"server error {code}: {message}" if message else f"server error {code}")
        self.code = code
        self.message = message
        self.fatal = fatal


class ControlError(FaceRelayError):
    """The server answered a control request with an ``error``.

    ``code`` is the protocol error code (``bad_request``, ``unknown_op``, ``unauthorized``, ``failed``, ...),
    ``op`` the operation and ``request_id`` the request's id.
    """

    def __init__(self, code: str, message: str, op: str = "", request_id: int | None = None) -> None:
        text = f"{op or 'control'} failed ({code})"
        if message:
            text += f": {message}"
        super().__init__(text)
        self.code = code
        self.message = message
        self.op = op
        self.request_id = request_id


class ControlTimeout(FaceRelayError, TimeoutError):
    """No ``ack`` or ``error`` arrived for a control request in time (over UDP, after retries)."""

    def __init__(self, op: str, request_id: int, timeout: float, attempts: int) -> None:
        super().__init__(f"{op}: no answer from the server within {timeout:g} s ({attempts} attempt(s), id {request_id})")
        self.op = op
        self.request_id = request_id
        self.timeout = timeout
        self.attempts = attempts


class ConnectionLost(FaceRelayError, ConnectionError):
    """The connection closed while a request was waiting for its answer, or before it could be used."""


class ClientClosed(FaceRelayError):
    """The client was closed (by the application) while an operation was waiting."""


class RecordingError(FaceRelayError, ValueError):
    """A recording file is not a FaceRelay frame log (bad magic) or is corrupt in its middle."""
