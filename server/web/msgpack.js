/* FaceRelay preview page: a small msgpack encoder/decoder (the subset protocol v1 uses).
 *
 * Decodes: nil, bool, every int format (uint/int 8-64, fixints), float32/float64, str (UTF-8,
 * strictly checked), bin (as Uint8Array views of the input), arrays, maps with string keys.
 * Rejects: extension types, the reserved byte 0xc1, truncated data, trailing bytes, non-string map
 * keys, invalid UTF-8 and nesting deeper than the protocol's limit -- all as FRMsgpack.Error with
 * code "malformed" (or "too_large" for a message over maxSize), never anything else.
 *
 * Encodes: null/undefined -> nil, booleans, safe integers (smallest format; BigInt for 64-bit),
 * other numbers as float32 (the protocol's float), FRMsgpack.Float32 / Float64 wrappers for an
 * explicit float format, strings, Uint8Array / ArrayBuffer -> bin, arrays, plain objects -> maps
 * (keys in insertion order; undefined values skipped).
 *
 * decodeMessage(bytes) additionally checks what every protocol message has: a map with
 * v = [major, minor] (major 1) and a string "type" (codes bad_message / version_mismatch).
 *
 * Exposed as the global FRMsgpack (a classic script: no module loader, no build step).
 */
(function (root) {
  "use strict";

  var PROTOCOL_MAJOR = 1;
  var MAX_DEPTH = 8; // same rule as protocol/codec.py: no value deeper than 8 below the top map

  function MsgpackError(code, message) {
    var e = new Error(code + ": " + message);
    e.name = "MsgpackError";
    e.code = code;
    e.detail = message;
    Object.setPrototypeOf(e, MsgpackError.prototype);
    return e;
  }
  MsgpackError.prototype = Object.create(Error.prototype);
  MsgpackError.prototype.constructor = MsgpackError;

  /** An explicit float32 value (encode as 0xca); decode(..., {wrapFloats: true}) produces these. */
  function Float32(value) { this.value = +value; }
  /** An explicit float64 value (encode as 0xcb). */
  function Float64(value) { this.value = +value; }

  var utf8Decoder = new TextDecoder("utf-8", { fatal: true });
  var utf8Encoder = new TextEncoder();

  function toBytes(data) {
    if (data instanceof Uint8Array) return data;
    if (data instanceof ArrayBuffer) return new Uint8Array(data);
    if (ArrayBuffer.isView(data)) return new Uint8Array(data.buffer, data.byteOffset, data.byteLength);
    throw MsgpackError("malformed", "expected bytes, got " + Object.prototype.toString.call(data));
  }

  function setKey(obj, key, value) {
    if (key === "__proto__") {
      Object.defineProperty(obj, key, { value: value, enumerable: true, writable: true, configurable: true });
    } else {
      obj[key] = value;
    }
  }

  // ------------------------------------------------------------------------------ decoding

  function Decoder(bytes, opts) {
    this.b = bytes;
    this.v = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
    this.p = 0;
    this.wrap = !!(opts && opts.wrapFloats);
    this.maxDepth = opts && typeof opts.maxDepth === "number" ? opts.maxDepth : MAX_DEPTH;
  }

  Decoder.prototype.need = function (n) {
    if (this.p + n > this.b.length) {
      throw MsgpackError("malformed", "truncated: needs " + n + " more byte(s) at offset " + this.p);
    }
  };
  Decoder.prototype.u8 = function () { this.need(1); return this.b[this.p++]; };
  Decoder.prototype.u16 = function () { this.need(2); var x = this.v.getUint16(this.p); this.p += 2; return x; };
  Decoder.prototype.u32 = function () { this.need(4); var x = this.v.getUint32(this.p); this.p += 4; return x; };

  Decoder.prototype.big = function (signed) {
    this.need(8);
    var x = signed ? this.v.getBigInt64(this.p) : this.v.getBigUint64(this.p);
    this.p += 8;
    var n = Number(x);
    return Number.isSafeInteger(n) ? n : x; // beyond 2^53: keep the exact BigInt
  };

  Decoder.prototype.str = function (n) {
    this.need(n);
    var s;
    try {
      s = utf8Decoder.decode(this.b.subarray(this.p, this.p + n));
    } catch (err) {
      throw MsgpackError("malformed", "invalid UTF-8 in a string at offset " + this.p);
    }
    this.p += n;
    return s;
  };

  Decoder.prototype.bin = function (n) {
    this.need(n);
    var out = this.b.subarray(this.p, this.p + n);
    this.p += n;
    return out;
  };

  Decoder.prototype.array = function (n, depth) {
    // every element takes at least one byte: reject impossible lengths before allocating
    this.need(n);
    var out = new Array(n);
    for (var i = 0; i < n; i++) out[i] = this.value(depth + 1);
    return out;
  };

  Decoder.prototype.map = function (n, depth) {
    this.need(2 * n);
    var out = {};
    for (var i = 0; i < n; i++) {
      var k = this.value(depth + 1);
      if (typeof k !== "string") {
        throw MsgpackError("malformed", "map key is " + (k === null ? "nil" : typeof k) + ", not a string");
      }
      setKey(out, k, this.value(depth + 1));
    }
    return out;
  };

  Decoder.prototype.f32 = function () {
    this.need(4);
    var x = this.v.getFloat32(this.p);
    this.p += 4;
    return this.wrap ? new Float32(x) : x;
  };

  Decoder.prototype.f64 = function () {
    this.need(8);
    var x = this.v.getFloat64(this.p);
    this.p += 8;
    return this.wrap ? new Float64(x) : x;
  };

  Decoder.prototype.value = function (depth) {
    if (depth > this.maxDepth) throw MsgpackError("malformed", "nested deeper than " + this.maxDepth);
    var c = this.u8();
    if (c <= 0x7f) return c;
    if (c >= 0xe0) return c - 0x100;
    if (c >= 0xa0 && c <= 0xbf) return this.str(c & 0x1f);
    if (c >= 0x90 && c <= 0x9f) return this.array(c & 0x0f, depth);
    if (c >= 0x80 && c <= 0x8f) return this.map(c & 0x0f, depth);
    var x;
    switch (c) {
      case 0xc0: return null;
      case 0xc2: return false;
      case 0xc3: return true;
      case 0xc4: return this.bin(this.u8());
      case 0xc5: return this.bin(this.u16());
      case 0xc6: return this.bin(this.u32());
      case 0xca: return this.f32();
      case 0xcb: return this.f64();
      case 0xcc: return this.u8();
      case 0xcd: return this.u16();
      case 0xce: return this.u32();
      case 0xcf: return this.big(false);
      case 0xd0: x = this.u8(); return x >= 0x80 ? x - 0x100 : x;
      case 0xd1: x = this.u16(); return x >= 0x8000 ? x - 0x10000 : x;
      case 0xd2: this.need(4); x = this.v.getInt32(this.p); this.p += 4; return x;
      case 0xd3: return this.big(true);
      case 0xd9: return this.str(this.u8());
      case 0xda: return this.str(this.u16());
      case 0xdb: return this.str(this.u32());
      case 0xdc: return this.array(this.u16(), depth);
      case 0xdd: return this.array(this.u32(), depth);
      case 0xde: return this.map(this.u16(), depth);
      case 0xdf: return this.map(this.u32(), depth);
      case 0xc1: throw MsgpackError("malformed", "reserved byte 0xc1 at offset " + (this.p - 1));
      default: // 0xc7-0xc9 ext 8/16/32, 0xd4-0xd8 fixext
        throw MsgpackError("malformed", "extension type 0x" + c.toString(16) + " at offset " + (this.p - 1)
          + " (the protocol never uses extensions)");
    }
  };

  /** bytes (Uint8Array / ArrayBuffer / view) -> value.  opts: maxSize, maxDepth, wrapFloats. */
  function decode(data, opts) {
    var bytes = toBytes(data);
    var maxSize = opts && opts.maxSize;
    if (maxSize && bytes.length > maxSize) {
      throw MsgpackError("too_large", bytes.length + " bytes exceeds the " + maxSize + "-byte limit");
    }
    if (bytes.length === 0) throw MsgpackError("malformed", "empty message");
    var d = new Decoder(bytes, opts);
    var out = d.value(0);
    if (d.p !== bytes.length) {
      throw MsgpackError("malformed", (bytes.length - d.p) + " trailing byte(s) after the message");
    }
    return out;
  }

  /** bytes -> a protocol message (a map with a compatible v and a string type). */
  function decodeMessage(data, opts) {
    var msg = decode(data, opts);
    if (msg === null || typeof msg !== "object" || Array.isArray(msg) || msg instanceof Uint8Array) {
      throw MsgpackError("malformed", "a message is a map, got " + (Array.isArray(msg) ? "an array" : typeof msg));
    }
    var v = msg.v;
    var ok = Array.isArray(v) && v.length === 2 && v.every(function (x) {
      return typeof x === "number" && Number.isInteger(x) && x >= 0 && x <= 255;
    });
    if (!ok) throw MsgpackError("bad_message", "missing or invalid 'v' (expected [major, minor])");
    if (v[0] !== PROTOCOL_MAJOR) {
      throw MsgpackError("version_mismatch", "peer speaks protocol " + v[0] + "." + v[1]
        + ", this page speaks " + PROTOCOL_MAJOR + ".x");
    }
    if (typeof msg.type !== "string") throw MsgpackError("bad_message", "missing or invalid 'type'");
    return msg;
  }

  // ------------------------------------------------------------------------------ encoding

  function Encoder() {
    this.buf = new Uint8Array(256);
    this.view = new DataView(this.buf.buffer);
    this.p = 0;
  }

  Encoder.prototype.reserve = function (n) {
    if (this.p + n <= this.buf.length) return;
    var size = this.buf.length * 2;
    while (size < this.p + n) size *= 2;
    var nb = new Uint8Array(size);
    nb.set(this.buf.subarray(0, this.p));
    this.buf = nb;
    this.view = new DataView(nb.buffer);
  };
  Encoder.prototype.u8 = function (x) { this.reserve(1); this.buf[this.p++] = x; };
  Encoder.prototype.u16 = function (x) { this.reserve(2); this.view.setUint16(this.p, x); this.p += 2; };
  Encoder.prototype.u32 = function (x) { this.reserve(4); this.view.setUint32(this.p, x); this.p += 4; };
  Encoder.prototype.raw = function (bytes) { this.reserve(bytes.length); this.buf.set(bytes, this.p); this.p += bytes.length; };

  Encoder.prototype.int = function (x) {
    if (x >= 0) {
      if (x <= 0x7f) return this.u8(x);
      if (x <= 0xff) { this.u8(0xcc); return this.u8(x); }
      if (x <= 0xffff) { this.u8(0xcd); return this.u16(x); }
      if (x <= 0xffffffff) { this.u8(0xce); return this.u32(x); }
      return this.bigint(BigInt(x));
    }
    if (x >= -32) return this.u8(x + 0x100);
    if (x >= -0x80) { this.u8(0xd0); return this.u8(x + 0x100); }
    if (x >= -0x8000) { this.u8(0xd1); return this.u16(x + 0x10000); }
    if (x >= -0x80000000) { this.u8(0xd2); this.reserve(4); this.view.setInt32(this.p, x); this.p += 4; return; }
    return this.bigint(BigInt(x));
  };

  Encoder.prototype.bigint = function (x) {
    if (x >= BigInt(0) && x <= BigInt(0xffffffff)) return this.int(Number(x));
    if (x < BigInt(0) && x >= BigInt(-0x80000000)) return this.int(Number(x));
    this.reserve(9);
    if (x >= BigInt(0)) {
      if (x > BigInt("0xffffffffffffffff")) throw new RangeError("integer too large for msgpack: " + x);
      this.buf[this.p++] = 0xcf;
      this.view.setBigUint64(this.p, x);
    } else {
      if (x < -(BigInt(1) << BigInt(63))) throw new RangeError("integer too small for msgpack: " + x);
      this.buf[this.p++] = 0xd3;
      this.view.setBigInt64(this.p, x);
    }
    this.p += 8;
  };

  Encoder.prototype.str = function (s) {
    var b = utf8Encoder.encode(s);
    var n = b.length;
    if (n <= 31) this.u8(0xa0 | n);
    else if (n <= 0xff) { this.u8(0xd9); this.u8(n); }
    else if (n <= 0xffff) { this.u8(0xda); this.u16(n); }
    else { this.u8(0xdb); this.u32(n); }
    this.raw(b);
  };

  Encoder.prototype.bin = function (b) {
    var n = b.length;
    if (n <= 0xff) { this.u8(0xc4); this.u8(n); }
    else if (n <= 0xffff) { this.u8(0xc5); this.u16(n); }
    else { this.u8(0xc6); this.u32(n); }
    this.raw(b);
  };

  Encoder.prototype.header = function (n, fix, c16, c32) {
    if (n <= 15) this.u8(fix | n);
    else if (n <= 0xffff) { this.u8(c16); this.u16(n); }
    else { this.u8(c32); this.u32(n); }
  };

  Encoder.prototype.value = function (x, depth) {
    if (depth > 64) throw new RangeError("msgpack encode: structure too deep (cycle?)");
    if (x === null || x === undefined) return this.u8(0xc0);
    if (x === true) return this.u8(0xc3);
    if (x === false) return this.u8(0xc2);
    var t = typeof x;
    if (t === "number") {
      // integers up to 2^53 as msgpack ints; larger "integers" are really floats (e.g. 3.4e38)
      if (Number.isSafeInteger(x) && !Object.is(x, -0)) return this.int(x);
      this.u8(0xca); this.reserve(4); this.view.setFloat32(this.p, x); this.p += 4; return;
    }
    if (t === "bigint") return this.bigint(x);
    if (t === "string") return this.str(x);
    if (x instanceof Float32) { this.u8(0xca); this.reserve(4); this.view.setFloat32(this.p, x.value); this.p += 4; return; }
    if (x instanceof Float64) { this.u8(0xcb); this.reserve(8); this.view.setFloat64(this.p, x.value); this.p += 8; return; }
    if (x instanceof Uint8Array) return this.bin(x);
    if (x instanceof ArrayBuffer) return this.bin(new Uint8Array(x));
    if (Array.isArray(x)) {
      this.header(x.length, 0x90, 0xdc, 0xdd);
      for (var i = 0; i < x.length; i++) this.value(x[i], depth + 1);
      return;
    }
    if (t === "object") {
      var keys = Object.keys(x).filter(function (k) { return x[k] !== undefined; });
      this.header(keys.length, 0x80, 0xde, 0xdf);
      for (var j = 0; j < keys.length; j++) {
        this.str(keys[j]);
        this.value(x[keys[j]], depth + 1);
      }
      return;
    }
    throw new TypeError("msgpack encode: cannot encode a " + t);
  };

  /** value -> Uint8Array (a fresh copy). */
  function encode(value) {
    var e = new Encoder();
    e.value(value, 0);
    return e.buf.slice(0, e.p);
  }

  root.FRMsgpack = {
    encode: encode,
    decode: decode,
    decodeMessage: decodeMessage,
    Float32: Float32,
    Float64: Float64,
    Error: MsgpackError,
    PROTOCOL_MAJOR: PROTOCOL_MAJOR,
    MAX_DEPTH: MAX_DEPTH
  };
})(typeof window !== "undefined" ? window : globalThis);
