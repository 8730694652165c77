"""The SDK's sans-I/O core: sequence arithmetic, ordering, dedupe, gaps, hello/subscribe, version checks,
control matching, UDP renewals and retries, silence detection, typed frames."""

from __future__ import annotations

from typing import Any

import msgpack
import pytest

facerelay = pytest.importorskip("facerelay", reason="SDK not installed: pip install ./clients/python_sdk")
from facerelay import (  # noqa: E402
    Backoff, ClientConnection, ConnectionLost, ControlError, ControlTimeout, ServerError, VersionMismatch,
    seq_diff, seq_newer,
)
from facerelay import _control  # noqa: E402
from facerelay.buffer import DropBuffer  # noqa: E402
from facerelay.connection import (  # noqa: E402
    ControlAnswered, Fatal, FrameReceived, HelloReceived, ServerErrorReceived, Stale, StateReceived,
)
from facerelay.frame import Channels  # noqa: E402
from facerelay.protocol import codec, messages  # noqa: E402
from facerelay.protocol.names import ARKIT_MAP, CHANNEL_NAMES, POINT_NAMES  # noqa: E402
from facerelay.seq import SeqTracker  # noqa: E402
from facerelay.url import parse_url  # noqa: E402

T0 = 1_765_000_000_000_000


def hello(session: str = "s1", v: tuple[int, int] = (1, 0), **kw: Any) -> bytes:
    return codec.encode(messages.Hello(
        v=v, session=session, points=list(POINT_NAMES), channels=list(CHANNEL_NAMES),
        arkit=[(a, CHANNEL_NAMES.index(c), g) for a, c, g in ARKIT_MAP], **kw))


def frame(seq: int, t_cap: int = T0, **kw: Any) -> bytes:
    kw.setdefault("points", [(10.0 + i, 20.0, 0.5, True) for i in range(len(POINT_NAMES))])
    kw.setdefault("channels", [0.1 * i for i in range(len(CHANNEL_NAMES))])
    return codec.encode(messages.Frame(seq=seq, t_cap=t_cap, t_send=t_cap + 100, size=(640, 480), **kw))


def ws_ready(**kw: Any) -> ClientConnection:
    conn = ClientConnection("ws", **kw)
    conn.connection_made(now=0.0)
    conn.receive(hello(), now=0.0)
    conn.data_to_send()
    return conn


def frames_of(events: list[Any]) -> list[int]:
    return [e.frame.seq for e in events if isinstance(e, FrameReceived)]


# ---- serial-number arithmetic ---------------------------------------------------------------------

def test_serial_arithmetic_wraps_around() -> None:
    assert seq_newer(1, 0) and not seq_newer(0, 1)
    assert seq_newer(0, 0xFFFFFFFF)            # wrap: 0 follows 2^32 - 1
    assert seq_newer(5, 0xFFFFFFF0)
    assert not seq_newer(0xFFFFFFF0, 5)
    assert not seq_newer(7, 7)
    assert seq_diff(0, 0xFFFFFFFF) == 1 and seq_diff(0xFFFFFFFF, 0) == -1
    assert seq_newer(2**31 - 1, 0) and not seq_newer(2**31, 0)  # half the circle is "older"


def test_tracker_orders_dedupes_and_counts_gaps() -> None:
    t = SeqTracker()
    accepted = [s for s in (10, 11, 11, 13, 12, 14, 20, 19, 21) if t.accept(s)]
    assert accepted == [10, 11, 13, 14, 20, 21]
    assert t.duplicates == 1 and t.late == 2 and t.lost == 1 + 5  # 12 lost before 13; 15..19 before 20


def test_tracker_across_wrap() -> None:
    t = SeqTracker()
    accepted = [s for s in (0xFFFFFFFE, 0xFFFFFFFF, 0, 0xFFFFFFFF, 2) if t.accept(s)]
    assert accepted == [0xFFFFFFFE, 0xFFFFFFFF, 0, 2]
    assert t.late == 1 and t.lost == 1 and t.last == 2


# ---- hello / subscribe / frames -----------------------------------------------------------------

def test_ws_subscribes_after_hello_only() -> None:
    conn = ClientConnection("ws", client_name="tester", token="tok", streams=[0])
    conn.connection_made(now=0.0)
    assert conn.data_to_send() == []
    (ev,) = conn.receive(hello(), now=0.1)
    assert isinstance(ev, HelloReceived) and ev.first and ev.new_connection and not ev.session_changed
    (sub,) = conn.data_to_send()
    msg = codec.decode(sub)
    assert isinstance(msg, messages.Subscribe)
    assert (msg.client, msg.token, msg.streams, msg.preview) == ("tester", "tok", [0], False)
    assert conn.connected


def test_frames_before_hello_are_dropped_and_counted() -> None:
    conn = ClientConnection("udp")
    conn.connection_made(now=0.0)
    assert conn.receive(frame(1), now=0.0) == []
    assert conn.stats.before_hello == 1
    conn.receive(hello(), now=0.0)
    assert frames_of(conn.receive(frame(2), now=0.0)) == [2]


def test_udp_reordering_duplicates_and_gaps() -> None:
    conn = ClientConnection("udp")
    conn.connection_made(now=0.0)
    conn.receive(hello(), now=0.0)
    got: list[int] = []
    for s in (1, 2, 2, 4, 3, 5, 9, 8, 10):
        got += frames_of(conn.receive(frame(s), now=0.0))
    assert got == [1, 2, 4, 5, 9, 10]
    st = conn.stats
    assert (st.frames, st.duplicates, st.late, st.lost) == (6, 1, 2, 1 + 3)


def test_new_session_resets_sequence() -> None:
    conn = ws_ready()
    assert frames_of(conn.receive(frame(500), now=0.0)) == [500]
    conn.connection_lost()
    conn.connection_made(now=1.0)
    (ev,) = conn.receive(hello(session="s2"), now=1.0)
    assert ev.session_changed and not ev.first
    assert frames_of(conn.receive(frame(0), now=1.0)) == [0]  # restarted server counts from 0 again
    assert conn.stats.late == 0


def test_same_session_reconnect_counts_frames_missed_meanwhile() -> None:
    conn = ws_ready()
    conn.receive(frame(10), now=0.0)
    conn.connection_lost()
    conn.connection_made(now=1.0)
    (ev,) = conn.receive(hello(), now=1.0)
    assert not ev.session_changed
    assert frames_of(conn.receive(frame(30), now=1.0)) == [30]
    assert conn.stats.lost == 19


def test_state_messages_update_server_state() -> None:
    conn = ws_ready()
    (ev,) = conn.receive(codec.encode(messages.StateMsg(t_send=T0, state="face_lost", dropped=7, text="gone")), now=0)
    assert isinstance(ev, StateReceived) and ev.state.state == "face_lost"
    assert conn.server_state is ev.state and conn.stats.server_dropped == 7


def test_forward_compatible_longer_arrays_and_unknown_keys() -> None:
    conn = ws_ready()
    raw = msgpack.unpackb(frame(3))
    raw["points"][0] = raw["points"][0] + [123, "future"]
    raw["size"] = raw["size"] + [3]
    raw["face"] = [1.0, 2.0, 3.0, 4.0, 5.0]
    raw["new_key"] = {"x": 1}
    raw["v"] = [1, 7]  # a newer minor
    (ev,) = conn.receive(msgpack.packb(raw), now=0.0)
    assert ev.frame.points["pupil_l"] == (10.0, 20.0, 0.5, True)
    assert ev.frame.size == (640, 480) and ev.frame.face == (1.0, 2.0, 3.0, 4.0)


def test_malformed_messages_are_counted_not_raised() -> None:
    conn = ws_ready()
    for bad in (b"", b"\xc1", msgpack.packb([1, 2]), msgpack.packb({"v": [1, 0], "type": "frame"}), frame(1) + b"x"):
        assert conn.receive(bad, now=0.0) == []
    assert conn.stats.malformed == 5


def test_udp_message_size_limit() -> None:
    conn = ClientConnection("udp")
    conn.connection_made(now=0.0)
    conn.receive(hello(), now=0.0)
    big = frame(1, markers=[(i % 256, 1.0, 2.0) for i in range(64)],
                points=[(1e9 + i, 2e9, 0.5, True) for i in range(len(POINT_NAMES))])
    if len(big) > codec.MAX_DATAGRAM:
        assert conn.receive(big, now=0.0) == [] and conn.stats.malformed == 1
    huge = msgpack.packb({"v": [1, 0], "type": "state", "t_send": 1, "state": "tracking", "text": "x" * 1300})
    assert conn.receive(huge, now=0.0) == []


# ---- version checks -----------------------------------------------------------------------------

def test_incompatible_hello_is_fatal_version_mismatch() -> None:
    conn = ClientConnection("ws")
    conn.connection_made(now=0.0)
    (ev,) = conn.receive(hello(v=(2, 0)), now=0.0)
    assert isinstance(ev, Fatal) and isinstance(ev.error, VersionMismatch)
    assert ev.error.server_version == [2, 0]
    assert "2.0" in str(ev.error)
    assert conn.data_to_send() == []  # never subscribes to an incompatible server


def test_newer_minor_is_accepted() -> None:
    conn = ClientConnection("ws")
    conn.connection_made(now=0.0)
    (ev,) = conn.receive(hello(v=(1, 9)), now=0.0)
    assert isinstance(ev, HelloReceived) and ev.layout.protocol_version == (1, 9)


def test_server_version_mismatch_error_is_fatal() -> None:
    conn = ws_ready()
    err = codec.encode(messages.Error(code="version_mismatch", message="speak 2.x", fatal=True))
    (ev,) = conn.receive(err, now=0.0)
    assert isinstance(ev, Fatal) and isinstance(ev.error, VersionMismatch)


def test_unauthorized_subscription_is_fatal_other_errors_are_not() -> None:
    conn = ws_ready()
    (ev,) = conn.receive(codec.encode(messages.Error(code="unauthorized", message="token", fatal=True)), now=0)
    assert isinstance(ev, Fatal) and isinstance(ev.error, ServerError) and ev.error.code == "unauthorized"
    (ev2,) = conn.receive(codec.encode(messages.Error(code="too_slow", message="behind", fatal=True)), now=0)
    assert isinstance(ev2, ServerErrorReceived) and ev2.error.fatal and ev2.error.code == "too_slow"


# ---- control matching -----------------------------------------------------------------------------

def _answers(events: list[Any]) -> list[ControlAnswered]:
    return [e for e in events if isinstance(e, ControlAnswered)]


def test_control_ack_matches_by_id() -> None:
    conn = ws_ready(token="tok")
    a = conn.send_control("calibrate_neutral", {"frames": 15}, now=0.0)
    b = conn.send_control("get_status", now=0.0)
    sent = [codec.decode(d) for d in conn.data_to_send()]
    assert [(m.id, m.op, m.token) for m in sent] == [(a, "calibrate_neutral", "tok"), (b, "get_status", "tok")]
    assert sent[0].args == {"frames": 15}
    (ans,) = _answers(conn.receive(codec.encode(messages.Ack(id=b, op="get_status", result={"x": 1})), now=0.1))
    assert (ans.request_id, ans.result, ans.error) == (b, {"x": 1}, None)
    err = messages.Error(code="failed", message="no face", id=a)
    (ans2,) = _answers(conn.receive(codec.encode(err), now=0.2))
    assert isinstance(ans2.error, ControlError)
    assert (ans2.error.code, ans2.error.op, ans2.error.request_id) == ("failed", "calibrate_neutral", a)
    assert "no face" in str(ans2.error)
    # a late duplicate answer is ignored
    assert conn.receive(codec.encode(messages.Ack(id=b, op="get_status")), now=0.3) == []
    assert conn.stats.stray_answers == 1 and conn.pending_controls == 0


def test_control_timeout() -> None:
    conn = ws_ready(control_timeout=2.0)
    rid = conn.send_control("get_status", now=10.0)
    assert _answers(conn.tick(now=11.9)) == []
    (ans,) = _answers(conn.tick(now=12.0))
    assert ans.request_id == rid and isinstance(ans.error, ControlTimeout) and isinstance(ans.error, TimeoutError)


def test_ws_control_waits_for_hello_and_fails_on_connection_loss() -> None:
    conn = ClientConnection("ws")
    conn.connection_made(now=0.0)
    rid = conn.send_control("get_status", now=0.0)
    assert conn.data_to_send() == []
    conn.receive(hello(), now=0.1)
    out = [codec.decode(d) for d in conn.data_to_send()]
    assert [m.type for m in out] == ["subscribe", "control"] and out[1].id == rid
    (ans,) = _answers(conn.connection_lost())
    assert isinstance(ans.error, ConnectionLost)


def test_udp_control_retried_with_same_id_until_answered() -> None:
    conn = ClientConnection("udp", retry_interval=0.25, control_timeout=5.0)
    conn.connection_made(now=0.0)
    conn.receive(hello(), now=0.0)
    conn.data_to_send()
    rid = conn.send_control("record_start", {"name": "take"}, now=0.0)
    first = conn.data_to_send()
    assert len(first) == 1
    conn.tick(now=0.24)
    assert all(codec.decode(d).type != "control" for d in conn.data_to_send())
    sent = []
    for t in (0.25, 0.75, 1.75):  # back-off 0.25, 0.5, 1.0
        conn.tick(now=t)
        sent += [d for d in conn.data_to_send() if codec.decode(d).type == "control"]
    assert sent == first * 3  # identical bytes: same id
    assert conn.stats.control_retries == 3
    (ans,) = _answers(conn.receive(codec.encode(messages.Ack(id=rid, op="record_start", result={"take": "t"})),
                                   now=2.0))
    assert ans.result == {"take": "t"}
    conn.tick(now=3.0)
    assert not [d for d in conn.data_to_send() if codec.decode(d).type == "control"]


def test_udp_control_retries_continue_on_a_new_socket() -> None:
    conn = ClientConnection("udp")
    conn.connection_made(now=0.0)
    conn.send_control("get_status", now=0.0)
    (sub, ctl) = conn.data_to_send()
    assert conn.connection_lost() == []  # UDP keeps waiting
    conn.connection_made(now=1.0)
    assert conn.data_to_send() == [sub, ctl]


def test_close_fails_pending_and_unsubscribes() -> None:
    conn = ClientConnection("udp")
    conn.connection_made(now=0.0)
    conn.send_control("get_status", now=0.0)
    conn.data_to_send()
    (ans,) = _answers(conn.close())
    assert isinstance(ans.error, facerelay.ClientClosed)
    assert [codec.decode(d).type for d in conn.data_to_send()] == ["unsubscribe"]


def test_bad_control_arguments_raise_value_error() -> None:
    conn = ws_ready()
    with pytest.raises(ValueError):
        conn.send_control("set_option", {"name": object()})
    with pytest.raises(ValueError, match="cannot be encoded"):       # beyond float32: not OverflowError
        conn.send_control("set_option", {"name": "beta", "value": 1e300})
    with pytest.raises(ValueError):
        conn.send_control("x" * 100)
    with pytest.raises(ValueError):
        _control.set_mode("sideways")
    with pytest.raises(ValueError):
        _control.set_markers([{"name": "b", "lo": [200, 0, 0], "hi": [1, 2, 3]}])
    with pytest.raises(ValueError):
        _control.calibrate_neutral(0)
    with pytest.raises(ValueError):
        _control.set_option("beta", float("nan"))
    assert _control.start_recording() == ("record_start", {})
    assert _control.set_markers([{"name": "b", "lo": (100, 120, 60), "hi": [130, 255, 255], "role": "brows"}]) == (
        "set_markers", {"colors": [{"name": "b", "lo": [100, 120, 60], "hi": [130, 255, 255], "role": "brows"}]})


# ---- UDP subscription and silence ---------------------------------------------------------------

def _types(conn: ClientConnection) -> list[str]:
    return [codec.decode(d).type for d in conn.data_to_send()]


def test_udp_subscribe_retry_then_renew_at_ttl_fraction() -> None:
    conn = ClientConnection("udp", retry_interval=0.25)
    conn.connection_made(now=0.0)
    assert _types(conn) == ["subscribe"]
    conn.tick(now=0.25)
    assert _types(conn) == ["subscribe"]  # no hello yet: retry (backing off)
    conn.tick(now=0.5)
    assert _types(conn) == []
    conn.tick(now=0.75)
    assert _types(conn) == ["subscribe"]
    conn.receive(hello(udp_ttl=6.0), now=1.0)
    conn.tick(now=2.4)
    assert _types(conn) == []
    conn.tick(now=2.5)  # renew at udp_ttl / 4 after the hello (spec: at least every udp_ttl / 3)
    assert _types(conn) == ["subscribe"]
    assert conn.next_deadline() is not None and conn.next_deadline() <= 4.0 + 1e-9


def test_an_unanswered_udp_renewal_is_sent_again_sooner() -> None:
    """Renewals lost in a flood of datagrams let the subscription expire (QA: every one of 3 clients
    under ~87 000 garbage datagrams/s).  A renewal that no hello answers is re-sent after
    retry_interval, backing off up to the renewal period; a hello puts it back on the period."""
    conn = ClientConnection("udp", retry_interval=0.25)
    conn.connection_made(now=0.0)
    conn.receive(hello(udp_ttl=6.0), now=0.0)
    conn.data_to_send()
    conn.tick(now=1.5)
    assert _types(conn) == ["subscribe"]                      # the renewal, at udp_ttl / 4
    sent = []
    for k in range(1, 400):
        now = 1.5 + 0.01 * k
        conn.tick(now=now)
        if _types(conn):
            sent.append(round(now - 1.5, 2))
    assert sent[:3] == [0.25, 0.75, 1.75]                     # 0.25, then 0.5, then 1.0 later
    assert all(b - a <= 1.5 + 1e-9 for a, b in zip(sent, sent[1:]))  # never slower than the period
    conn.receive(hello(udp_ttl=6.0), now=5.5)                 # answered: back to the period
    conn.tick(now=6.9)
    assert _types(conn) == []
    conn.tick(now=7.0)
    assert _types(conn) == ["subscribe"]


def test_silence_is_reported_once() -> None:
    conn = ClientConnection("ws", stale_after=3.0)
    conn.connection_made(now=0.0)
    conn.receive(hello(), now=0.0)
    assert conn.tick(now=2.9) == []
    (ev,) = conn.tick(now=3.0)
    assert isinstance(ev, Stale) and ev.silent_for == pytest.approx(3.0)
    assert conn.tick(now=4.0) == []


def test_default_silence_limit_follows_heartbeat() -> None:
    conn = ClientConnection("ws")
    conn.connection_made(now=0.0)
    conn.receive(hello(heartbeat=2.0), now=0.0)
    assert not [e for e in conn.tick(now=5.9) if isinstance(e, Stale)]
    assert [e for e in conn.tick(now=6.0) if isinstance(e, Stale)]


# ---- typed frames and helpers ---------------------------------------------------------------------

def test_frame_access_by_name_and_attribute() -> None:
    conn = ws_ready()
    pts: list[Any] = [None] * len(POINT_NAMES)
    pts[0] = (1.0, 2.0, 0.25, False)
    chans: list[Any] = [None] * len(CHANNEL_NAMES)
    chans[0] = 0.5
    (ev,) = conn.receive(frame(1, points=pts, channels=chans, state="face_lost"), now=0.0)
    f = ev.frame
    assert f.points["pupil_l"] == facerelay.Point(1.0, 2.0, 0.25, False) and f.points["pupil_l"].valid is False
    assert f.points["pupil_r"] is None and "nonexistent" not in f.points
    assert f.channels.mouth_open == 0.5 == f.channels["mouth_open"] and f.channels.mouth_wide is None
    assert f.arkit == {"jawOpen": 0.5, "mouthClose": 0.0}
    assert not f.tracking and f.session == "s1"
    with pytest.raises(AttributeError):
        _ = f.channels.no_such_channel
    assert f.as_dict()["channels"]["mouth_open"] == 0.5


def test_unknown_names_from_a_newer_server_are_kept() -> None:
    conn = ClientConnection("ws")
    conn.connection_made(now=0.0)
    conn.receive(codec.encode(messages.Hello(points=["nose_tip"], channels=["smile", "mouth_open"],
                                             arkit=[("mouthSmileLeft", 0, 2.0)])), now=0.0)
    (ev,) = conn.receive(frame(1, points=[(5.0, 6.0, 1.0, True)], channels=[0.3, 0.7]), now=0.0)
    f = ev.frame
    assert f.points["nose_tip"].x == 5.0 and f.channels.smile == pytest.approx(0.3)
    assert f.channels.mouth_open == pytest.approx(0.7) and f.channels.brow_l_raise is None
    assert f.arkit == {"mouthSmileLeft": pytest.approx(0.6)}


def test_channels_typed_properties_cover_v1_names() -> None:
    for name in CHANNEL_NAMES:
        assert isinstance(getattr(Channels, name), property), name


def test_drop_buffer_bounds_memory() -> None:
    b: DropBuffer[int] = DropBuffer(3)
    for i in range(10):
        b.push(i)
    assert len(b) == 3 and b.dropped == 7 and b.pop() == 7
    with pytest.raises(ValueError):
        DropBuffer(0)


def test_backoff() -> None:
    b = Backoff(initial=0.1, factor=2.0, maximum=1.0, jitter=0.0, max_attempts=3)
    assert [b.delay(n) for n in range(6)] == [0.1, 0.2, 0.4, 0.8, 1.0, 1.0]
    assert not b.gives_up(2) and b.gives_up(3)
    j = Backoff(initial=1.0, jitter=0.2)
    assert all(0.8 <= j.delay(0) <= 1.2 for _ in range(50))
    with pytest.raises(ValueError):
        Backoff(factor=0.5)


def test_parse_url() -> None:
    assert parse_url("ws://127.0.0.1:9000").url == "ws://127.0.0.1:9000/"
    u = parse_url("udp://localhost")
    assert (u.transport, u.host, u.port) == ("udp", "localhost", 8766)
    assert parse_url("ws://h").port == 8765
    for bad in ("127.0.0.1:8765", "http://x", "ws://h:99999", 5):
        with pytest.raises(ValueError):
            parse_url(bad)  # type: ignore[arg-type]


def test_client_options_are_validated() -> None:
    with pytest.raises(Exception):
        facerelay.Client("ws://127.0.0.1:1", buffer=0)
    with pytest.raises(Exception):
        facerelay.Client("ws://127.0.0.1:1", no_such_option=1)


def test_version_matches_pyproject() -> None:
    import tomllib
    from pathlib import Path

    meta = tomllib.loads((Path(__file__).resolve().parent.parent / "clients" / "python_sdk" / "pyproject.toml").read_text())
    assert facerelay.__version__ == meta["project"]["version"]
    assert set(meta["project"]["dependencies"]) == {"websockets>=13", "msgpack>=1.0.5", "pydantic>=2.6"}


def test_expire_control_ends_a_pending_request_once() -> None:
    """What a client calls when no session ticks the request's timer (connecting, backing off)."""
    conn = facerelay.ClientConnection("udp", control_timeout=0.5)
    rid = conn.send_control("get_status", now=0.0)
    assert conn.control_timeout_of(rid) == 0.5
    answer = conn.expire_control(rid)
    assert answer is not None and answer.request_id == rid and isinstance(answer.error, facerelay.ControlTimeout)
    assert answer.error.timeout == 0.5 and conn.pending_controls == 0
    assert conn.expire_control(rid) is None and conn.control_timeout_of(rid) is None
    # the connection's own timer does not answer it a second time
    assert not [e for e in conn.tick(now=10.0) if getattr(e, "request_id", None) == rid]
