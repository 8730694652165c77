"""C4D plugin end to end: the adapter (fake c4d) fed by a server, its parameter writes compared with the
synthetic actor's scripted mouth and brows.

1. ``test_fake_server_script``: a tiny UDP server sends the actor's script values as channels (no
   tracker in between): the Pose Morph strengths must equal the ARKit formula of the script, and the
   bake must reproduce it at document frames.
2. ``test_real_server_synthetic``: ``python -m server --source synthetic`` (the real server and
   tracker) over UDP on free loopback ports; after a local "set neutral" the strengths must follow
   the script's brow and mouth events.  Skipped when server/cli/serve.py is absent.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fake_c4d import c4d_fake
from fake_c4d.fake_server import T0, FakeUdpServer, frame_map, wait_for
from fake_c4d.scene import Scene, adapter, load_plugin

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.timeout(120)


def _clamp01(x: float) -> float:
    return min(1.0, max(0.0, x))


@pytest.fixture
def plugin():
    c4d, module = load_plugin()
    yield c4d, module
    module.PluginMessage(c4d.C4DPL_ENDPROGRAM, None)


def _actor():
    pytest.importorskip("cv2")
    from server.sources.synthetic import SyntheticActor

    return SyntheticActor(640, 480, 30.0, seed=0)


def test_fake_server_script(plugin):
    c4d, _ = plugin
    actor = _actor()
    _, truth0 = actor.render(40)  # the truth a render reports is the script's parameters
    assert truth0.params["mouth_open"] == pytest.approx(actor.script_params(40)["mouth_open"])
    server = FakeUdpServer()
    try:
        s = Scene(c4d)
        s.tag[s.ids.FR_UDP_PORT] = server.port
        s.press(s.ids.FR_CONNECT)
        assert server.wait_client()
        rx = adapter("bridge").BRIDGE.receiver
        assert wait_for(lambda: rx.schema is not None)
        s.press(s.ids.FR_REC_ARM)
        worst = 0.0
        for i in range(0, 7 * 30, 3):  # brows 1..5.4 s, mouth 5.6..6.8 s
            p = actor.script_params(i)
            ch = {k: p[k] for k in ("mouth_open", "mouth_wide", "brow_l_raise", "brow_r_raise")}
            server.send(frame_map(i, ch, t_cap=T0 + i * 33_333, t=i / 30.0))
            assert wait_for(lambda: rx.latest().frame is not None and rx.latest().frame.seq == i)
            s.execute()
            expect = {"jawOpen": _clamp01(p["mouth_open"]), "browOuterUpLeft": _clamp01(p["brow_l_raise"]),
                      "browOuterUpRight": _clamp01(p["brow_r_raise"]), "browDownLeft": _clamp01(-p["brow_l_raise"]),
                      "browInnerUp": _clamp01(0.5 * (p["brow_l_raise"] + p["brow_r_raise"])),
                      "mouthPucker": _clamp01(-p["mouth_wide"])}
            for name, v in expect.items():
                worst = max(worst, abs(s.pm.strength(name) - v))
        assert worst < 1e-6  # float32 on the wire
        s.press(s.ids.FR_REC_STOP)
        s.doc.fps = 30
        s.press(s.ids.FR_BAKE)
        track = [t for t in s.pm.GetCTracks() if t.descid.key() == s.pm.GetMorphID(1).key()][0]
        keys = track.GetCurve().keys
        assert len(keys) == 208  # frames 0..207 (every 3rd source frame recorded, resampled per frame)
        for k in keys[::10]:
            f = k.time.GetFrame(30)
            if f % 3 == 0:  # a recorded frame: exact; in between: linear interpolation
                assert k.value == pytest.approx(_clamp01(actor.script_params(f)["mouth_open"]), abs=1e-6)
    finally:
        server.close()


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _mean(xs):
    xs = list(xs)
    return sum(xs) / len(xs) if xs else float("nan")


def _corr(a, b):
    ma, mb = _mean(a), _mean(b)
    cov = sum((x - ma) * (y - mb) for x, y in zip(a, b))
    va = sum((x - ma) ** 2 for x in a) ** 0.5
    vb = sum((y - mb) ** 2 for y in b) ** 0.5
    return cov / (va * vb) if va and vb else 0.0


@pytest.mark.slow
def test_real_server_synthetic(plugin):
    if not (ROOT / "server" / "cli" / "serve.py").is_file():
        pytest.skip("server/cli/serve.py is absent: the real server is not built yet")
    actor = _actor()
    c4d, _ = plugin
    ws_port, udp_port = _free_port(socket.SOCK_STREAM), _free_port(socket.SOCK_DGRAM)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "server", "--source", "synthetic", "--ws-port", str(ws_port),
                             "--udp-port", str(udp_port), "--log-level", "WARNING"], cwd=str(ROOT), env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        s = Scene(c4d)
        s.tag[s.ids.FR_UDP_PORT] = udp_port
        s.tag[s.ids.FR_NEUTRAL_MODE] = s.ids.FR_NEUTRAL_LOCAL
        s.press(s.ids.FR_CONNECT)
        bridge = adapter("bridge").BRIDGE
        rx = bridge.receiver
        if not wait_for(lambda: rx.latest().frame is not None, timeout=40):
            proc.terminate()
            pytest.fail("no frame from the real server: %s" % proc.communicate(timeout=10)[1][-2000:])
        period = actor.duration

        def t_loop() -> float:
            return rx.latest().frame.t % period

        # local neutral from the script's neutral start (0..0.5 s: brows and mouth at rest)
        assert wait_for(lambda: 0.1 < t_loop() < 0.45, timeout=period + 10, step=0.005)
        assert wait_for(lambda: t_loop() >= 0.45, timeout=5, step=0.005)
        s.press(s.ids.FR_SET_NEUTRAL)
        assert "local neutral" in s.tag[s.ids.FR_CALIB_INFO]
        s.press(s.ids.FR_REC_ARM)
        samples = []
        last = -1
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            snap = rx.latest()
            if snap.version != last and snap.frame is not None:
                last = snap.version
                t = snap.frame.t % period
                if t >= 7.0:
                    break
                s.execute()
                if snap.frame.tracking:
                    samples.append((t, {n: s.pm.strength(n) or 0.0 for n in
                                        ("jawOpen", "browOuterUpLeft", "browOuterUpRight", "browDownLeft")}))
            time.sleep(0.005)
        s.press(s.ids.FR_REC_STOP)
        assert len(samples) > 60, "too few tracked frames (%d)" % len(samples)
        assert s.tag[s.ids.FR_STATUS].startswith("connected (udp 127.0.0.1:%d)" % udp_port)

        def window(name, t0, t1):
            return _mean(v[name] for t, v in samples if t0 <= t <= t1)

        # both brows up (1.0-2.0 s), left only (2.2-3.2), right only (3.4-4.4), both down (4.6-5.4)
        for name in ("browOuterUpLeft", "browOuterUpRight"):  # raised well above the rest before 1.0 s
            assert window(name, 1.3, 1.8) > window(name, 0.5, 0.9) + 0.1, name
        assert window("browOuterUpLeft", 2.5, 3.0) > window("browOuterUpRight", 2.5, 3.0) + 0.1
        assert window("browOuterUpRight", 3.7, 4.2) > window("browOuterUpLeft", 3.7, 4.2) + 0.1
        assert window("browDownLeft", 4.9, 5.2) > 0.15
        # mouth open 5.6-6.8 s, closed before
        assert window("jawOpen", 5.9, 6.5) > 0.3
        assert window("jawOpen", 0.5, 5.4) < 0.1
        truth = [actor.script_params(int(round(t * 30)))["mouth_open"] for t, _ in samples]
        assert _corr([v["jawOpen"] for _, v in samples], truth) > 0.8
        # the recording bakes into keys for every mapped morph
        s.press(s.ids.FR_BAKE)
        assert "baked" in s.tag[s.ids.FR_REC_INFO]
        assert len(s.pm.GetCTracks()) >= 4 and all(t.GetCurve().GetKeyCount() > 30 for t in s.pm.GetCTracks())
        assert s.doc.undo_depth == 0 and not [e for e in c4d_fake.log("CTrack") if e[1] != "Pose Morph"]
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
