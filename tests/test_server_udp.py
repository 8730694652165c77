"""The UDP transport against an in-process server (fake source + fake tracker, free ports)."""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Any

import msgpack
import pytest

from protocol.codec import decode
from server.hub.testing import FakeTracker, running_server
from server.sources.fake import FakeSource

pytestmark = pytest.mark.timeout(60)

V = [1, 0]


def pk(obj: dict[str, Any]) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


class Client(asyncio.DatagramProtocol):
    """A UDP client endpoint collecting every datagram (and checking the 1200-byte limit)."""

    def __init__(self) -> None:
        self.queue: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
        self.sizes: list[int] = []
        self.transport: Any = None

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.sizes.append(len(data))
        self.queue.put_nowait(msgpack.unpackb(data, raw=False))

    def send(self, obj: dict[str, Any] | bytes) -> None:
        self.transport.sendto(obj if isinstance(obj, bytes) else pk(obj))

    async def until(self, pred: Any, timeout: float = 5.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError("expected datagram did not arrive")
            msg = await asyncio.wait_for(self.queue.get(), left)
            if pred(msg):
                return msg

    async def quiet(self, seconds: float) -> list[dict[str, Any]]:
        """Everything that arrives within ``seconds``."""
        out = []
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            try:
                out.append(await asyncio.wait_for(self.queue.get(), left))
            except asyncio.TimeoutError:
                break
        return out


async def client(server: Any) -> Client:
    loop = asyncio.get_running_loop()
    _, proto = await loop.create_datagram_endpoint(Client, remote_addr=("127.0.0.1", server.udp_port))
    return proto


def run(coro: Any) -> Any:
    return asyncio.run(coro)


SUB = {"v": V, "type": "subscribe", "client": "udp-test"}


def test_subscribe_hello_frames_renew_unsubscribe() -> None:
    async def main() -> None:
        async with running_server(source=FakeSource(fps=60), tracker=FakeTracker()) as server:
            c = await client(server)
            c.send(SUB)
            hello = await c.until(lambda m: m["type"] == "hello")
            assert hello["udp_ttl"] == 5.0
            frames = [await c.until(lambda m: m["type"] == "frame") for _ in range(10)]
            for f in frames:
                decode(pk(f), max_size=1200)
            assert frames[-1]["seq"] > frames[0]["seq"]
            await c.until(lambda m: m["type"] == "state")
            c.send(SUB)  # renewal: answered by hello again, still one subscriber
            await c.until(lambda m: m["type"] == "hello")
            assert server.hub.count("udp") == 1
            c.send({"v": V, "type": "unsubscribe"})
            await asyncio.sleep(0.2)
            assert server.hub.count("udp") == 0
            late = await c.quiet(0.3)
            assert not [m for m in late if m["type"] == "frame" and m["seq"] > frames[-1]["seq"] + 40]
            assert max(c.sizes) <= 1200
    run(main())


def test_subscription_expires_without_renewal() -> None:
    async def main() -> None:
        async with running_server(source=FakeSource(fps=30), tracker=FakeTracker(), udp_ttl=0.6) as server:
            c = await client(server)
            c.send(SUB)
            await c.until(lambda m: m["type"] == "frame")
            assert server.hub.count("udp") == 1
            await asyncio.sleep(1.0)
            assert server.hub.count("udp") == 0
            await c.quiet(0.2)  # drain what was in flight
            assert not [m for m in await c.quiet(0.5) if m["type"] == "frame"]
    run(main())


def test_expiries_and_kernel_drops_are_counted() -> None:
    """A subscription that expires is counted (it was a log line only), and on Linux so are the
    datagrams the kernel dropped because the socket's buffer was full (a flood drowned subscribers'
    renewals); the socket asks for a larger buffer than Linux's default 208 KiB."""
    import sys

    from server.transports import udp as udp_module

    async def main() -> None:
        async with running_server(source=FakeSource(fps=30), tracker=FakeTracker(), udp_ttl=0.6) as server:
            c = await client(server)
            c.send(SUB)
            await c.until(lambda m: m["type"] == "frame")
            await asyncio.sleep(1.0)
            status = server.hub.status()
            assert status["dropped"]["udp_subscriptions_expired"] == 1
            if sys.platform.startswith("linux"):
                assert server.udp.rcvbuf >= 256 * 1024            # (the kernel may cap the 4 MiB asked for)
                assert status["dropped"]["udp_kernel"] == 0 == server.udp.kernel_drops()
            assert udp_module.RCVBUF_BYTES >= 1024 * 1024
    run(main())


def test_bad_datagrams_answered() -> None:
    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker()) as server:
            c = await client(server)
            cases = [
                (b"\xc1", "malformed"),
                (pk(SUB)[:-4], "malformed"),                 # truncated
                (pk(SUB) + b"\x01", "malformed"),            # trailing bytes
                (pk({"v": V, "type": "subscribe", "client": "x" * 1500}), "too_large"),  # oversized datagram
                (pk({"v": V, "type": "nonsense"}), "unknown_type"),
                (pk({"v": V, "type": "hello"}), "bad_message"),  # a server message from a client
                (pk({"v": V, "type": "control", "id": 9, "op": "warp", "args": {}}), "unknown_op"),
            ]
            for data, code in cases:
                c.send(data)
                err = await c.until(lambda m: m["type"] == "error")
                assert err["code"] == code, (data[:20], err)
            c.send({"v": [3, 1], "type": "subscribe"})
            err = await c.until(lambda m: m["type"] == "error")
            assert err["code"] == "version_mismatch" and err["fatal"] is True
            assert server.hub.count("udp") == 0
            # still serving: a good subscribe works from the same socket
            c.send(SUB)
            await c.until(lambda m: m["type"] == "frame")
    run(main())


def test_subscribe_flood_rate_limited_and_capped() -> None:
    async def main() -> None:
        async with running_server(source=FakeSource(fps=30), tracker=FakeTracker(), udp_subscribe_rate=5,
                                  udp_subscribe_burst=5, udp_max_subscribers=8) as server:
            flooder = await client(server)
            for _ in range(200):
                flooder.send(SUB)
            got = await flooder.quiet(0.5)
            hellos = [m for m in got if m["type"] == "hello"]
            limited = [m for m in got if m["type"] == "error" and m["code"] == "rate_limited"]
            assert 1 <= len(hellos) <= 10  # the burst of 5, plus what refilled meanwhile
            assert 1 <= len(limited) <= 16  # error replies are rate-limited too (no amplification)
            assert server.udp.stats["rate_limited"] >= 150
            # many addresses: the subscriber count is capped
            others = [await client(server) for _ in range(12)]
            for o in others:
                o.send(SUB)
            await asyncio.sleep(0.3)
            assert server.hub.count("udp") == 8
            refused = 0
            for o in others:
                for m in await o.quiet(0.05):
                    refused += m["type"] == "error" and "maximum" in m.get("message", "")
            assert refused == 12 - 7
            # a normal client on its own address is still served
            assert server.hub.count("udp") == 8
            for o in others:
                o.transport.close()
    run(main())


def test_control_idempotent_by_id_and_token() -> None:
    async def main() -> None:
        tracker = FakeTracker()
        async with running_server(source=FakeSource(), tracker=tracker, token="tok") as server:
            c = await client(server)
            req = {"v": V, "type": "control", "id": 77, "op": "calibrate_neutral", "args": {"frames": 5}}
            c.send(req)
            err = await c.until(lambda m: m["type"] == "error")
            assert err["code"] == "unauthorized" and err["id"] == 77
            req2 = dict(req, id=78, token="tok")
            for _ in range(4):  # a client retrying the same request
                c.send(req2)
            acks = [m for m in await c.quiet(0.5) if m["type"] == "ack"]
            assert 1 <= len(acks) <= 4 and all(a["id"] == 78 for a in acks)
            assert [call for call in tracker.calls if call[0] == "calibrate_neutral"] == [("calibrate_neutral", (5,))]
            c.send(req2)  # a late retry gets the same answer again, the op still runs once
            ack = await c.until(lambda m: m["type"] == "ack")
            assert ack["id"] == 78 and ack["result"] == {"frames": 5}
            assert len([call for call in tracker.calls if call[0] == "calibrate_neutral"]) == 1
            c.send({"v": V, "type": "control", "id": 79, "op": "preview", "args": {"on": True}, "token": "tok"})
            err = await c.until(lambda m: m["type"] == "error")
            assert err["code"] == "bad_request" and "WebSocket" in err["message"]
            c.send({"v": V, "type": "control", "id": 80, "op": "get_status", "args": {}, "token": "tok"})
            ack = await c.until(lambda m: m["type"] == "ack")
            assert ack["result"]["state"] in ("tracking", "searching")
            assert max(c.sizes) <= 1200
    run(main())


def test_read_token_required() -> None:
    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker(), token="tok",
                                  allow_anonymous_read=False) as server:
            c = await client(server)
            c.send(SUB)
            err = await c.until(lambda m: m["type"] == "error")
            assert err["code"] == "unauthorized" and err["fatal"]
            assert server.hub.count("udp") == 0
            c.send(dict(SUB, token="tok"))
            await c.until(lambda m: m["type"] == "frame")
    run(main())


def test_hello_fits_a_datagram_even_with_a_long_source_name() -> None:
    """(v1.1's four channels and six ARKit names took the hello from 890 to 1075 bytes with a short
    source: the shortened source is what keeps it under 1200, with every name still listed.)"""
    from protocol.names import ARKIT_NAMES, CHANNEL_NAMES

    async def main() -> None:
        src = FakeSource(description="video:" + "a-very-long-file-name-" * 30 + ".mp4")
        async with running_server(source=src, tracker=FakeTracker()) as server:
            c = await client(server)
            c.send(SUB)
            hello = await c.until(lambda m: m["type"] == "hello")
            assert hello["streams"][0]["source"].startswith("video:a-very-long")
            assert hello["channels"] == list(CHANNEL_NAMES)
            assert [a[0] for a in hello["arkit"]] == list(ARKIT_NAMES)
            assert max(c.sizes) <= 1200
    run(main())


def test_state_fits_a_datagram_with_long_error_text() -> None:
    class Wordy(FakeTracker):
        def process(self, frame: Any, t: float) -> Any:
            raise RuntimeError("é" * 2000)  # 4000 bytes of UTF-8

    async def main() -> None:
        src = FakeSource(description="camera:" + "ü" * 300)
        async with running_server(source=src, tracker=Wordy()) as server:
            c = await client(server)
            c.send(SUB)
            st = await c.until(lambda m: m["type"] == "state" and m["state"] == "error")
            assert st["text"].startswith("tracking failed: RuntimeError: ééé")
            assert max(c.sizes) <= 1200
    run(main())


def test_rate_tables_forget_idle_addresses() -> None:
    from server.transports.udp import BucketTable

    table = BucketTable(rate=10.0, burst=20.0, size=100)
    for i in range(50):
        assert table.allow(("127.0.0.1", 1000 + i), now=0.0)
    assert len(table) == 50
    assert table.allow(("127.0.0.1", 5000), now=1.0)  # within the refill time: all kept
    assert len(table) == 51
    assert table.allow(("127.0.0.1", 6000), now=3.0)  # 2 s = burst / rate later: idle ones dropped
    assert len(table) == 2
    for i in range(300):  # never more than ``size``
        table.allow(("127.0.0.2", i), now=3.0)
    assert len(table) == 100



# ---- reporting: refusals and invalid datagrams in the status and the log; answers too big ----

def freeze_logs(server: Any, t: float = 1000.0) -> None:
    """Every log limiter on one frozen clock (one window: what is summarised does not depend on timing)."""
    for part in (server.hub, server.ws, server.udp):
        part.log_clock = lambda: t


def test_refusals_and_invalid_datagrams_are_in_the_status_and_logged(caplog: Any) -> None:
    """Before: rejected / rate_limited / full / errors_suppressed were in no status, and the refusals
    and invalid datagrams in no log."""
    caplog.set_level(logging.INFO, logger="server")

    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker(), udp_max_subscribers=1,
                                  udp_subscribe_rate=1, udp_subscribe_burst=2) as server:
            freeze_logs(server)
            a, b = await client(server), await client(server)
            for _ in range(4):
                a.send(b"\xc1\xc1")  # not msgpack
            a.send(pk({"v": V, "type": "subscribe", "client": 5}))  # a field of the wrong type
            for _ in range(4):
                await a.until(lambda m: m["type"] == "error" and m["code"] == "malformed")
            await a.until(lambda m: m["type"] == "error" and m["code"] == "bad_message")
            a.send(SUB)
            await a.until(lambda m: m["type"] == "hello")
            b.send(SUB)  # beyond --udp-max-subscribers
            await b.until(lambda m: m["type"] == "error" and "maximum" in m["message"])
            for _ in range(30):  # a subscribe flood
                a.send(SUB)
            await a.until(lambda m: m["type"] == "error" and m["code"] == "rate_limited")
            await a.quiet(0.2)
            stats = server.udp.stats
            a.send({"v": V, "type": "control", "id": 5, "op": "get_status"})
            ack = await a.until(lambda m: m["type"] == "ack" and m["id"] == 5)
            for st in (ack["result"], server.hub.status()):
                assert st["refused"]["udp_max_subscribers"] == 1
                assert st["refused"]["udp_rate_limited"] == stats["rate_limited"] >= 20
                assert st["client_errors"]["udp"] == {"malformed": 4, "bad_message": 1}
                assert st["client_errors"]["udp_rejected"] == 5
                assert st["dropped"]["udp_error_replies"] == stats["errors_suppressed"] > 0
            line = server.status_line()
            assert "refused udp_max_subscribers 1, udp_rate_limited" in line
            assert "client errors udp (bad_message 1, malformed 4), udp_rejected 5" in line
    run(main())
    full = [m for m in caplog.messages if m.startswith("refused UDP subscriber")]
    assert len(full) == 1 and "--udp-max-subscribers" in full[0]
    limited = [m for m in caplog.messages if "rate-limited" in m]
    assert len(limited) == 2 and limited[1].startswith("UDP subscribe datagrams rate-limited")  # + its count
    invalid = [m for m in caplog.messages if m.startswith("invalid datagram from")]
    assert len(invalid) == 5 and "malformed" in invalid[0] and "bad_message" in invalid[4]


def test_answer_too_big_for_a_datagram_says_the_operation_ran() -> None:
    """Before: an answer too big for a datagram came back as ``failed`` although the operation ran.
    get_status is cut to fit instead (``truncated``); any other answer is a ``too_large`` error."""
    from protocol.messages import Ack

    colors = [{"name": f"sticker_{i:02d}", "lo": [i * 10, 100, 100], "hi": [i * 10 + 5, 255, 255]} for i in range(16)]

    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker()) as server:
            c = await client(server)
            c.send({"v": V, "type": "control", "id": 1, "op": "set_markers", "args": {"colors": colors}})
            ack = await c.until(lambda m: m["type"] in ("ack", "error") and m["id"] == 1)
            assert ack["type"] == "ack" and ack["result"] == {"colors": 16}
            c.send({"v": V, "type": "control", "id": 2, "op": "get_status"})
            st = await c.until(lambda m: m["type"] in ("ack", "error") and m["id"] == 2)
            assert st["type"] == "ack" and st["result"]["truncated"] is True
            assert st["result"]["session"] == server.hub.session and "state" in st["result"]
            assert st["result"]["lookahead"] == 0 and st["result"]["mode"] == "markers"  # kept, even at 0 (4.5)
            assert st["result"]["markers"]["name"] == "custom"  # (colours too, when they fit)
            real = server.hub.control

            async def huge(msg, peer):  # an answer no compaction is for
                if msg.op == "calibrate_neutral":
                    await real(msg, peer)
                    return Ack(id=msg.id, op=msg.op, result={"blob": "x" * 3000})
                return await real(msg, peer)

            server.hub.control = huge
            req = {"v": V, "type": "control", "id": 3, "op": "calibrate_neutral", "args": {}}
            c.send(req)
            err = await c.until(lambda m: m["type"] in ("ack", "error") and m["id"] == 3)
            assert err["type"] == "error" and err["code"] == "too_large" and err["fatal"] is False
            assert "calibrate_neutral ran" in err["message"] and "1200-byte datagram" in err["message"]
            assert "WebSocket" in err["message"]
            c.send(req)  # a retry gets the same answer
            again = await c.until(lambda m: m["type"] in ("ack", "error") and m["id"] == 3)
            assert again == err
            assert max(c.sizes) <= 1200
            full = server.hub.status()
            assert full["dropped"]["udp_answers_too_large"] == 1 and len(full["markers"]["colors"]) == 16
    run(main())


def test_open_to_the_network_udp_subscribers_need_the_token() -> None:
    """QA: with --host beyond loopback, one 21-byte anonymous subscribe made the server stream ~80 kB
    over 5 s to the datagram's source address, which UDP cannot verify (a forged address floods a
    third party). Open to the network, a UDP subscriber must present the token; the refusal is one
    small datagram. WebSocket readers may stay anonymous (TCP's handshake proves the address)."""
    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker(), token="tok",
                                  host="0.0.0.0") as server:
            c = await client(server)
            c.send(SUB)
            got = await c.quiet(0.5)
            assert [m["type"] for m in got] == ["error"]
            assert got[0]["code"] == "unauthorized" and "open to the network" in got[0]["message"]
            assert max(c.sizes) <= 2 * len(pk(SUB)) + 200  # a refusal, not a stream
            assert server.hub.count("udp") == 0
            c.send(dict(SUB, token="tok"))
            await c.until(lambda m: m["type"] == "frame")
            assert server.hub.status()["refused"]["udp_unauthorized"] == 1
    run(main())


def test_a_reused_request_id_with_another_request_is_run() -> None:
    """QA: the (address, id) answer cache returned the first answer to a different request that
    reused the id within 60 s (set_mode markerless acked as {"mode": "markers"})."""
    async def main() -> None:
        tracker = FakeTracker()
        async with running_server(source=FakeSource(), tracker=tracker) as server:
            c = await client(server)
            base = {"v": V, "type": "control", "id": 3}
            c.send(dict(base, op="set_mode", args={"mode": "markers"}))
            first = await c.until(lambda m: m["type"] in ("ack", "error"))
            c.send(dict(base, op="set_mode", args={"mode": "markers"}))  # a retry: the same answer, not re-run
            again = await c.until(lambda m: m["type"] in ("ack", "error"))
            assert again == first
            c.send(dict(base, op="set_mode", args={"mode": "markerless"}))  # same id, another request
            second = await c.until(lambda m: m["type"] in ("ack", "error"))
            assert second["type"] == "ack" and second["result"] == {"mode": "markerless"}
            assert [call for call in tracker.calls if call[0] == "set_mode"] == \
                [("set_mode", ("markers",)), ("set_mode", ("markerless",))]
    run(main())


def test_a_subscription_to_a_stream_the_server_does_not_send_is_told_so() -> None:
    """QA: subscribe streams [5] got hello and heartbeats, no frames and no word why."""
    async def main() -> None:
        async with running_server(source=FakeSource(), tracker=FakeTracker()) as server:
            c = await client(server)
            c.send(dict(SUB, streams=[5]))
            err = await c.until(lambda m: m["type"] == "error")
            assert err["code"] == "bad_message" and not err.get("fatal") and "no stream 5" in err["message"]
            assert not [m for m in await c.quiet(0.4) if m["type"] == "frame"]
            c.send(dict(SUB, streams=[0]))
            await c.until(lambda m: m["type"] == "frame")
    run(main())
