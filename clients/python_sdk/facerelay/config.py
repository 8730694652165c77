"""Client options, validated at the boundary (pydantic)."""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

from .backoff import Backoff
from .connection import DEFAULT_CLIENT_NAME

PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]


class ClientConfig(BaseModel):
    """Options shared by :func:`facerelay.connect` and :class:`facerelay.Client`."""

    model_config = ConfigDict(extra="forbid", frozen=True, arbitrary_types_allowed=True)

    #: name the server logs for this client (at most 64 characters)
    client_name: Annotated[str, Field(max_length=64)] = DEFAULT_CLIENT_NAME
    #: streams to subscribe to; None = all
    streams: list[Annotated[int, Field(ge=0, le=255)]] | None = None
    #: access token (``--token`` of the server) for control requests / protected subscriptions
    token: Annotated[str, Field(max_length=64)] | None = None
    #: reconnect automatically after the connection is lost
    reconnect: bool = True
    #: delays between reconnection attempts
    backoff: Backoff = Backoff()
    #: frames kept for a slow reader: 1 = latest-frame semantics; N = FIFO of N, oldest dropped first
    buffer: Annotated[int, Field(ge=1, le=1_000_000)] = 1
    #: seconds start()/connect() waits for the first hello; None = wait forever
    open_timeout: PositiveFloat | None = 10.0
    #: seconds a control request waits for its ack/error (over UDP, retried meanwhile)
    control_timeout: PositiveFloat = 5.0
    #: first UDP retry interval for control and subscribe (doubles, capped)
    retry_interval: PositiveFloat = 0.25
    #: seconds of silence after which the connection is presumed dead; None = max(2, 3 x heartbeat)
    stale_after: PositiveFloat | None = None
    #: UDP subscription renewal period; None = hello.udp_ttl / 4
    renew_interval: PositiveFloat | None = None
