"""C4D plugin core: sequence numbers, WebSocket framing, the receiver over real loopback sockets."""

from __future__ import annotations

import threading

import msgpack
import pytest

from fake_c4d.fake_server import FakeUdpServer, frame_map, hello_map, pack, wait_for
from fake_c4d.paths import core_on_path

core_on_path()

from facerelay_c4d_core import websocket as ws  # noqa: E402
from facerelay_c4d_core.receiver import Receiver, ReceiverConfig  # noqa: E402
from facerelay_c4d_core.seqnum import Backoff, SeqTracker, seq_diff, seq_newer  # noqa: E402
from facerelay_c4d_core.status import format_status  # noqa: E402
from facerelay_c4d_core.transport import TransportError  # noqa: E402

pytestmark = pytest.mark.timeout(60)


# --------------------------------------------------------------------------------- sequence


def test_serial_arithmetic_and_wrap():
    assert seq_newer(1, 0) and not seq_newer(0, 1) and not seq_newer(5, 5)
    assert seq_newer(0, 0xFFFFFFFF) and seq_diff(2, 0xFFFFFFFE) == 4
    assert not seq_newer(0x80000000, 0)  # exactly half way is not newer


def test_tracker_drops_duplicates_and_old_and_counts_gaps():
    t = SeqTracker()
    got = [s for s in [10, 11, 11, 13, 12, 14, 0xFFFFFFFF] if t.accept(s)]
    assert got == [10, 11, 13, 14]
    # 12 came late: out of order, not also lost (it was counted twice, as a gap and as late)
    assert (t.duplicates, t.out_of_order, t.lost, t.highest) == (1, 2, 0, 14)
    w = SeqTracker()
    assert [s for s in [0xFFFFFFFE, 0xFFFFFFFF, 0, 1] if w.accept(s)] == [0xFFFFFFFE, 0xFFFFFFFF, 0, 1]
    # a server that restarted (numbering from 0 again) is followed after a run of "old" frames
    r = SeqTracker(reset_after=5)
    r.accept(50_000)
    accepted = [s for s in range(0, 10) if r.accept(s)]
    assert accepted == [4, 5, 6, 7, 8, 9] and r.resets == 1


def test_backoff_grows_and_resets():
    b = Backoff(0.1, 2.0, 0.5)
    assert [b.next_delay() for _ in range(5)] == [0.1, 0.2, 0.4, 0.5, 0.5]
    b.reset()
    assert b.next_delay() == 0.1


# ------------------------------------------------------------------------------- websocket


def _server_frame(opcode: int, payload: bytes, fin: bool = True, masked: bool = False) -> bytes:
    n = len(payload)
    head = bytearray([(0x80 if fin else 0) | opcode])
    mbit = 0x80 if masked else 0
    if n <= 125:
        head.append(mbit | n)
    elif n <= 0xFFFF:
        head += bytes([mbit | 126]) + n.to_bytes(2, "big")
    else:
        head += bytes([mbit | 127]) + n.to_bytes(8, "big")
    if masked:
        head += b"\x00\x00\x00\x00"
    return bytes(head) + payload


def test_handshake_accept_key_rfc_example():
    assert ws.accept_for("dGhlIHNhbXBsZSBub25jZQ==") == "s3pPLMBiTxaQ9kYGzzhZRbK+xOo="
    key = ws.make_key()
    good = ("HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            "Sec-WebSocket-Accept: %s" % ws.accept_for(key)).encode()
    ws.check_response(good, key)
    with pytest.raises(ws.WebSocketError, match="Accept"):
        ws.check_response(good.replace(ws.accept_for(key).encode(), ws.accept_for("x").encode()), key)
    with pytest.raises(ws.WebSocketError, match="refused"):
        ws.check_response(b"HTTP/1.1 404 Not Found\r\n", key)


def test_client_frames_are_masked_with_all_length_forms():
    for n in (0, 5, 125, 126, 70000):
        payload = bytes(range(256)) * (n // 256 + 1)
        payload = payload[:n]
        data = ws.encode_frame(ws.OP_BINARY, payload, b"\x01\x02\x03\x04")
        assert data[0] == 0x82 and data[1] & 0x80  # FIN + binary, mask bit
        ln = data[1] & 0x7F
        pos = 2 if ln < 126 else 4 if ln == 126 else 10
        assert (ln if ln < 126 else int.from_bytes(data[2:pos], "big")) == n
        mask, body = data[pos:pos + 4], data[pos + 4:]
        assert bytes(b ^ mask[i % 4] for i, b in enumerate(body)) == payload


def test_parser_lengths_fragments_control_and_errors():
    p = ws.FrameParser(max_message=200_000)
    big = b"x" * 70000
    stream = (_server_frame(ws.OP_BINARY, b"abc") + _server_frame(ws.OP_BINARY, b"y" * 300)
              + _server_frame(ws.OP_BINARY, big) + _server_frame(ws.OP_BINARY, b"he", fin=False)
              + _server_frame(ws.OP_PING, b"p") + _server_frame(ws.OP_CONT, b"ll", fin=False)
              + _server_frame(ws.OP_CONT, b"o"))
    out = []
    for i in range(0, len(stream), 7):  # byte-wise arrival in small chunks
        out += p.feed(stream[i:i + 7])
    assert out == [(ws.OP_BINARY, b"abc"), (ws.OP_BINARY, b"y" * 300), (ws.OP_BINARY, big),
                   (ws.OP_PING, b"p"), (ws.OP_BINARY, b"hello")]
    for bad, code in ((_server_frame(ws.OP_BINARY, b"a", masked=True), 1002),
                      (bytes([0xC2, 0x00]), 1002),  # RSV1
                      (bytes([0x83, 0x00]), 1002),  # unknown opcode
                      (_server_frame(ws.OP_PING, b"a", fin=False), 1002),
                      (_server_frame(ws.OP_PING, b"a" * 126), 1002),
                      (_server_frame(ws.OP_CONT, b"a"), 1002),
                      (_server_frame(ws.OP_BINARY, b"a" * 300), 1009)):
        with pytest.raises(ws.WebSocketError) as info:
            ws.FrameParser(max_message=256).feed(bad)
        assert info.value.close_code == code


# --------------------------------------------------------------------------------- receiver


@pytest.fixture
def server():
    s = FakeUdpServer()
    yield s
    s.close()


def _receiver(port: int, **kw) -> Receiver:
    return Receiver(ReceiverConfig(transport="udp", host="127.0.0.1", port=port), **kw)


def test_udp_subscribe_frames_drop_old_count_gaps(server):
    rings = []
    rx = _receiver(server.port, wake=lambda: rings.append(1))
    rx.start()
    try:
        assert server.wait_client()
        assert wait_for(lambda: rx.schema is not None)
        sub = server.messages("subscribe")[0]
        assert sub["client"].startswith("c4d-plugin/") and sub["streams"] == [0] and sub["v"] == [1, 1]
        for seq in (5, 6, 6, 4, 9, 8, 10):
            server.send(frame_map(seq, {"mouth_open": seq / 10.0}))
        assert wait_for(lambda: rx.status().last_seq == 10)
        snap = rx.latest()
        assert snap.frame.seq == 10 and snap.frame.channels["mouth_open"] == pytest.approx(1.0)
        st = rx.status()
        # 8 came late: out of order only (as a gap and as late it was counted twice); 7 is lost
        assert (st.duplicates, st.out_of_order, st.lost) == (1, 2, 1)
        assert st.phase == "connected"
        text = format_status(st)
        assert text.startswith("connected (udp 127.0.0.1:%d)" % server.port) and "seq 10" in text
        assert "dropped 4" in text
        # the doorbell rang while none was pending, and stays silent until acknowledged
        n = len(rings)
        server.send(frame_map(11, {"mouth_open": 0.1}))
        assert wait_for(lambda: rx.status().last_seq == 11)
        assert len(rings) == n
        rx.ack_wake()
        server.send(frame_map(12, {"mouth_open": 0.1}))
        assert wait_for(lambda: len(rings) == n + 1)
        # malformed and oversized datagrams are counted, not fatal
        server.send(b"\xc1")
        server.send(pack({"v": [1, 0], "type": "frame", "pad": "x" * 1300}))
        assert wait_for(lambda: rx.status().bad_messages >= 2)
        server.send(frame_map(13, {"mouth_open": 0.3}))
        assert wait_for(lambda: rx.latest().frame.seq == 13)
    finally:
        assert rx.stop()
    assert wait_for(lambda: bool(server.messages("unsubscribe")))  # the server's thread reads it soon


def test_udp_renews_subscription_at_ttl_over_3():
    server = FakeUdpServer(udp_ttl=0.3)
    rx = _receiver(server.port)
    rx.start()
    try:
        assert wait_for(lambda: len(server.messages("subscribe")) >= 5, timeout=10)
    finally:
        rx.stop()
        server.close()


def test_frames_before_hello_are_not_used_and_bring_a_hello(server):
    rx = _receiver(server.port)
    server.session = "s"
    rx.start()
    try:
        assert wait_for(lambda: rx.schema is not None)
        rx.schema = None  # as if the hello datagram had been lost
        server.send(frame_map(1, {"mouth_open": 0.2}))
        assert wait_for(lambda: rx.status().bad_messages >= 1)
        assert wait_for(lambda: rx.schema is not None)  # the next subscribe got a hello
        server.send(frame_map(2, {"mouth_open": 0.2}))
        assert wait_for(lambda: rx.latest().frame is not None and rx.latest().frame.seq == 2)
    finally:
        rx.stop()


def test_incompatible_server_is_reported():
    server = FakeUdpServer(version=(2, 0))
    rx = _receiver(server.port)
    rx.start()
    try:
        assert wait_for(lambda: rx.status().phase == "incompatible server")
        text = format_status(rx.status())
        assert text.startswith("incompatible server") and "2.0" in text
        assert rx.latest().frame is None
    finally:
        rx.stop()
        server.close()


def test_no_data_status_and_server_restart_is_followed():
    server = FakeUdpServer(session="first")
    port = server.port
    rx = Receiver(ReceiverConfig(port=port), backoff=Backoff(0.02, 2.0, 0.1))
    rx.start()
    try:
        assert server.wait_client()
        assert wait_for(lambda: rx.schema is not None)  # frames before the hello are not used
        for seq in range(100, 105):
            server.send(frame_map(seq, {"mouth_open": 0.5}))
        assert wait_for(lambda: rx.status().last_seq == 104)
        server.close()  # the server goes away
        assert wait_for(lambda: rx.status().phase == "no data", timeout=10)
        assert "no data for" in format_status(rx.status())
        restarted = FakeUdpServer(session="second", port=port)  # new run: seq starts at 0 again
        try:
            assert restarted.wait_client(timeout=10)  # the client re-subscribed by itself
            assert wait_for(lambda: rx.schema is not None and rx.schema.session == "second")
            restarted.send(frame_map(0, {"mouth_open": 0.1}))
            assert wait_for(lambda: rx.latest().frame.seq == 0)
            assert rx.status().phase == "connected"
        finally:
            restarted.close()
    finally:
        rx.stop()


def test_reconnection_back_off_on_connect_failures():
    calls = []

    def failing(config):
        calls.append(config)
        raise TransportError("refused")

    rx = Receiver(ReceiverConfig(transport="ws", port=9), connect=failing, backoff=Backoff(0.01, 2.0, 0.02))
    rx.start()
    try:
        assert wait_for(lambda: len(calls) >= 4)
        assert rx.status().phase == "retrying" and "refused" in format_status(rx.status())
        assert rx.backoff.attempts >= 3
    finally:
        rx.stop()


def test_control_request_is_retried_over_udp_until_answered():
    seen = []

    def on_control(msg):
        seen.append(msg["id"])
        if len(seen) < 3:
            return None  # "lost": no answer the first two times
        return {"v": [1, 0], "type": "ack", "id": msg["id"], "op": msg["op"], "result": {"frames": 15}}

    server = FakeUdpServer(on_control=on_control)
    rx = _receiver(server.port)
    rx.start()
    try:
        assert wait_for(lambda: rx.schema is not None)
        rid = rx.request_control("calibrate_neutral", {"frames": 15})
        assert wait_for(lambda: rx.control_answer(rid) is not None, timeout=10)
        assert seen == [rid, rid, rid]  # same id every time
        assert rx.control_answer(rid).result == {"frames": 15}
        assert "calibrate_neutral: ok" in format_status(rx.status())
    finally:
        rx.stop()
        server.close()


def test_control_error_answer():
    def on_control(msg):
        return {"v": [1, 0], "type": "error", "code": "unauthorized", "message": "needs token",
                "id": msg["id"], "fatal": False}

    server = FakeUdpServer(on_control=on_control)
    rx = _receiver(server.port)
    rx.start()
    try:
        assert wait_for(lambda: rx.schema is not None)
        rid = rx.request_control("calibrate_neutral")
        assert wait_for(lambda: rx.control_answer(rid) is not None)
        assert rx.control_answer(rid).code == "unauthorized"
        assert "unauthorized" in format_status(rx.status())
    finally:
        rx.stop()
        server.close()


def test_record_buffer_ranges_and_recent_mean(server):
    rx = Receiver(ReceiverConfig(port=server.port), record_capacity=5)
    rx.start()
    try:
        assert wait_for(lambda: rx.schema is not None)
        rx.record.arm()
        rx.ranges.start()
        for seq in range(1, 9):
            server.send(frame_map(seq, {"mouth_open": seq / 10.0, "brow_l_raise": -seq / 10.0}))
        assert wait_for(lambda: rx.status().last_seq == 8)
        assert len(rx.record) == 5 and rx.record.overflow == 3
        assert "buffer full" in format_status(rx.status())
        assert [f.seq for f in rx.record.frames()] == [1, 2, 3, 4, 5]
        assert rx.record.stop() == 5 and not rx.record.armed
        ranges = rx.ranges.stop()
        assert ranges["mouth_open"] == pytest.approx((0.1, 0.8)) and ranges["brow_l_raise"] == pytest.approx((-0.8, -0.1))
        means, n = rx.recent_channels_mean(seconds=30.0)
        assert n == 8 and means["mouth_open"] == pytest.approx(0.45)
    finally:
        rx.stop()


# ------------------------------------------------------------------------ websocket receiver


def test_websocket_transport_against_the_websockets_package():
    from websockets.sync.server import serve

    got = []
    done = threading.Event()

    def handler(conn):
        conn.send(pack(hello_map(session="ws-1")))
        sub = msgpack.unpackb(conn.recv(timeout=5))
        got.append(sub)
        conn.ping(b"hi")
        for seq in range(1, 4):
            conn.send(pack(frame_map(seq, {"mouth_open": 0.25 * seq})))
        conn.send("a text message the client must ignore")
        big = frame_map(4, {"mouth_open": 0.9})
        big["pad"] = "p" * 70000  # > 64 KiB: 64-bit length form
        conn.send(pack(big))
        done.wait(10)

    with serve(handler, "127.0.0.1", 0) as srv:
        port = srv.socket.getsockname()[1]
        t = threading.Thread(target=srv.serve_forever, daemon=True)
        t.start()
        rx = Receiver(ReceiverConfig(transport="ws", port=port))
        rx.start()
        try:
            assert wait_for(lambda: rx.status().last_seq == 4)
            assert got[0]["type"] == "subscribe" and got[0]["client"].startswith("c4d-plugin/")
            assert rx.latest().frame.channels["mouth_open"] == pytest.approx(0.9)
            assert rx.status().phase == "connected" and rx.status().transport == "ws"
        finally:
            done.set()
            rx.stop()
            srv.shutdown()
