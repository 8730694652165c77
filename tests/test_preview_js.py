"""The preview page's JavaScript, unit-tested in real headless Chromium (no server needed).

- server/web/msgpack.js against protocol/vectors/ (decode == the JSON, re-encode == the bytes,
  invalid vectors rejected with the protocol's code) and against Python's msgpack for every
  format boundary;
- server/web/hsv.js against OpenCV: pixel HSV conversion, the marker mask and the clicked-pixel
  colour sampling (server/tracking/markers/profile.py ``profile_from_sample``).

Skips when /usr/bin/chromium or the playwright package is missing (tests/run.sh installs both).
"""

from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import Any, Iterator

import cv2
import msgpack
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
WEB = ROOT / "server" / "web"
VECTORS = ROOT / "protocol" / "vectors"
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]

if not CHROMIUM.exists():
    pytest.skip(f"{CHROMIUM} not found (Debian package 'chromium'; tests/run.sh installs it)",
                allow_module_level=True)
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")

# JS helpers evaluated in the page: bytes <-> base64, values <-> the vectors' JSON form.
JS_HELPERS = r"""
window.T = {
  fromB64: (s) => Uint8Array.from(atob(s), (c) => c.charCodeAt(0)),
  toB64: (b) => { let s = ""; for (const x of b) s += String.fromCharCode(x); return btoa(s); },
  hex: (b) => Array.from(b, (x) => x.toString(16).padStart(2, "0")).join(""),
  toJson: (v) => {
    if (v instanceof Uint8Array) return { "$bin": T.hex(v) };
    if (Array.isArray(v)) return v.map(T.toJson);
    if (v && typeof v === "object") { const o = {}; for (const k of Object.keys(v)) o[k] = T.toJson(v[k]); return o; }
    return v;
  },
  fromJson: (v) => {
    if (Array.isArray(v)) return v.map(T.fromJson);
    if (v && typeof v === "object") {
      if (Object.keys(v).length === 1 && typeof v["$bin"] === "string") {
        const h = v["$bin"]; const b = new Uint8Array(h.length / 2);
        for (let i = 0; i < b.length; i++) b[i] = parseInt(h.substr(2 * i, 2), 16);
        return b;
      }
      const o = {}; for (const k of Object.keys(v)) o[k] = T.fromJson(v[k]); return o;
    }
    return v;
  },
};
"""


@pytest.fixture(scope="module")
def page() -> Iterator[Any]:
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            pg = browser.new_page()
            errors: list[str] = []
            pg.on("pageerror", lambda e: errors.append(str(e)))
            pg.set_content("<!doctype html><html><body></body></html>")
            pg.add_script_tag(path=str(WEB / "msgpack.js"))
            pg.add_script_tag(path=str(WEB / "hsv.js"))
            pg.add_script_tag(content=JS_HELPERS)
            yield pg
            assert not errors, f"JavaScript errors: {errors}"
        finally:
            browser.close()


def _from_json(v: Any) -> Any:
    """The vectors' JSON form -> what Python msgpack decodes ({"$bin": hex} -> bytes)."""
    if isinstance(v, dict):
        if set(v) == {"$bin"}:
            return bytes.fromhex(v["$bin"])
        return {k: _from_json(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_from_json(x) for x in v]
    return v


def _manifest() -> dict[str, Any]:
    return json.loads((VECTORS / "manifest.json").read_text())


# ---------------------------------------------------------------------------------- msgpack


def test_msgpack_valid_vectors(page: Any) -> None:
    vecs = []
    for v in _manifest()["valid"]:
        vecs.append({"name": v["name"], "b64": base64.b64encode((VECTORS / v["file"]).read_bytes()).decode(),
                     "json": json.loads((VECTORS / v["json"]).read_text())})
    assert len(vecs) >= 10
    out = page.evaluate("""(vecs) => vecs.map((v) => {
        const bytes = T.fromB64(v.b64);
        const r = { name: v.name };
        try {
          r.decoded = T.toJson(FRMsgpack.decodeMessage(bytes));
          r.roundtrip = T.toB64(FRMsgpack.encode(FRMsgpack.decode(bytes, { wrapFloats: true })));
          r.fromJson = T.toB64(FRMsgpack.encode(T.fromJson(v.json)));
        } catch (e) { r.error = String(e); }
        return r;
      })""", vecs)
    for vec, res in zip(vecs, out):
        name = vec["name"]
        assert "error" not in res, f"{name}: {res.get('error')}"
        assert res["decoded"] == vec["json"], f"{name}: decoded value differs from {name}.json"
        original = base64.b64decode(vec["b64"])
        assert base64.b64decode(res["roundtrip"]) == original, f"{name}: re-encoding changed the bytes"
        # from the plain JSON (no float markers): integral floats become ints, values stay equal
        assert msgpack.unpackb(base64.b64decode(res["fromJson"]), raw=False) == _from_json(vec["json"]), name


#: codes the page's decoder itself produces (envelope and msgpack level); the others
#: (per-type validation such as a frame without seq) are the receiver's schema checks.
ENVELOPE_CODES = {"malformed", "too_large", "version_mismatch"}


def test_msgpack_invalid_vectors(page: Any) -> None:
    vecs = [{"name": v["name"], "error": v["error"], "max_size": v.get("max_size", 0),
             "b64": base64.b64encode((VECTORS / v["file"]).read_bytes()).decode()} for v in _manifest()["invalid"]]
    out = page.evaluate("""(vecs) => vecs.map((v) => {
        try { const m = FRMsgpack.decodeMessage(T.fromB64(v.b64), { maxSize: v.max_size });
              return { ok: true, type: m.type }; }
        catch (e) { return { ok: false, code: e.code || null, cls: e.name, text: String(e) }; }
      })""", vecs)
    checked = 0
    for vec, res in zip(vecs, out):
        if vec["error"] in ENVELOPE_CODES or vec["name"] == "no_version":
            assert not res["ok"], f"{vec['name']}: accepted, expected {vec['error']}"
            assert res["code"] == vec["error"], f"{vec['name']}: {res}"
            assert res["cls"] == "MsgpackError"
            checked += 1
        else:  # a well-formed map: the page decodes it and leaves schema checks to the message handlers
            assert res["ok"] and isinstance(res["type"], str), f"{vec['name']}: {res}"
    assert checked >= 10


def test_msgpack_format_boundaries_match_python(page: Any) -> None:
    ints = [0, 1, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**53 - 1,
            -1, -32, -33, -128, -129, -32768, -32769, -2**31, -2**31 - 1, -(2**53 - 1)]
    strs = ["", "a" * 31, "a" * 32, "é" * 200, "b" * 256, "c" * 65536, "ünïcødé ✓"]
    cases: list[Any] = [*ints, *strs, None, True, False, 0.5, -2.25, 1e-3, 3.4e38,
                        list(range(15)), list(range(16)), list(range(70000)),
                        {f"k{i}": i for i in range(15)}, {f"k{i}": i for i in range(16)},
                        {"nested": [{"a": [1, [2, [3]]]}], "x": None}]
    out = page.evaluate("(cases) => cases.map((c) => T.toB64(FRMsgpack.encode(c)))", cases)
    for case, b64 in zip(cases, out):
        got = base64.b64decode(b64)
        want = msgpack.packb(case, use_bin_type=True, use_single_float=True)
        assert got == want, f"encode({str(case)[:60]}): {got[:16].hex()} != {want[:16].hex()}"
        # and the page decodes Python's bytes back to the same value (float32 rounding aside)
        back = page.evaluate("(b) => T.toJson(FRMsgpack.decode(T.fromB64(b)))", base64.b64encode(want).decode())
        expected = msgpack.unpackb(want, raw=False)
        assert back == expected
    # bin of every length class
    for n in (0, 255, 256, 70000):
        blob = bytes(range(256)) * (n // 256) + bytes(n % 256)
        b64 = page.evaluate("(b) => T.toB64(FRMsgpack.encode(T.fromB64(b)))", base64.b64encode(blob).decode())
        assert base64.b64decode(b64) == msgpack.packb(blob, use_bin_type=True)


def test_msgpack_rejects_without_crashing(page: Any) -> None:
    """Random truncations and byte flips of real messages: decoded or MsgpackError, nothing else."""
    rng = np.random.default_rng(7)
    good = [(VECTORS / v["file"]).read_bytes() for v in _manifest()["valid"]]
    blobs = []
    for data in good:
        for _ in range(20):
            b = bytearray(data)
            if rng.random() < 0.5:
                b = b[: int(rng.integers(0, len(b)))]
            else:
                for _ in range(int(rng.integers(1, 4))):
                    b[int(rng.integers(0, len(b)))] = int(rng.integers(0, 256))
            blobs.append(base64.b64encode(bytes(b)).decode())
    out = page.evaluate("""(blobs) => blobs.map((b) => {
        try { FRMsgpack.decodeMessage(T.fromB64(b), { maxSize: 1 << 20 }); return "ok"; }
        catch (e) { return e.name === "MsgpackError" ? "rejected:" + e.code : "CRASH " + e; }
      })""", blobs)
    crashes = [r for r in out if r.startswith("CRASH")]
    assert not crashes, crashes[:5]
    assert any(r.startswith("rejected:malformed") for r in out)


# ---------------------------------------------------------------------------------- HSV


def test_rgb_to_hsv_matches_opencv(page: Any) -> None:
    rng = np.random.default_rng(1)
    px = rng.integers(0, 256, size=(3000, 3), dtype=np.uint8)
    edge = np.array([[0, 0, 0], [255, 255, 255], [255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 0, 1],
                     [1, 0, 255], [128, 128, 128], [255, 254, 0], [20, 100, 210]], dtype=np.uint8)
    rgb = np.concatenate([px, edge])
    want = cv2.cvtColor(rgb[None, :, ::-1].copy(), cv2.COLOR_BGR2HSV)[0].astype(int)
    got = np.array(page.evaluate("(px) => px.map((p) => FRHsv.rgbToHsv(p[0], p[1], p[2]))", rgb.tolist()))
    dh = np.abs(got[:, 0] - want[:, 0])
    dh = np.minimum(dh, 180 - dh)  # hue is circular
    assert dh.max() <= 1, f"hue differs by up to {dh.max()}"
    assert np.abs(got[:, 1] - want[:, 1]).max() <= 1
    assert np.array_equal(got[:, 2], want[:, 2])
    assert (dh == 0).mean() > 0.95


def _image_data(page: Any, rgb: np.ndarray) -> None:
    h, w = rgb.shape[:2]
    rgba = np.dstack([rgb, np.full((h, w), 255, np.uint8)])
    page.evaluate("""([b64, w, h]) => {
        window.IMG = new ImageData(new Uint8ClampedArray(T.fromB64(b64).buffer), w, h);
      }""", [base64.b64encode(rgba.tobytes()).decode(), w, h])


def test_mask_matches_opencv(page: Any) -> None:
    from server.tracking.markers.blobs import color_mask
    from server.tracking.markers.profile import MarkerColor

    rng = np.random.default_rng(2)
    bgr = rng.integers(0, 256, size=(60, 80, 3), dtype=np.uint8)
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    colors = [MarkerColor(name="blue", lo=(96, 130, 50), hi=(124, 255, 255)),
              MarkerColor(name="red", lo=(170, 100, 60), hi=(8, 255, 255))]  # hue wraps around 0
    want = np.zeros(bgr.shape[:2], bool)
    for c in colors:
        want |= color_mask(hsv, c) > 0
    _image_data(page, bgr[:, :, ::-1])
    res = page.evaluate("""(colors) => {
        const dst = new ImageData(IMG.width, IMG.height);
        const n = FRHsv.maskImage(IMG, dst, colors);
        const on = []; for (let k = 0; k < dst.data.length; k += 4) on.push(dst.data[k] === 255 ? 1 : 0);
        return { n, on };
      }""", [c.model_dump() for c in colors])
    got = np.array(res["on"], bool).reshape(want.shape)
    assert res["n"] == int(got.sum())
    assert want.sum() > 100  # the random image has pixels of both colours
    agree = (got == want).mean()
    assert agree > 0.995, f"mask agreement {agree:.4f}"  # rounding at the hue/saturation edges only


def test_sample_color_matches_profile_from_sample(page: Any) -> None:
    from server.tracking.markers.profile import ProfileError, profile_from_sample

    rng = np.random.default_rng(3)
    bgr = np.empty((40, 60, 3), np.uint8)
    bgr[:] = (120, 150, 200)  # skin-ish background
    cv2.circle(bgr, (20, 20), 6, (210, 100, 20), -1)  # blue sticker
    cv2.circle(bgr, (45, 20), 6, (40, 40, 220), -1)  # red sticker (hue near 0: wraps)
    bgr = np.clip(bgr.astype(int) + rng.integers(-12, 13, size=bgr.shape), 0, 255).astype(np.uint8)
    _image_data(page, bgr[:, :, ::-1])
    for x, y in [(20, 20), (22, 19), (45, 20)]:
        want = profile_from_sample(bgr, x, y).colors[0]
        got = page.evaluate("([x, y]) => FRHsv.sampleColor(IMG, x, y, 3)", [x, y])
        for k in range(3):
            assert abs(got["lo"][k] - want.lo[k]) <= 2, (x, y, got, want)
            assert abs(got["hi"][k] - want.hi[k]) <= 2, (x, y, got, want)
    # grey background: both refuse with a reason
    with pytest.raises(ProfileError):
        profile_from_sample(np.full((20, 20, 3), 128, np.uint8), 10, 10)
    err = page.evaluate("""() => { const g = new ImageData(20, 20); g.data.fill(128);
        try { FRHsv.sampleColor(g, 10, 10, 3); return null; } catch (e) { return e.message; } }""")
    assert err and "not a saturated colour" in err
    err = page.evaluate("() => { try { FRHsv.sampleColor(IMG, 500, 5, 3); return null; } catch (e) { return e.message; } }")
    assert err and "outside" in err
