"""The receiver's status as plain data, and the one-line text the tag shows."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

#: phases of the receiver
STOPPED = "stopped"
CONNECTING = "connecting"
WAITING = "waiting for server"
CONNECTED = "connected"
NO_DATA = "no data"
INCOMPATIBLE = "incompatible server"
RETRYING = "retrying"


@dataclass(frozen=True)
class StatusInfo:
    phase: str = STOPPED
    transport: str = "udp"
    address: str = ""
    detail: str = ""  # last error or server text
    server: str = ""  # "facerelay 0.1.0"
    seconds_since_data: Optional[float] = None
    fps: float = 0.0  # measured here, frames per second accepted
    server_fps: float = 0.0  # source rate the server reports
    tracking_state: str = ""
    last_seq: int = -1
    lost: int = 0  # gaps in seq (UDP loss)
    out_of_order: int = 0
    duplicates: int = 0
    bad_messages: int = 0
    server_dropped: int = 0  # frames the server skipped for this client (they are gaps: in ``lost``)
    recording: int = -1  # frames recorded, -1 when not armed
    record_overflow: int = 0
    reconnects: int = 0
    control: str = ""  # answer to the last control request

    @property
    def dropped(self) -> int:
        # (the frames the server skipped for this client leave gaps in seq: they are in ``lost``
        # already; adding ``server_dropped`` counted each of them twice)
        return self.lost + self.out_of_order + self.duplicates + self.bad_messages


def format_status(s: StatusInfo) -> str:
    """E.g. ``connected (udp 127.0.0.1:8766) | tracking | 29.9 fps | seq 1234 | dropped 3``.

    The first part is one of (``: detail`` only when there is one; the plugin README lists them)::

        connected (T ADDR)
        no data for N s (T ADDR)[: detail]        no data yet (T ADDR)[: detail]
        connecting (T ADDR)[: detail]             waiting for server (T ADDR)[: detail]
        retrying (T ADDR): reason                 incompatible server: detail
        disconnected[: detail]
    """
    if s.phase == STOPPED:
        head = "disconnected" + (": " + s.detail if s.detail else "")
    elif s.phase == INCOMPATIBLE:
        head = "incompatible server" + (": " + s.detail if s.detail else "")
    elif s.phase == NO_DATA:
        secs = s.seconds_since_data
        head = "no data for %d s" % int(secs) if secs is not None else "no data yet"
        head += " (%s %s)" % (s.transport, s.address)
        if s.detail:
            head += ": " + s.detail
    elif s.phase in (CONNECTING, WAITING, RETRYING):
        head = "%s (%s %s)" % (s.phase, s.transport, s.address)
        if s.detail:
            head += ": " + s.detail
    else:
        head = "connected (%s %s)" % (s.transport, s.address)
    parts = [head]
    if s.phase in (CONNECTED, NO_DATA) or s.last_seq >= 0:
        if s.tracking_state:
            parts.append(s.tracking_state)
        parts.append("%.1f fps" % s.fps)
        if s.last_seq >= 0:
            parts.append("seq %d" % s.last_seq)
        parts.append("dropped %d" % s.dropped
                     + (" (%d skipped by the server)" % s.server_dropped if s.server_dropped else ""))
    if s.recording >= 0:
        rec = "REC %d frames" % s.recording
        if s.record_overflow:
            rec += " (buffer full, %d not kept)" % s.record_overflow
        parts.append(rec)
    if s.control:
        parts.append(s.control)
    return " | ".join(parts)
