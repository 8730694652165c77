/* FaceRelay preview page: OpenCV-convention HSV helpers (H 0..179, S and V 0..255).
 *
 * - rgbToHsv(r, g, b): one pixel, as cv2.cvtColor(COLOR_BGR2HSV) computes it for 8-bit images;
 * - sampleColor(imageData, x, y, radius): marker thresholds from the pixels around a clicked point,
 *   the same rule as server/tracking/markers/profile.py profile_from_sample (saturation-weighted
 *   circular mean hue, pixels within 12 of it and saturation >= 60 kept, hue +-max(8, 2*spread),
 *   S and V down to 60% of their 10th percentile, up to 255);
 * - maskImage(src, dst, colors): dst (ImageData of the same size) = white where a pixel is inside
 *   any colour's bounds (hue wrap-around when lo H > hi H), dark elsewhere -- the page's own
 *   rendering of the marker mask, computed from the preview image;
 * - hsvToCss(h, s, v): a CSS colour for a swatch.
 *
 * Exposed as the global FRHsv.
 */
(function (root) {
  "use strict";

  /** profile.py MIN_SAMPLE_SATURATION: pixels less saturated than this never define a marker colour. */
  var MIN_SAMPLE_SATURATION = 110;

  function rgbToHsv(r, g, b) {
    var v = Math.max(r, g, b);
    var mn = Math.min(r, g, b);
    var diff = v - mn;
    var s = v === 0 ? 0 : Math.round((255 * diff) / v);
    var h = 0;
    if (diff !== 0) {
      if (v === r) h = (60 * (g - b)) / diff;
      else if (v === g) h = 120 + (60 * (b - r)) / diff;
      else h = 240 + (60 * (r - g)) / diff;
      if (h < 0) h += 360;
    }
    h = Math.round(h / 2);
    if (h >= 180) h -= 180;
    return [h, s, v];
  }

  function inColor(h, s, v, c) {
    if (s < c.lo[1] || s > c.hi[1] || v < c.lo[2] || v > c.hi[2]) return false;
    if (c.lo[0] <= c.hi[0]) return h >= c.lo[0] && h <= c.hi[0];
    return h >= c.lo[0] || h <= c.hi[0]; // wraps around 0 (reds)
  }

  /** Percentile with linear interpolation (numpy's default). */
  function percentile(sorted, q) {
    if (!sorted.length) return NaN;
    var pos = (sorted.length - 1) * (q / 100);
    var i = Math.floor(pos);
    var f = pos - i;
    return i + 1 < sorted.length ? sorted[i] * (1 - f) + sorted[i + 1] * f : sorted[i];
  }

  function clamp(x, lo, hi) { return x < lo ? lo : x > hi ? hi : x; }

  /**
   * {lo: [h,s,v], hi: [h,s,v], centre, pixels} from the (2r+1)^2 patch around (x, y) of an
   * ImageData, or throws Error with a readable reason (outside the image, not a saturated colour).
   *
   * opts.overlay: the image carries drawn annotations (the server's preview: a filled dot on every
   * tracked point, a ring round every marker), so pure-colour pixels (S and V >= 245, as drawn)
   * are ignored and the hue is the patch's dominant saturated hue rather than the weighted mean.
   */
  function sampleColor(img, x, y, radius, opts) {
    radius = radius === undefined ? 3 : radius;
    var overlay = !!(opts && opts.overlay);
    x = Math.round(x); y = Math.round(y);
    if (!(x >= 0 && y >= 0 && x < img.width && y < img.height)) {
      throw new Error("the point (" + x + ", " + y + ") is outside the " + img.width + "x" + img.height + " image");
    }
    var hsv = [];
    for (var yy = Math.max(0, y - radius); yy <= Math.min(img.height - 1, y + radius); yy++) {
      for (var xx = Math.max(0, x - radius); xx <= Math.min(img.width - 1, x + radius); xx++) {
        var k = (yy * img.width + xx) * 4;
        var p = rgbToHsv(img.data[k], img.data[k + 1], img.data[k + 2]);
        if (overlay && p[1] >= 245 && p[2] >= 245) continue; // a drawn annotation pixel
        hsv.push(p);
      }
    }
    var total = (Math.min(img.height - 1, y + radius) - Math.max(0, y - radius) + 1)
      * (Math.min(img.width - 1, x + radius) - Math.max(0, x - radius) + 1);
    var circDist = function (a, b) { return ((a - b + 90) % 180 + 180) % 180 - 90; };
    var centre;
    if (overlay) {
      // dominant hue: the saturated pixel hue with the most saturated neighbours within 12
      var sat = hsv.filter(function (p) { return p[1] >= MIN_SAMPLE_SATURATION; });
      var best = -1, bestN = 0;
      sat.forEach(function (p) {
        var n = 0;
        sat.forEach(function (q) { if (Math.abs(circDist(q[0], p[0])) <= 12) n++; });
        if (n > bestN) { bestN = n; best = p[0]; }
      });
      var cx = 0, cy = 0;
      sat.forEach(function (q) {
        if (best >= 0 && Math.abs(circDist(q[0], best)) <= 12) {
          cx += Math.cos(q[0] * Math.PI / 90) * q[1];
          cy += Math.sin(q[0] * Math.PI / 90) * q[1];
        }
      });
      centre = best < 0 ? 0 : ((Math.atan2(cy, cx) * 90 / Math.PI) % 180 + 180) % 180;
    } else {
      var sx = 0, sy = 0;
      hsv.forEach(function (p) {
        var a = p[0] * Math.PI / 90;
        sx += Math.cos(a) * p[1];
        sy += Math.sin(a) * p[1];
      });
      centre = ((Math.atan2(sy, sx) * 90 / Math.PI) % 180 + 180) % 180;
    }
    var dh = [], sats = [], val = [];
    hsv.forEach(function (p) {
      var d = circDist(p[0], centre);
      if (Math.abs(d) <= 12 && p[1] >= MIN_SAMPLE_SATURATION) { dh.push(d); sats.push(p[1]); val.push(p[2]); }
    });
    var needed = overlay ? Math.max(3, Math.floor(total / 10)) : Math.max(3, Math.floor(hsv.length / 5));
    if (dh.length < needed) {
      var allS = hsv.map(function (p) { return p[1]; }).sort(function (a, b) { return a - b; });
      throw new Error("not a saturated colour marker at (" + x + ", " + y + "): median saturation "
        + Math.round(allS.length ? percentile(allS, 50) : 0) + " of 255; click the middle of a sticker");
    }
    var num = function (a, b) { return a - b; };
    dh.sort(num); sats.sort(num); val.sort(num);
    var spread = Math.max(Math.abs(percentile(dh, 5)), Math.abs(percentile(dh, 95)));
    var half = Math.max(8, 2 * spread);
    var hLo = ((Math.round(centre - half) % 180) + 180) % 180;
    var hHi = ((Math.round(centre + half) % 180) + 180) % 180;
    var sLo = Math.floor(clamp(0.6 * percentile(sats, 10), 50, 255));
    var vLo = Math.floor(clamp(0.35 * percentile(val, 10), 30, 255));
    return { lo: [hLo, sLo, vLo], hi: [hHi, 255, 255], centre: centre, pixels: dh.length };
  }

  /** Fill dst (ImageData, same size as src) with the mask of src for the colours; returns the count. */
  function maskImage(src, dst, colors) {
    var s = src.data, d = dst.data, n = 0;
    for (var k = 0; k < s.length; k += 4) {
      var p = rgbToHsv(s[k], s[k + 1], s[k + 2]);
      var on = false;
      for (var c = 0; c < colors.length && !on; c++) on = inColor(p[0], p[1], p[2], colors[c]);
      var g = on ? 255 : 24;
      if (on) n++;
      d[k] = g; d[k + 1] = g; d[k + 2] = g; d[k + 3] = 255;
    }
    return n;
  }

  function hsvToCss(h, s, v) {
    var hh = (h * 2) % 360, ss = s / 255, vv = v / 255;
    var c = vv * ss, x = c * (1 - Math.abs(((hh / 60) % 2) - 1)), m = vv - c;
    var rgb = hh < 60 ? [c, x, 0] : hh < 120 ? [x, c, 0] : hh < 180 ? [0, c, x]
      : hh < 240 ? [0, x, c] : hh < 300 ? [x, 0, c] : [c, 0, x];
    return "rgb(" + rgb.map(function (q) { return Math.round((q + m) * 255); }).join(", ") + ")";
  }

  root.FRHsv = {
    rgbToHsv: rgbToHsv,
    inColor: inColor,
    sampleColor: sampleColor,
    maskImage: maskImage,
    hsvToCss: hsvToCss
  };
})(typeof window !== "undefined" ? window : globalThis);
