/* FaceRelay preview & calibration page: a WebSocket client of protocol v1 (protocol/PROTOCOL.md).
 *
 * Connects to ws://<this page's host>/ (or ?server=HOST:PORT), subscribes with preview: true,
 * shows the annotated preview JPEGs, live channel bars from frames, status from state messages and
 * get_status, and sends control requests (calibrate_neutral, set_mode, set_markers, preview,
 * get_status) with the token when one is entered.  Preview images are switched off while the page
 * is hidden (control "preview" on: false), so an unwatched page costs the server nothing.
 *
 * Marker colour sampling and the mask view are computed here, from the preview image's pixels
 * (see docs/preview.md); a server that adds a "mask" bin (JPEG/PNG) to its preview messages gets
 * that image shown instead.
 */
(function () {
  "use strict";

  var M = window.FRMsgpack;
  var H = window.FRHsv;
  var VERSION = [1, 0];
  var CLIENT = "preview-page/0.1";
  var MAX_SERVER_MESSAGE = 1024 * 1024 + 4096;
  var CONTROL_TIMEOUT_MS = 5000;
  var STATUS_POLL_MS = 2000;
  var RECENT = 64;

  /** PROTOCOL.md 5.2: [lo, hi, neutral, unit]; names the page does not know get -1..1. */
  var CHANNEL_SPECS = {
    mouth_open: [0, 1, 0, ""],
    mouth_wide: [-1, 1, 0, ""],
    brow_l_raise: [-1, 1, 0, ""],
    brow_r_raise: [-1, 1, 0, ""],
    gaze_x: [-1, 1, 0, ""],
    gaze_x_l: [-1, 1, 0, ""],
    gaze_x_r: [-1, 1, 0, ""],
    head_roll: [-90, 90, 0, "°"],
    head_x: [-1, 1, 0, ""],
    head_y: [-1, 1, 0, ""],
    head_scale: [0.25, 4, 1, "×"],
    eye_blink_l: [0, 1, 0, ""],
    eye_blink_r: [0, 1, 0, ""],
    mouth_smile_l: [-1, 1, 0, ""],
    mouth_smile_r: [-1, 1, 0, ""]
  };

  /** The server's built-in marker presets (server/tracking/markers/profile.py PRESETS). */
  var PRESETS = {
    blue: { name: "blue", lo: [96, 130, 50], hi: [124, 255, 255], role: "all" },
    green: { name: "green", lo: [42, 110, 50], hi: [85, 255, 255], role: "all" },
    magenta: { name: "magenta", lo: [140, 110, 60], hi: [168, 255, 255], role: "all" },
    yellow: { name: "yellow", lo: [22, 130, 90], hi: [36, 255, 255], role: "all" }
  };
  var HSV_MAX = [179, 255, 255];
  var HSV_LABEL = ["Hue", "Saturation", "Value"];

  function $(id) { return document.getElementById(id); }
  function clone(x) { return JSON.parse(JSON.stringify(x)); }

  var S = {
    ws: null,
    hello: null,
    connected: false,
    fatal: null,
    retry: 0,
    nextId: 1,
    pending: {},
    frames: 0,
    framesAtTick: 0,
    frameRate: 0,
    lastFrame: null,
    renderQueued: false,
    previews: 0,
    previewsAtTick: 0,
    previewRate: 0,
    previewBusy: false,
    previewNext: null,
    bitmap: null,
    bitmapInfo: null,
    serverMask: false,
    bars: {},
    mode: "markerless",
    colors: [clone(PRESETS.blue)],
    profileName: "blue",
    layout: "3+3+4",
    markersTimer: null,
    colorsDirty: false,
    colorsFromServer: false,
    modePending: false,
    sampling: -1,
    cursor: null,
    statusTimer: null,
    status: null,
    recent: []
  };

  // ------------------------------------------------------------------------------ log

  function log(text, kind) {
    var li = document.createElement("li");
    var t = new Date();
    var time = document.createElement("time");
    time.textContent = t.toTimeString().slice(0, 8);
    li.appendChild(time);
    li.appendChild(document.createTextNode(" " + text));
    if (kind) li.className = kind;
    var ol = $("log");
    ol.insertBefore(li, ol.firstChild);
    while (ol.children.length > 40) ol.removeChild(ol.lastChild);
  }

  function setResult(id, text, kind) {
    var el = $(id);
    el.textContent = text;
    el.dataset.kind = kind || "ok";
  }

  // ------------------------------------------------------------------------------ connection

  function wsUrl() {
    var q = new URLSearchParams(location.search);
    var s = q.get("server");
    if (s) return /^wss?:\/\//.test(s) ? s : "ws://" + s + "/";
    if (location.protocol === "http:" || location.protocol === "https:") {
      return (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/";
    }
    return "ws://127.0.0.1:8765/";
  }

  function setConn(state, text) {
    var el = $("conn");
    el.dataset.state = state;
    el.textContent = text;
    $("st-conn").textContent = text;
  }

  function token() {
    var t = $("token").value;
    return t ? t : undefined;
  }

  function connect() {
    var url = wsUrl();
    setConn("connecting", "Connecting to " + url + " …");
    var ws;
    try {
      ws = new WebSocket(url);
    } catch (err) {
      setConn("closed", "Cannot connect: " + err.message);
      return;
    }
    ws.binaryType = "arraybuffer";
    S.ws = ws;
    ws.onopen = function () { S.retry = 0; setConn("open", "Connected, waiting for hello…"); };
    ws.onmessage = function (ev) { if (S.ws === ws) onMessage(ev.data); };
    ws.onclose = function (ev) { if (S.ws === ws) onClose(ev); };
    ws.onerror = function () { /* onclose follows with the details */ };
  }

  function onClose(ev) {
    S.ws = null;
    S.connected = false;
    clearInterval(S.statusTimer);
    Object.keys(S.pending).forEach(function (id) {
      var p = S.pending[id];
      clearTimeout(p.timer);
      p.reject({ code: "disconnected", message: "the connection closed" });
    });
    S.pending = {};
    if (S.fatal && S.fatal.code === "version_mismatch") {
      setConn("closed", "Disconnected: " + S.fatal.message + " (reload the page after updating)");
      return;
    }
    var delay = Math.min(5000, 1000 * Math.pow(2, S.retry));
    S.retry += 1;
    var why = S.fatal ? S.fatal.code + ": " + S.fatal.message : "connection closed (code " + ev.code + ")";
    setConn("closed", "Disconnected — " + why + "; retrying in " + Math.round(delay / 1000) + " s");
    S.fatal = null;
    setTimeout(connect, delay);
  }

  function send(msg) {
    if (!S.ws || S.ws.readyState !== WebSocket.OPEN) return false;
    var out = { v: VERSION };
    Object.keys(msg).forEach(function (k) { out[k] = msg[k]; });
    S.ws.send(M.encode(out));
    return true;
  }

  /** A control request; resolves with ack.result, rejects with {code, message}. */
  function control(op, args) {
    return new Promise(function (resolve, reject) {
      var id = S.nextId;
      S.nextId = (S.nextId + 1) >>> 0 || 1;
      if (!send({ type: "control", id: id, op: op, args: args || {}, token: token() })) {
        reject({ code: "disconnected", message: "not connected to the server" });
        return;
      }
      var timer = setTimeout(function () {
        delete S.pending[id];
        reject({ code: "timeout", message: "no answer within " + CONTROL_TIMEOUT_MS / 1000 + " s" });
      }, CONTROL_TIMEOUT_MS);
      S.pending[id] = { op: op, resolve: resolve, reject: reject, timer: timer };
    });
  }

  function errText(e) { return (e && e.code ? e.code + ": " : "") + (e && e.message ? e.message : String(e)); }

  function onMessage(data) {
    var msg;
    try {
      msg = M.decodeMessage(new Uint8Array(data), { maxSize: MAX_SERVER_MESSAGE });
    } catch (err) {
      log("ignored a bad message from the server: " + (err.code ? err.code + ": " + err.detail : err), "warn");
      return;
    }
    switch (msg.type) {
      case "hello": onHello(msg); break;
      case "frame": onFrame(msg); break;
      case "state": onState(msg); break;
      case "preview": onPreview(msg); break;
      case "ack": onAck(msg); break;
      case "error": onError(msg); break;
      default: break; // a newer server's message type: ignored
    }
  }

  // ------------------------------------------------------------------------------ hello / subscribe

  function onHello(msg) {
    S.hello = msg;
    S.connected = true;
    S.colorsFromServer = false;
    var st = (msg.streams && msg.streams[0]) || {};
    setConn("live", "Connected to " + (msg.server || "server") + " " + (msg.server_version || ""));
    $("st-server").textContent = (msg.server || "?") + " " + (msg.server_version || "") + " · session " + (msg.session || "?");
    if (st.source) $("st-source").textContent = st.source;
    if (st.mode) showMode(st.mode);
    var needed = !!msg.control_token_required;
    $("token-form").dataset.required = needed ? "yes" : "no";
    $("token-hint").textContent = needed
      ? (token() ? "required — will be sent with every control request" : "required for calibration controls: enter the server's token")
      : "not needed on this server";
    buildBars(msg.channels || []);
    var watching = !document.hidden && $("preview-on").checked;
    send({ type: "subscribe", client: CLIENT, streams: null, preview: watching, token: token() });
    control("preview", previewArgs(watching)).then(function (r) {
      log("preview " + (r.on ? "on" : "off") + " at " + fmt(r.fps, 1) + " /s, " + r.width + " px");
    }, function (e) { log("preview request failed: " + errText(e), "warn"); });
    pollStatus();
    clearInterval(S.statusTimer);
    S.statusTimer = setInterval(pollStatus, STATUS_POLL_MS);
    log("connected: " + (msg.server || "server") + " " + (msg.server_version || "") + ", " + (msg.channels || []).length
      + " channels" + (needed ? ", control needs a token" : ""));
  }

  function previewArgs(on) {
    // mask: the server adds the tracker's marker mask to its previews (marker mode only)
    return { on: !!on, fps: +$("preview-fps").value, width: +$("preview-width").value, mask: $("show-mask").checked };
  }

  function setPreview() {
    var on = !document.hidden && $("preview-on").checked;
    if (!S.connected) return;
    control("preview", previewArgs(on)).then(function (r) {
      $("preview").dataset.live = r.on ? "yes" : "no";
    }, function (e) { log("preview request failed: " + errText(e), "warn"); });
  }

  // ------------------------------------------------------------------------------ frames & bars

  function fmt(x, digits) {
    return typeof x === "number" && isFinite(x) ? x.toFixed(digits) : "—";
  }

  function buildBars(names) {
    var box = $("bars");
    box.textContent = "";
    S.bars = {};
    names.forEach(function (name) {
      var spec = CHANNEL_SPECS[name] || [-1, 1, 0, ""];
      var row = document.createElement("div");
      row.className = "bar";
      var label = document.createElement("span");
      label.className = "bar-name";
      label.id = "bar-label-" + name;
      label.textContent = name;
      var track = document.createElement("div");
      track.className = "bar-track";
      track.setAttribute("role", "meter");
      track.setAttribute("aria-labelledby", label.id);
      track.setAttribute("aria-valuemin", String(spec[0]));
      track.setAttribute("aria-valuemax", String(spec[1]));
      track.dataset.channel = name;
      var zero = document.createElement("div");
      zero.className = "bar-zero";
      var fill = document.createElement("div");
      fill.className = "bar-fill";
      track.appendChild(fill);
      track.appendChild(zero);
      var val = document.createElement("span");
      val.className = "bar-value";
      val.textContent = "—";
      row.appendChild(label);
      row.appendChild(track);
      row.appendChild(val);
      box.appendChild(row);
      var z = frac(spec, spec[2]);
      zero.style.left = (z * 100) + "%";
      S.bars[name] = { spec: spec, track: track, fill: fill, value: val, zero: z };
    });
  }

  /** Position of value v along the bar, 0..1 (log scale for ratios like head_scale). */
  function frac(spec, v) {
    var f;
    if (spec[3] === "×") f = (Math.log(Math.max(v, 1e-6)) - Math.log(spec[0])) / (Math.log(spec[1]) - Math.log(spec[0]));
    else f = (v - spec[0]) / (spec[1] - spec[0]);
    return Math.min(1, Math.max(0, f));
  }

  function onFrame(msg) {
    S.frames += 1;
    S.lastFrame = msg;
    // the last frames by seq, so a preview image (which carries its frame's seq) can be matched
    // with that frame's face box and markers
    S.recent[msg.seq % RECENT] = { seq: msg.seq, size: msg.size, face: msg.face, points: msg.points || [],
      markers: msg.markers || [] };
    if (!S.renderQueued) {
      S.renderQueued = true;
      requestAnimationFrame(renderFrame);
    }
  }

  function renderFrame() {
    S.renderQueued = false;
    var msg = S.lastFrame;
    if (!msg || !S.hello) return;
    var names = S.hello.channels || [];
    var values = msg.channels || [];
    names.forEach(function (name, i) {
      var b = S.bars[name];
      if (!b) return;
      var v = values[i];
      if (typeof v !== "number" || !isFinite(v)) {
        b.track.dataset.value = "";
        b.track.removeAttribute("aria-valuenow");
        b.track.setAttribute("aria-valuetext", "not available");
        b.fill.style.width = "0";
        b.value.textContent = "—";
        b.track.classList.add("na");
        return;
      }
      b.track.classList.remove("na");
      var f = frac(b.spec, v);
      var a = Math.min(f, b.zero), w = Math.abs(f - b.zero);
      b.fill.style.left = (a * 100) + "%";
      b.fill.style.width = Math.max(w * 100, 0.6) + "%";
      b.fill.classList.toggle("neg", f < b.zero);
      b.track.dataset.value = String(v);
      b.track.setAttribute("aria-valuenow", String(v));
      var text = (Math.abs(v) >= 10 ? v.toFixed(1) : v.toFixed(2)) + b.spec[3];
      b.track.setAttribute("aria-valuetext", text);
      b.value.textContent = text;
    });
    $("st-state").textContent = msg.state + (msg.state === "tracking" ? " · confidence " + fmt(msg.conf, 2) : "");
    $("st-state").dataset.state = msg.state;
    if (msg.mode) showMode(msg.mode);
    var markers = msg.markers || [];
    $("st-frames").textContent = "#" + msg.seq + " · " + fmt(S.frameRate, 1) + " /s received"
      + (msg.mode === "markers" ? " · " + markers.length + " marker(s)" : "");
  }

  function showMode(mode) {
    if (S.mode !== mode && S.hello) log("tracking mode is now " + mode);
    S.mode = mode;
    $("st-mode").textContent = mode;
    if (!S.modePending) {
      document.querySelectorAll("input[name=mode]").forEach(function (r) { r.checked = r.value === mode; });
    }
    $("markers-group").dataset.active = mode === "markers" ? "yes" : "no";
  }

  // ------------------------------------------------------------------------------ state & status

  function onState(msg) {
    $("st-source").textContent = msg.source || "—";
    $("st-state").textContent = msg.state + (msg.text ? " — " + msg.text : "");
    $("st-state").dataset.state = msg.state;
    $("st-fps").textContent = fmt(msg.fps, 1) + " /s";
    $("st-track").textContent = fmt(msg.track_ms, 1) + " ms per frame";
    $("st-fps").dataset.value = String(msg.fps);
    $("st-track").dataset.value = String(msg.track_ms);
    S.pageDropped = msg.dropped;
    renderDrops();
    if (msg.state === "closing") log("server: closing" + (msg.text ? " — " + msg.text : ""), "warn");
  }

  function pollStatus() {
    control("get_status", {}).then(function (st) {
      S.status = st;
      renderStatus(st);
      adoptServerColors(st.markers);
    }, function (e) {
      if (e.code === "unauthorized") $("st-clients").textContent = "(needs the control token)";
    });
  }

  /** Once per connection, start the sliders from the server's active marker profile (get_status
   *  "markers"), unless colours edited in the page are waiting to be sent. */
  function adoptServerColors(m) {
    if (S.colorsFromServer || !m || !Array.isArray(m.colors) || !m.colors.length) return;
    S.colorsFromServer = true;
    if (S.colorsDirty || S.markersTimer || S.sampling >= 0) return;
    var colors;
    try {
      colors = validProfile({ colors: m.colors });
    } catch (err) {
      log("the server's marker colours were not understood: " + err.message, "warn");
      return;
    }
    S.colors = colors;
    if (typeof m.name === "string") S.profileName = m.name;
    if (typeof m.layout === "string" || Array.isArray(m.layout)) S.layout = m.layout;
    renderColors();
    if (!$("mask-figure").hidden) drawMask(null);
    $("markers-group").dataset.source = "server";
  }

  function renderDrops() {
    var parts = [];
    var st = S.status;
    if (st && st.dropped && typeof st.dropped === "object") {
      Object.keys(st.dropped).forEach(function (k) { parts.push(k + " " + st.dropped[k]); });
    }
    if (typeof S.pageDropped === "number") parts.push("this page " + S.pageDropped);
    $("st-drops").textContent = parts.length ? parts.join(" · ") : "—";
  }

  function renderStatus(st) {
    if (st.clients && typeof st.clients === "object") {
      $("st-clients").textContent = Object.keys(st.clients).map(function (k) {
        return k + " " + st.clients[k];
      }).join(" · ");
      $("st-clients").dataset.value = JSON.stringify(st.clients);
    }
    if (typeof st.fps === "number" && $("st-fps").textContent === "—") $("st-fps").textContent = fmt(st.fps, 1) + " /s";
    if (typeof st.lookahead === "number") {
      // --lookahead N: every frame comes N frames late, smoothed both ways (docs/server.md)
      $("st-lookahead").textContent = st.lookahead ? st.lookahead + " frames (smoothed both ways)" : "off (no delay)";
      $("st-lookahead").dataset.value = String(st.lookahead);
    }
    renderDrops();
    var dl = $("raw-status");
    dl.textContent = "";
    flatten(st, "").forEach(function (kv) {
      var dt = document.createElement("dt");
      dt.textContent = kv[0];
      var dd = document.createElement("dd");
      dd.textContent = kv[1];
      dl.appendChild(dt);
      dl.appendChild(dd);
    });
  }

  function flatten(obj, prefix) {
    var out = [];
    Object.keys(obj).forEach(function (k) {
      var v = obj[k];
      var key = prefix ? prefix + "." + k : k;
      if (v && typeof v === "object" && !Array.isArray(v) && !(v instanceof Uint8Array)) {
        out = out.concat(flatten(v, key));
      } else {
        out.push([key, Array.isArray(v) ? v.join(" × ") : String(v)]);
      }
    });
    return out;
  }

  // ------------------------------------------------------------------------------ ack / error

  function onAck(msg) {
    var p = S.pending[msg.id];
    if (!p) return;
    delete S.pending[msg.id];
    clearTimeout(p.timer);
    p.resolve(msg.result || {});
  }

  function onError(msg) {
    var e = { code: msg.code, message: msg.message || "", fatal: !!msg.fatal };
    if (msg.fatal) S.fatal = e;
    if (e.code === "unauthorized") {
      $("token-form").dataset.required = "yes";
      $("token-hint").textContent = token() ? "the server refused this token" : "the server needs a token: enter it";
    }
    var p = msg.id !== undefined && msg.id !== null ? S.pending[msg.id] : null;
    if (p) {
      delete S.pending[msg.id];
      clearTimeout(p.timer);
      p.reject(e);
      return;
    }
    log("server error " + errText(e) + (e.fatal ? " (fatal)" : ""), "error");
  }

  // ------------------------------------------------------------------------------ preview image

  function onPreview(msg) {
    if (!(msg.jpeg instanceof Uint8Array)) return;
    if (S.previewBusy) { S.previewNext = msg; return; } // keep only the newest while decoding
    S.previewBusy = true;
    var mask = msg.mask instanceof Uint8Array ? msg.mask : null;
    var jobs = [createImageBitmap(new Blob([msg.jpeg], { type: "image/jpeg" }))];
    if (mask) jobs.push(createImageBitmap(new Blob([mask])));
    Promise.all(jobs).then(function (bmps) {
      showPreview(msg, bmps[0], bmps[1] || null);
    }, function (err) {
      log("could not decode a preview image: " + err, "warn");
    }).then(function () {
      S.previewBusy = false;
      var next = S.previewNext;
      S.previewNext = null;
      if (next) onPreview(next);
    });
  }

  function showPreview(msg, bmp, maskBmp) {
    if (S.bitmap && S.bitmap.close) S.bitmap.close();
    S.bitmap = bmp;
    S.bitmapInfo = { seq: msg.seq, width: bmp.width, height: bmp.height };
    var c = $("preview");
    if (c.width !== bmp.width || c.height !== bmp.height) { c.width = bmp.width; c.height = bmp.height; }
    var ctx = c.getContext("2d");
    ctx.drawImage(bmp, 0, 0);
    drawCursor(ctx);
    S.previews += 1;
    c.dataset.count = String(S.previews);
    c.dataset.seq = String(msg.seq);
    $("preview-info").textContent = bmp.width + "×" + bmp.height + " · frame #" + msg.seq + " · "
      + fmt(S.previewRate, 1) + " images/s · " + Math.round(msg.jpeg.length / 1024) + " KiB";
    if (!$("mask-figure").hidden) drawMask(maskBmp);
    else if (maskBmp && maskBmp.close) maskBmp.close();
  }

  /** The pixels of the current preview image (without the page's cursor overlay). */
  function previewPixels() {
    if (!S.bitmap) return null;
    var off = document.createElement("canvas");
    off.width = S.bitmap.width;
    off.height = S.bitmap.height;
    var ctx = off.getContext("2d", { willReadFrequently: true });
    ctx.drawImage(S.bitmap, 0, 0);
    return ctx.getImageData(0, 0, off.width, off.height);
  }

  function drawMask(maskBmp) {
    var c = $("mask");
    var ctx = c.getContext("2d");
    if (maskBmp) {
      S.serverMask = true;
      c.width = maskBmp.width; c.height = maskBmp.height;
      ctx.drawImage(maskBmp, 0, 0);
      if (maskBmp.close) maskBmp.close();
      $("mask-info").textContent = "mask from the server";
      return;
    }
    var src = previewPixels();
    if (!src) return;
    if (c.width !== src.width || c.height !== src.height) { c.width = src.width; c.height = src.height; }
    var dst = ctx.createImageData(src.width, src.height);
    var n = H.maskImage(src, dst, S.colors);
    ctx.putImageData(dst, 0, 0);
    $("mask-info").textContent = "mask of the colours above, computed here from the preview image · "
      + (100 * n / (src.width * src.height)).toFixed(1) + "% of pixels";
  }

  // ------------------------------------------------------------------------------ sampling

  function drawCursor(ctx) {
    if (S.sampling < 0 || !S.cursor) return;
    var x = S.cursor[0], y = S.cursor[1];
    ctx.save();
    ctx.strokeStyle = "#fff";
    ctx.lineWidth = 1;
    ctx.strokeRect(x - 4.5, y - 4.5, 9, 9);
    ctx.strokeStyle = "#000";
    ctx.strokeRect(x - 5.5, y - 5.5, 11, 11);
    ctx.restore();
  }

  function redrawPreview() {
    if (!S.bitmap) return;
    var ctx = $("preview").getContext("2d");
    ctx.drawImage(S.bitmap, 0, 0);
    drawCursor(ctx);
  }

  function armSampling(index) {
    if (S.sampling === index) { stopSampling("cancelled"); return; }
    S.sampling = index;
    var c = $("preview");
    S.cursor = [Math.round(c.width / 2), Math.round(c.height / 2)];
    c.classList.add("sampling");
    c.setAttribute("aria-label", "Live image: click a marker, or move the square with the arrow keys and press Enter, to sample its colour; Escape cancels");
    document.querySelectorAll(".f-sample").forEach(function (b, i) { b.setAttribute("aria-pressed", i === index ? "true" : "false"); });
    $("sample-help").textContent = "Sampling colour “" + S.colors[index].name + "”: click a marker in the image "
      + "(or focus the image, move the square with the arrow keys and press Enter). Escape cancels.";
    redrawPreview();
    c.focus();
  }

  function stopSampling(text) {
    S.sampling = -1;
    var c = $("preview");
    c.classList.remove("sampling");
    c.setAttribute("aria-label", "Live camera image with the tracked face box, regions, points and markers");
    document.querySelectorAll(".f-sample").forEach(function (b) { b.setAttribute("aria-pressed", "false"); });
    $("sample-help").textContent = text || "";
    redrawPreview();
  }

  function sampleAt(x, y) {
    var index = S.sampling;
    if (index < 0) return;
    var img = previewPixels();
    if (!img) { $("sample-help").textContent = "No image yet to sample from."; return; }
    var col = S.colors[index];
    var frame = S.bitmapInfo ? frameFor(S.bitmapInfo.seq) : null;
    var fw = frame && frame.size ? frame.size[0] : (S.lastFrame && S.lastFrame.size ? S.lastFrame.size[0] : img.width);
    var fh = frame && frame.size ? frame.size[1] : (S.lastFrame && S.lastFrame.size ? S.lastFrame.size[1] : img.height);
    var where = " at (" + Math.round(x) + ", " + Math.round(y) + ")";
    // 1. the server samples its full-size, unannotated frame (the one this image shows, by seq)
    //    with control "sample_marker"; 2. a server without that op (unknown_op): the preview pixels
    $("sample-help").textContent = "Sampling" + where + "…";
    var args = { x: x * fw / img.width, y: y * fh / img.height, name: col.name, role: col.role || "all" };
    if (S.bitmapInfo && typeof S.bitmapInfo.seq === "number") args.seq = S.bitmapInfo.seq; // the frame shown
    control("sample_marker", args)
      .then(function (r) {
        var c = r && r.color;
        if (!c || !Array.isArray(c.lo) || !Array.isArray(c.hi)) throw { code: "bad_answer", message: "no color in the answer" };
        finishSample(index, c.lo, c.hi, "Sampled “" + col.name + "”" + where + " by the server");
      })
      .catch(function (e) {
        if (e && e.code && e.code !== "unknown_op" && e.code !== "bad_answer" && e.code !== "timeout") {
          if (e.code === "failed" || e.code === "bad_request") {
            stopSampling("Could not sample: " + e.message);
            return;
          }
        }
        // profile_from_sample's 7x7 patch is in source pixels: scale it to the (smaller) preview,
        // and a little wider, since the drawn point dot covers the sticker's middle
        var radius = Math.max(2, Math.round(5 * img.width / Math.max(1, fw)));
        var r;
        try {
          r = H.sampleColor(img, x, y, radius, { overlay: true });
        } catch (err) {
          stopSampling("Could not sample: " + err.message);
          return;
        }
        finishSample(index, r.lo, r.hi, "Sampled “" + col.name + "”" + where + " from the preview image ("
          + r.pixels + " pixels)");
      });
  }

  function finishSample(index, lo, hi, text) {
    var col = S.colors[index];
    if (!col) return;
    col.lo = lo.slice(0, 3);
    col.hi = hi.slice(0, 3);
    renderColors();
    stopSampling(text + ": H " + col.lo[0] + "–" + col.hi[0] + ", S ≥ " + col.lo[1] + ", V ≥ " + col.lo[2]);
    sendMarkers();
  }

  function canvasPoint(ev) {
    var c = $("preview");
    var rect = c.getBoundingClientRect();
    return [(ev.clientX - rect.left) * c.width / rect.width, (ev.clientY - rect.top) * c.height / rect.height];
  }

  // ------------------------------------------------------------------------------ marker colours

  function renderColors() {
    var box = $("colors");
    box.textContent = "";
    var tpl = $("color-template");
    S.colors.forEach(function (col, index) {
      var node = tpl.content.firstElementChild.cloneNode(true);
      node.dataset.index = String(index);
      var uid = "c" + index;
      node.querySelector(".cname").textContent = col.name;
      var name = node.querySelector(".f-name");
      name.value = col.name;
      name.id = uid + "-name";
      name.addEventListener("change", function () {
        var v = name.value.trim().slice(0, 64);
        if (!v) { name.value = col.name; return; }
        col.name = v;
        node.querySelector(".cname").textContent = v;
        sendMarkersSoon();
      });
      var role = node.querySelector(".f-role");
      role.value = col.role || "all";
      role.addEventListener("change", function () { col.role = role.value; sendMarkersSoon(); });
      var sample = node.querySelector(".f-sample");
      sample.setAttribute("aria-label", "Pick colour " + col.name + " from the image");
      sample.addEventListener("click", function () { armSampling(index); });
      var remove = node.querySelector(".f-remove");
      remove.disabled = S.colors.length <= 1;
      remove.setAttribute("aria-label", "Remove colour " + col.name);
      remove.addEventListener("click", function () {
        if (S.colors.length <= 1) return;
        if (S.sampling >= 0) stopSampling("");
        S.colors.splice(index, 1);
        renderColors();
        sendMarkers();
      });
      var sliders = node.querySelector(".sliders");
      for (var ch = 0; ch < 3; ch++) sliders.appendChild(sliderRow(col, node, index, ch));
      updateSwatch(node, col);
      box.appendChild(node);
    });
  }

  /** One HSV channel: its name, then the min and the max slider with their values. */
  function sliderRow(col, node, index, ch) {
    var row = document.createElement("div");
    row.className = "slider-row";
    var name = document.createElement("span");
    name.className = "slider-name";
    name.textContent = HSV_LABEL[ch];
    row.appendChild(name);
    ["lo", "hi"].forEach(function (bound) {
      var id = "c" + index + "-" + bound + ch;
      var label = document.createElement("label");
      label.htmlFor = id;
      label.className = "slider-bound";
      label.textContent = bound === "lo" ? "min" : "max";
      label.setAttribute("aria-label", col.name + " " + HSV_LABEL[ch] + (bound === "lo" ? " minimum" : " maximum"));
      var input = document.createElement("input");
      input.type = "range";
      input.id = id;
      input.min = "0";
      input.max = String(HSV_MAX[ch]);
      input.step = "1";
      input.value = String(col[bound][ch]);
      input.dataset.bound = bound;
      input.dataset.channel = String(ch);
      var out = document.createElement("output");
      out.htmlFor = id;
      out.textContent = String(col[bound][ch]);
      input.addEventListener("input", function () {
        var v = parseInt(input.value, 10);
        col[bound][ch] = v;
        out.textContent = String(v);
        updateSwatch(node, col);
        sendMarkersSoon();
      });
      row.appendChild(label);
      row.appendChild(input);
      row.appendChild(out);
    });
    return row;
  }

  function updateSwatch(node, col) {
    var hMid = col.lo[0] <= col.hi[0] ? (col.lo[0] + col.hi[0]) / 2 : ((col.lo[0] + col.hi[0] + 180) / 2) % 180;
    node.querySelector(".swatch").style.background = H.hsvToCss(hMid, Math.max(col.lo[1], 160), 230);
    var warn = col.lo[1] > col.hi[1] || col.lo[2] > col.hi[2];
    node.dataset.invalid = warn ? "yes" : "no";
  }

  function sendMarkersSoon() {
    clearTimeout(S.markersTimer);
    S.markersTimer = setTimeout(sendMarkers, 150);
  }

  function markerColors() {
    return S.colors.map(function (c) {
      return { name: c.name, lo: c.lo.slice(), hi: c.hi.slice(), role: c.role || "all" };
    });
  }

  function sendMarkers() {
    clearTimeout(S.markersTimer);
    S.markersTimer = null;
    if (!$("mask-figure").hidden) drawMask(null);
    var colors = markerColors();
    if (S.mode !== "markers") {
      // the tracker switches itself to marker mode when it gets colours: keep them here until
      // the user chooses colour-marker mode (the mask view works meanwhile)
      S.colorsDirty = true;
      setResult("markers-result", "Kept in the page: sent to the server when you switch to colour markers.", "pending");
      return;
    }
    S.colorsDirty = false;
    setResult("markers-result", "sending " + colors.length + " colour(s)…", "busy");
    control("set_markers", { colors: colors }).then(function (r) {
      var text = "Server applied " + r.colors + " colour(s): " + colors.map(function (c) {
        return c.name + " H " + c.lo[0] + "–" + c.hi[0] + " S " + c.lo[1] + "–" + c.hi[1] + " V " + c.lo[2] + "–" + c.hi[2];
      }).join("; ");
      setResult("markers-result", text, "ok");
      $("markers-result").dataset.acked = JSON.stringify(colors);
    }, function (e) {
      setResult("markers-result", "Not applied — " + errText(e), "error");
    });
  }

  // ------------------------------------------------------------------------------ profiles

  function validProfile(data) {
    if (!data || typeof data !== "object" || Array.isArray(data)) throw new Error("the file is not a JSON object");
    if (!Array.isArray(data.colors) || !data.colors.length) throw new Error("it has no \"colors\" list");
    if (data.colors.length > 16) throw new Error("more than 16 colours");
    var colors = data.colors.map(function (c, i) {
      var where = "colour " + (i + 1);
      if (!c || typeof c.name !== "string" || !c.name.trim()) throw new Error(where + ": missing name");
      ["lo", "hi"].forEach(function (b) {
        var v = c[b];
        if (!Array.isArray(v) || v.length !== 3 || !v.every(function (x, k) {
          return Number.isInteger(x) && x >= 0 && x <= HSV_MAX[k];
        })) throw new Error(where + " (" + c.name + "): \"" + b + "\" must be [H 0-179, S 0-255, V 0-255]");
      });
      var role = c.role === undefined ? "all" : c.role;
      if (["all", "brows", "mouth"].indexOf(role) < 0) throw new Error(where + ": role must be all, brows or mouth");
      return { name: c.name.trim().slice(0, 64), lo: c.lo.slice(), hi: c.hi.slice(), role: role };
    });
    return colors;
  }

  function saveProfile() {
    var data = { name: S.profileName || "custom", colors: markerColors(), layout: S.layout };
    var text = JSON.stringify(data, null, 2) + "\n";
    var a = document.createElement("a");
    a.href = URL.createObjectURL(new Blob([text], { type: "application/json" }));
    a.download = "facerelay-markers-" + (data.name.replace(/[^A-Za-z0-9_.-]/g, "_") || "custom") + ".json";
    document.body.appendChild(a);
    a.click();
    setTimeout(function () { URL.revokeObjectURL(a.href); a.remove(); }, 1000);
    setResult("profile-result", "Saved " + a.download + " (usable as: python -m server --markers " + a.download + ")", "ok");
  }

  function loadProfile(file) {
    var reader = new FileReader();
    reader.onload = function () {
      try {
        var data = JSON.parse(String(reader.result));
        S.colors = validProfile(data);
        S.profileName = typeof data.name === "string" ? data.name : file.name.replace(/\.json$/i, "");
        if (typeof data.layout === "string" || Array.isArray(data.layout)) S.layout = data.layout;
      } catch (err) {
        setResult("profile-result", "Could not load " + file.name + ": " + err.message, "error");
        return;
      }
      if (S.sampling >= 0) stopSampling("");
      renderColors();
      setResult("profile-result", "Loaded " + file.name + " (" + S.colors.length + " colour(s)); sending to the server…", "ok");
      sendMarkers();
    };
    reader.onerror = function () { setResult("profile-result", "Could not read " + file.name, "error"); };
    reader.readAsText(file);
  }

  // ------------------------------------------------------------------------------ wiring

  function bind() {
    $("token-form").addEventListener("submit", function (ev) {
      ev.preventDefault();
      try { sessionStorage.setItem("facerelay-token", $("token").value); } catch (e) { /* storage off */ }
      $("token-hint").textContent = token() ? "will be sent with every control request" : "no token";
      if (S.ws) S.ws.close(1000, "new token"); // reconnect so that subscribe carries it too
    });
    try { $("token").value = sessionStorage.getItem("facerelay-token") || ""; } catch (e) { /* storage off */ }

    $("neutral").addEventListener("click", function () {
      var frames = parseInt($("neutral-frames").value, 10);
      if (!(frames >= 1 && frames <= 600)) {
        setResult("neutral-result", "Frames must be 1 to 600.", "error");
        return;
      }
      var btn = $("neutral");
      btn.disabled = true;
      setResult("neutral-result", "Asking the server…", "busy");
      control("calibrate_neutral", { frames: frames }).then(function (r) {
        setResult("neutral-result", "Neutral set ✓ — the server averages the next " + r.frames + " face frames.", "ok");
        log("calibrate_neutral acknowledged (" + r.frames + " frames)");
      }, function (e) {
        setResult("neutral-result", "Not set — " + errText(e), "error");
      }).then(function () { btn.disabled = false; btn.focus(); });
    });

    document.querySelectorAll("input[name=mode]").forEach(function (r) {
      r.addEventListener("change", function () {
        if (!r.checked) return;
        setResult("mode-result", "switching to " + r.value + "…", "busy");
        S.modePending = true;
        control("set_mode", { mode: r.value }).then(function (res) {
          S.modePending = false;
          showMode(res.mode);
          setResult("mode-result", "Mode: " + res.mode, "ok");
          if (res.mode === "markers" && S.colorsDirty) sendMarkers();
        }, function (e) {
          S.modePending = false;
          setResult("mode-result", "Not switched — " + errText(e), "error");
          showMode(S.mode);
        });
      });
    });

    $("preset").addEventListener("change", function () {
      var p = PRESETS[$("preset").value];
      if (!p) return;
      S.colors = [clone(p)];
      S.profileName = p.name;
      if (S.sampling >= 0) stopSampling("");
      renderColors();
      sendMarkers();
    });
    $("add-color").addEventListener("click", function () {
      if (S.colors.length >= 16) return;
      var c = clone(PRESETS.green);
      var n = 2;
      var names = S.colors.map(function (x) { return x.name; });
      while (names.indexOf("color" + n) >= 0) n++;
      c.name = "color" + n;
      S.colors.push(c);
      renderColors();
      sendMarkers();
      var last = $("colors").lastElementChild;
      if (last) last.querySelector(".f-name").focus();
    });
    $("show-mask").addEventListener("change", function () {
      $("mask-figure").hidden = !$("show-mask").checked;
      if ($("show-mask").checked) drawMask(null);
      setPreview(); // asks the server for (or stops) its marker mask
    });
    $("save-profile").addEventListener("click", saveProfile);
    $("load-profile").addEventListener("change", function () {
      var f = $("load-profile").files[0];
      if (f) loadProfile(f);
      $("load-profile").value = "";
    });

    ["preview-width", "preview-fps", "preview-on"].forEach(function (id) { $(id).addEventListener("change", setPreview); });
    document.addEventListener("visibilitychange", setPreview);

    var c = $("preview");
    c.addEventListener("click", function (ev) {
      if (S.sampling < 0) return;
      var p = canvasPoint(ev);
      S.cursor = [Math.round(p[0]), Math.round(p[1])];
      sampleAt(p[0], p[1]);
    });
    c.addEventListener("keydown", function (ev) {
      if (S.sampling < 0) return;
      var step = ev.shiftKey ? 10 : 2;
      var d = { ArrowLeft: [-step, 0], ArrowRight: [step, 0], ArrowUp: [0, -step], ArrowDown: [0, step] }[ev.key];
      if (d) {
        ev.preventDefault();
        S.cursor = [Math.min(c.width - 1, Math.max(0, S.cursor[0] + d[0])), Math.min(c.height - 1, Math.max(0, S.cursor[1] + d[1]))];
        redrawPreview();
      } else if (ev.key === "Enter" || ev.key === " ") {
        ev.preventDefault();
        sampleAt(S.cursor[0], S.cursor[1]);
      } else if (ev.key === "Escape") {
        ev.preventDefault();
        stopSampling("Sampling cancelled.");
      }
    });
    document.addEventListener("keydown", function (ev) {
      if (ev.key === "Escape" && S.sampling >= 0) stopSampling("Sampling cancelled.");
    });

    setInterval(function () { // received rates, once a second
      S.frameRate = S.frames - S.framesAtTick;
      S.framesAtTick = S.frames;
      S.previewRate = S.previews - S.previewsAtTick;
      S.previewsAtTick = S.previews;
    }, 1000);
  }

  renderColors();
  bind();
  connect();
  /** The frame with this seq among the last 64 received, or null. */
  function frameFor(seq) {
    var f = S.recent[seq % RECENT];
    return f && f.seq === seq ? f : null;
  }

  window.FRPage = { state: S, control: control, frameFor: frameFor }; // for the console and tests
})();
