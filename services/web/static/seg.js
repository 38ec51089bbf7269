// PortCAS in-page marker segmenter: the Python segmenter's algorithm (libs/segmentation/core.py)
// on RGBA frames, so a phone's browser sends the same centroids the Python segmenter would.
//
// 1. HSV threshold: OpenCV's exact 8-bit BGR->HSV (fixed-point tables, hue 0-179) and inRange,
//    with red hue wrap-around, precomputed for all 2^24 colours into a lookup table (one bit per
//    instrument), so a pixel costs one lookup. WebGL can do the same per pixel (hsvShader below).
//    Camera frames are read as their own YUV planes (YuvFrames: a 1.4 MB copy, no RGB at all)
//    through a table indexed by (y, u, v) that the browser's own YUV -> RGBA conversion built
//    (buildYuvLut), so every pixel gets the bits its RGBA would get (checked on real frames).
// 2. Candidates on a 2x-downsampled mask (nearest pixel, as cv2.resize INTER_NEAREST), the same
//    size and shape pre-filters, refined at full resolution in a padded ROI.
// 3. In each ROI: morphological open then close with OpenCV's elliptic kernel (erode treats the
//    outside as set, dilate as clear, as OpenCV's default border does), external contours by
//    border following (8-connected), and the contour polygon's moments (Green's theorem, as
//    cv2.moments on a contour): area, centroid, roundness, circularity (4 pi A / P^2).
// A clean disc (not on the image border, roundness >= clean_roundness, passing the shape tests)
// takes the moment centroid, exactly as in Python. A blob that is not clean (a shaft or the image
// border cut the marker) needs the Python segmenter's cone fit, which needs the camera model:
// process() then returns that instrument's candidate blobs with their outlines (point for point
// what cv2.findContours gives) in `blobs`, and the gateway fits them (fit_partial_marker).
(function (global) {
  "use strict";

  const SHIFT = 12;
  const SDIV = new Int32Array(256);
  const HDIV = new Int32Array(256);
  for (let i = 1; i < 256; i++) {
    SDIV[i] = Math.round((255 << SHIFT) / i);
    HDIV[i] = Math.round((180 << SHIFT) / (6 * i));
  }
  const HALF = 1 << (SHIFT - 1);

  // Bit k set when (r, g, b) matches colour k: OpenCV's RGB2HSV_b (8 bit, hue 0-179, fixed
  // point) then inRange, the hue range of a colour split into one or two [lo, hi] boxes (red
  // wraps around 180).
  function colourBoxes(colours) {
    const boxes = [];
    colours.slice(0, 8).forEach((c, k) => {
      const lo = c.hsv_low, hi = c.hsv_high;
      if (lo[0] <= hi[0]) boxes.push([1 << k, lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]]);
      else {
        boxes.push([1 << k, lo[0], 179, lo[1], hi[1], lo[2], hi[2]]);
        boxes.push([1 << k, 0, hi[0], lo[1], hi[1], lo[2], hi[2]]);
      }
    });
    return boxes;
  }

  function colourBits(r, g, b, boxes) {
    let v = b, vmin = b;
    if (g > v) v = g;
    if (r > v) v = r;
    if (g < vmin) vmin = g;
    if (r < vmin) vmin = r;
    const diff = v - vmin;
    const vr = v === r ? -1 : 0;
    const vg = v === g ? -1 : 0;
    const s = (diff * SDIV[v] + HALF) >> SHIFT;
    let h = (vr & (g - b)) + (~vr & ((vg & (b - r + 2 * diff)) + (~vg & (r - g + 4 * diff))));
    h = (h * HDIV[diff] + HALF) >> SHIFT;
    if (h < 0) h += 180;
    let bits = 0;
    for (let i = 0; i < boxes.length; i++) {
      const q = boxes[i];
      if (h >= q[1] && h <= q[2] && s >= q[3] && s <= q[4] && v >= q[5] && v <= q[6]) bits |= q[0];
    }
    return bits;
  }

  // 16 MB table: bit k of lut[(r << 16) | (g << 8) | b] is set when the colour matches colour k.
  function buildLut(colours) {
    const lut = new Uint8Array(1 << 24);
    const boxes = colourBoxes(colours);
    for (let r = 0; r < 256; r++) {
      for (let g = 0; g < 256; g++) {
        const base = (r << 16) | (g << 8);
        for (let b = 0; b < 256; b++) lut[base | b] = colourBits(r, g, b, boxes);
      }
    }
    return lut;
  }

  // The same table indexed by the camera's own samples, lut[(y << 16) | (u << 8) | v], so a frame
  // is thresholded without converting it to RGB at all. Built from the browser's own YUV -> RGBA
  // conversion (VideoFrame.copyTo) of frames holding every (y, u, v) once, in the camera's colour
  // space: a pixel then gets exactly the bits its RGBA (drawImage, getImageData) would get.
  // YuvFrames.selfTest checks that on real frames (it fails if the browser filtered the chroma).
  async function buildYuvLut(colours, colorSpace) {
    const lut = new Uint8Array(1 << 24);
    const boxes = colourBoxes(colours);
    const W = 1024, H = 1024, CW = W / 2, CH = H / 2;
    const planes = new Uint8Array(W * H + 2 * CW * CH);
    const rgba = new Uint8Array(W * H * 4);
    const yOff = 0, uOff = W * H, vOff = W * H + CW * CH;
    // a chroma sample covers a 2x2 luma block: 64 samples x 4 luma values = all 256 y per (u, v)
    const pairsPerFrame = (CW * CH) / 64;
    for (let p0 = 0; p0 < 65536; p0 += pairsPerFrame) {
      for (let s = 0; s < CW * CH; s++) {
        const pair = p0 + (s >> 6), k = s & 63, cx = s % CW, cy = (s - cx) / CW;
        planes[uOff + s] = pair >> 8;
        planes[vOff + s] = pair & 255;
        for (let d = 0; d < 4; d++) planes[yOff + (2 * cy + (d >> 1)) * W + 2 * cx + (d & 1)] = 4 * k + d;
      }
      const f = new VideoFrame(planes, { format: "I420", codedWidth: W, codedHeight: H, timestamp: 0,
        colorSpace });
      try { await f.copyTo(rgba, { format: "RGBA" }); } finally { f.close(); }
      for (let i = 0, n = W * H; i < n; i++) {
        const x = i % W, yy = (i - x) / W, c = (yy >> 1) * CW + (x >> 1);
        lut[(planes[i] << 16) | (planes[uOff + c] << 8) | planes[vOff + c]] =
          colourBits(rgba[4 * i], rgba[4 * i + 1], rgba[4 * i + 2], boxes);
      }
    }
    // uvAny[(u << 8) | v]: 0 when no luma value gives that chroma a colour, so most background
    // pixels are decided from their chroma without touching the 16 MB table (same answer).
    const uvAny = new Uint8Array(65536);
    for (let i = 0; i < 1 << 24; i++) uvAny[i & 0xffff] |= lut[i];
    lut.uvAny = uvAny;
    return lut;
  }

  // OpenCV getStructuringElement(MORPH_ELLIPSE, (size, size)) as a list of [dx, dy] offsets.
  function ellipseKernel(size) {
    if (size <= 1) return null;
    const r = Math.floor(size / 2), c = Math.floor(size / 2);
    const inv = r ? 1 / (r * r) : 0;
    const out = [];
    for (let i = 0; i < size; i++) {
      const dy = i - r;
      let j1 = 0, j2 = 0;
      if (Math.abs(dy) <= r) {
        const dx = Math.round(c * Math.sqrt((r * r - dy * dy) * inv));
        j1 = Math.max(c - dx, 0);
        j2 = Math.min(c + dx + 1, size);
      }
      for (let j = j1; j < j2; j++) out.push([j - c, i - r]);
    }
    return out;
  }

  // erode (isErode) or dilate a 0/1 mask of w x h with kernel offsets; OpenCV default border.
  function morph(src, w, h, kernel, isErode) {
    const dst = new Uint8Array(w * h);
    for (let y = 0; y < h; y++) {
      for (let x = 0; x < w; x++) {
        let val = isErode ? 1 : 0;
        for (let k = 0; k < kernel.length; k++) {
          const xx = x + kernel[k][0], yy = y + kernel[k][1];
          if (xx < 0 || yy < 0 || xx >= w || yy >= h) continue; // border never decides
          const p = src[yy * w + xx];
          if (isErode) {
            if (!p) { val = 0; break; }
          } else if (p) { val = 1; break; }
        }
        dst[y * w + x] = val;
      }
    }
    return dst;
  }

  // 8 neighbours, counter-clockwise on screen starting east (x right, y down): E NE N NW W SW S SE
  const DX = [1, 1, 0, -1, -1, -1, 0, 1];
  const DY = [0, -1, -1, -1, 0, 1, 1, 1];

  // Outer borders of the 8-connected blobs of mask (w x h, 0/1): list of point lists [x0,y0,...].
  // labelBuf: a reused all-zero label image; rows: the only rows (ascending) with set pixels.
  function outerContours(mask, w, h, labelBuf, rows) {
    const label = labelBuf || new Int32Array(w * h);
    const contours = [];
    let next = 1;
    const stack = [];
    for (let r = 0, nr = rows ? rows.length : h; r < nr; r++) {
      const y = rows ? rows[r] : r;
      for (let x = 0; x < w; x++) {
        const i = y * w + x;
        if (!mask[i] || label[i]) continue;
        // flood-fill the blob so its other border pixels do not start new contours
        const id = next++;
        label[i] = id;
        stack.push(i);
        while (stack.length) {
          const j = stack.pop();
          const jx = j % w, jy = (j - jx) / w;
          for (let d = 0; d < 8; d++) {
            const nx = jx + DX[d], ny = jy + DY[d];
            if (nx < 0 || ny < 0 || nx >= w || ny >= h) continue;
            const n = ny * w + nx;
            if (mask[n] && !label[n]) { label[n] = id; stack.push(n); }
          }
        }
        contours.push(traceBorder(mask, w, h, x, y));
      }
    }
    return contours;
  }

  function isSet(mask, w, h, x, y) {
    return x >= 0 && y >= 0 && x < w && y < h && mask[y * w + x] !== 0;
  }

  // Suzuki-Abe border following from (x, y), the first pixel of its blob in raster order.
  function traceBorder(mask, w, h, x, y) {
    const pts = [x, y];
    // 3.1: from the west neighbour, clockwise, find the first set neighbour
    let d1 = -1;
    for (let k = 0; k < 8; k++) {
      const d = (4 - k + 8) % 8; // W, NW.. clockwise on screen = decreasing index
      if (isSet(mask, w, h, x + DX[d], y + DY[d])) { d1 = d; break; }
    }
    if (d1 < 0) return pts; // single pixel
    const x1 = x + DX[d1], y1 = y + DY[d1];
    let x2 = x1, y2 = y1, x3 = x, y3 = y;
    for (let guard = 0; guard < 4 * w * h + 8; guard++) {
      // 3.4: from the element after (x2, y2), counter-clockwise around (x3, y3)
      let dPrev = 0;
      for (let d = 0; d < 8; d++) if (x3 + DX[d] === x2 && y3 + DY[d] === y2) { dPrev = d; break; }
      let x4 = x3, y4 = y3;
      for (let k = 1; k <= 8; k++) {
        const d = (dPrev + k) % 8;
        if (isSet(mask, w, h, x3 + DX[d], y3 + DY[d])) { x4 = x3 + DX[d]; y4 = y3 + DY[d]; break; }
      }
      if (x4 === x && y4 === y && x3 === x1 && y3 === y1) break;
      x2 = x3; y2 = y3; x3 = x4; y3 = y4;
      pts.push(x3, y3);
    }
    return pts;
  }

  // cv2.moments of a closed polygon (Green's theorem); returns null for a zero area.
  function contourMoments(pts) {
    const n = pts.length / 2;
    let a00 = 0, a10 = 0, a01 = 0, a20 = 0, a11 = 0, a02 = 0;
    let xp = pts[2 * n - 2], yp = pts[2 * n - 1];
    for (let i = 0; i < n; i++) {
      const xi = pts[2 * i], yi = pts[2 * i + 1];
      const dxy = xp * yi - xi * yp;
      const xs = xp + xi, ys = yp + yi;
      a00 += dxy;
      a10 += dxy * xs;
      a01 += dxy * ys;
      a20 += dxy * (xp * xs + xi * xi);
      a11 += dxy * (xp * (ys + yp) + xi * (ys + yi));
      a02 += dxy * (yp * ys + yi * yi);
      xp = xi; yp = yi;
    }
    if (Math.abs(a00) <= 1.1920928955078125e-7) return null;
    const s = a00 > 0 ? 1 : -1;
    const m00 = s * a00 / 2, m10 = s * a10 / 6, m01 = s * a01 / 6;
    const m20 = s * a20 / 12, m11 = s * a11 / 24, m02 = s * a02 / 12;
    const cx = m10 / m00, cy = m01 / m00;
    return { m00, cx, cy, mu20: m20 - cx * m10, mu11: m11 - cx * m01, mu02: m02 - cy * m01 };
  }

  function arcLength(pts) {
    const n = pts.length / 2;
    let p = 0;
    let xp = pts[2 * n - 2], yp = pts[2 * n - 1];
    for (let i = 0; i < n; i++) {
      p += Math.hypot(pts[2 * i] - xp, pts[2 * i + 1] - yp);
      xp = pts[2 * i]; yp = pts[2 * i + 1];
    }
    return p;
  }

  function bbox(pts) {
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    for (let i = 0; i < pts.length; i += 2) {
      if (pts[i] < x0) x0 = pts[i];
      if (pts[i] > x1) x1 = pts[i];
      if (pts[i + 1] < y0) y0 = pts[i + 1];
      if (pts[i + 1] > y1) y1 = pts[i + 1];
    }
    return [x0, y0, x1 - x0 + 1, y1 - y0 + 1];
  }

  class Segmenter {
    // config: the gateway's "config" message (colours, segmenter settings)
    constructor(config, lut) {
      this.colours = config.colours.slice(0, 8);
      this.cfg = Object.assign(
        { min_area_px: 20, max_area_px: 60000, min_circularity: 0.55, min_roundness: 0.75,
          open_px: 3, close_px: 3, clean_roundness: 0.95, downsample: 2, candidates: 3 },
        config.segmenter || {});
      this.lut = lut === false ? null : lut || buildLut(this.colours);
      this.openK = ellipseKernel(this.cfg.open_px);
      this.closeK = ellipseKernel(this.cfg.close_px);
      this.small = null;
      this.u32 = null;
    }

    // rgba: Uint8ClampedArray / Uint8Array of w*h*4. Returns {markers, blobs}: markers are final
    // (one per instrument, clean discs); blobs are the candidates of instruments whose best blob
    // is not clean, for the gateway to fit, in the order the Python segmenter considers them.
    process(rgba, w, h) {
      this.u32 = new Uint32Array(rgba.buffer, rgba.byteOffset, w * h);
      try { return this._process(w, h); } finally { this.u32 = null; }
    }

    // bits4: RGBA bytes whose red channel holds the colour bits (GlThreshold.run), row 0 = top.
    processBits(bits4, w, h) {
      this.gbits = bits4;
      try { return this._process(w, h); } finally { this.gbits = null; }
    }

    // yuv: a camera frame's planes as YuvFrames.read gives them ({y, u, v, strideY, strideUV,
    // stepUV}); thresholded with the table from buildYuvLut (no RGB conversion).
    processYuv(yuv, ylut, w, h) {
      this.yuv = yuv; this.ylut = ylut;
      try { return this._process(w, h); } finally { this.yuv = null; }
    }

    // The colour bits of n pixels of row y starting at x with step dx into out[o..o+n).
    _bitsRow(out, o, w, x, y, n, dx) {
      const yuv = this.yuv, gb = this.gbits;
      let any = 0;
      if (yuv) {
        const Y = yuv.y, U = yuv.u, V = yuv.v, lut = this.ylut, st = yuv.stepUV;
        const uvAny = lut.uvAny, yRow = y * yuv.strideY, cRow = (y >> 1) * yuv.strideUV;
        for (let i = 0, xx = x; i < n; i++, xx += dx) {
          const c = cRow + (xx >> 1) * st, uv = (U[c] << 8) | V[c];
          const b = uvAny[uv] === 0 ? 0 : lut[(Y[yRow + xx] << 16) | uv];
          out[o + i] = b; any |= b;
        }
      } else if (gb) {
        const row = y * w;
        for (let i = 0, xx = x; i < n; i++, xx += dx) { const b = gb[4 * (row + xx)]; out[o + i] = b; any |= b; }
      } else {
        const u32 = this.u32, lut = this.lut, row = y * w;
        for (let i = 0, xx = x; i < n; i++, xx += dx) {
          const px = u32[row + xx]; // little-endian RGBA
          const b = lut[((px & 0xff) << 16) | (px & 0xff00) | ((px >>> 16) & 0xff)];
          out[o + i] = b; any |= b;
        }
      }
      return any;
    }

    _process(w, h) {
      const ds = this.cfg.downsample;
      const sw = Math.floor(w / ds), sh = Math.floor(h / ds);
      // Only the downsampled grid is thresholded for the whole frame (nearest pixel, as the
      // Python full search's INTER_NEAREST resize); full resolution only inside candidate ROIs.
      if (!this.small || this.small.length !== sw * sh) {
        this.small = new Uint8Array(sw * sh);
        this.smallK = new Uint8Array(sw * sh);
        this.label = new Int32Array(sw * sh);
        this.rowBits = new Uint8Array(sh);
      }
      const small = this.small, rowBits = this.rowBits;
      let any = 0;
      for (let y = 0; y < sh; y++) any |= rowBits[y] = this._bitsRow(small, y * sw, w, 0, y * ds, sw, ds);
      const markers = [], blobs = [];
      for (let k = 0; k < this.colours.length; k++) {
        if (!(any & (1 << k))) continue;
        const r = this._searchFull(w, h, k);
        if (r.marker) markers.push(r.marker);
        else for (const b of r.blobs) blobs.push(b);
      }
      return { markers, blobs };
    }

    _searchFull(w, h, k) {
      const cfg = this.cfg, bit = 1 << k;
      const ds = cfg.downsample, sw = Math.floor(w / ds), sh = Math.floor(h / ds);
      // Only rows holding colour k are copied, searched and cleared again (smallK and label stay
      // all zero between calls): most of the frame is background.
      const small = this.smallK, grid = this.small, label = this.label, rows = [];
      for (let y = 0; y < sh; y++) {
        if (!(this.rowBits[y] & bit)) continue;
        rows.push(y);
        for (let i = y * sw, e = i + sw; i < e; i++) small[i] = (grid[i] & bit) ? 1 : 0;
      }
      const minAreaSmall = Math.max(1, cfg.min_area_px / (ds * ds) * 0.5);
      const cands = [];
      const contours = outerContours(small, sw, sh, label, rows);
      for (const y of rows) { small.fill(0, y * sw, (y + 1) * sw); label.fill(0, y * sw, (y + 1) * sw); }
      for (const pts of contours) {
        const [bx, by, bw, bh] = bbox(pts);
        const m = pts.length >= 6 ? contourMoments(pts) : null;
        const area = m ? m.m00 : 0;
        if (Math.max(bw, bh) < 2 && area < minAreaSmall) continue;
        if (area * ds * ds > cfg.max_area_px * 1.5) continue;
        if (Math.min(bw, bh) > 0 && Math.max(bw, bh) / Math.min(bw, bh) > 4 && Math.max(bw, bh) > 8) continue;
        cands.push([area, bx, by, bw, bh]);
      }
      cands.sort((a, b) => b[0] - a[0] || b[1] - a[1] || b[2] - a[2] || b[3] - a[3] || b[4] - a[4]);
      let best = null, needFit = false;
      const all = [];
      cands.slice(0, cfg.candidates).forEach(([, bx, by, bw, bh], roiIndex) => {
        const pad = 4 + Math.floor(Math.max(bw, bh) * ds / 2);
        const roi = [Math.max(0, bx * ds - pad), Math.max(0, by * ds - pad),
          Math.min(w, (bx + bw) * ds + pad), Math.min(h, (by + bh) * ds + pad)];
        for (const b of this._blobs(w, h, k, roi)) {
          b.roi = roiIndex;
          all.push(b);
          if (!b.clean) needFit = true;
        }
      });
      if (needFit) return { marker: null, blobs: all };
      // all clean: per ROI the largest (first on ties), then across ROIs the largest
      for (const b of all) if (!best || b.area_px > best.area_px) best = b;
      if (!best) return { marker: null, blobs: [] };
      return { marker: { inst: best.inst, uv_px: best.uv_px, area_px: best.area_px,
        roundness: best.roundness, circularity: best.circularity }, blobs: [] };
    }

    // Blobs of colour k in roi that pass the area limits, in contour order.
    _blobs(w, h, k, roi) {
      const cfg = this.cfg, bit = 1 << k;
      const [x0, y0, x1, y1] = roi, rw = x1 - x0, rh = y1 - y0;
      let mask = new Uint8Array(rw * rh);
      for (let y = 0; y < rh; y++) this._bitsRow(mask, y * rw, w, x0, y + y0, rw, 1);
      for (let i = 0; i < mask.length; i++) mask[i] = (mask[i] & bit) ? 1 : 0;
      if (this.openK) mask = morph(morph(mask, rw, rh, this.openK, true), rw, rh, this.openK, false);
      if (this.closeK) mask = morph(morph(mask, rw, rh, this.closeK, false), rw, rh, this.closeK, true);
      const out = [];
      for (const pts of outerContours(mask, rw, rh)) {
        const m = pts.length >= 6 ? contourMoments(pts) : null;
        if (!m) continue;
        const area = m.m00;
        if (area < cfg.min_area_px || area > cfg.max_area_px) continue;
        const [bx, by, bw, bh] = bbox(pts);
        const onBorder = bx + x0 <= 0 || by + y0 <= 0 || bx + x0 + bw >= w || by + y0 + bh >= h;
        const per = arcLength(pts);
        const circ = per > 0 ? Math.min(1, 4 * Math.PI * area / (per * per)) : 0;
        const mu20 = m.mu20 / area, mu02 = m.mu02 / area, mu11 = m.mu11 / area;
        const common = Math.sqrt(Math.max(0, (mu20 - mu02) ** 2 + 4 * mu11 * mu11));
        const major = (mu20 + mu02 + common) / 2, minor = (mu20 + mu02 - common) / 2;
        const roundness = major > 0 ? Math.sqrt(Math.max(minor, 0) / major) : 0;
        const passes = circ >= cfg.min_circularity && roundness >= cfg.min_roundness;
        const clean = !onBorder && passes && roundness >= cfg.clean_roundness;
        const b = { inst: this.colours[k].inst, uv_px: [m.cx + x0, m.cy + y0], area_px: area,
          roundness: Math.min(1, roundness), circularity: circ, passes, on_border: onBorder, clean };
        if (!clean) {
          const o = new Array(pts.length);
          for (let i = 0; i < pts.length; i += 2) { o[i] = pts[i] + x0; o[i + 1] = pts[i + 1] + y0; }
          b.outline = o;
        }
        out.push(b);
      }
      return out;
    }
  }

  // Camera frames as their own YUV planes (WebCodecs VideoFrame from the video element): one
  // copy of 1.4 MB instead of drawImage + getImageData of 3.7 MB of RGBA, and no conversion.
  // I420 (Chrome's camera frames on desktop and most Android) and NV12 (interleaved chroma);
  // other formats, or GPU-only frames (format null), are refused and the page uses a canvas.
  class YuvFrames {
    constructor() { this.buf = null; this.planes = null; this.format = ""; }

    static supported() {
      return typeof VideoFrame !== "undefined" && typeof VideoFrame.prototype.copyTo === "function";
    }

    // source: a video element (or a VideoFrame); returns the planes (valid until the next read).
    async read(source) {
      const f = source instanceof VideoFrame ? source : new VideoFrame(source);
      try {
        if (f.format !== "I420" && f.format !== "NV12") throw new Error(`camera frames are ${f.format}`);
        const size = f.allocationSize();
        if (!this.buf || this.buf.length !== size) this.buf = new Uint8Array(size);
        const layout = await f.copyTo(this.buf);
        const b = this.buf, nv12 = f.format === "NV12";
        this.format = f.format;
        this.colorSpace = f.colorSpace.toJSON ? f.colorSpace.toJSON() : {};
        this.width = f.visibleRect ? f.visibleRect.width : f.codedWidth;
        this.height = f.visibleRect ? f.visibleRect.height : f.codedHeight;
        this.rotation = f.rotation || 0; // degrees the browser turns the frame for display
        this.planes = {
          y: b.subarray(layout[0].offset), strideY: layout[0].stride,
          u: b.subarray(layout[1].offset), strideUV: layout[1].stride,
          v: b.subarray(nv12 ? layout[1].offset + 1 : layout[2].offset), stepUV: nv12 ? 2 : 1,
        };
        return this.planes;
      } finally {
        if (f !== source) f.close();
      }
    }

    // True when every pixel of a real frame gets the same colour bits from ylut as from the
    // browser's RGBA of that frame (exact integer HSV); false if the browser filters chroma or
    // converts differently from the frames buildYuvLut used.
    static async selfTest(source, ylut, colours) {
      const f = new VideoFrame(source);
      try {
        const w = f.visibleRect ? f.visibleRect.width : f.codedWidth;
        const h = f.visibleRect ? f.visibleRect.height : f.codedHeight;
        const rgba = new Uint8Array(w * h * 4);
        await f.copyTo(rgba, { format: "RGBA" });
        const planes = await new YuvFrames().read(f);
        const boxes = colourBoxes(colours);
        let hits = 0;
        for (let y = 0; y < h; y++) {
          const yRow = y * planes.strideY, cRow = (y >> 1) * planes.strideUV;
          for (let x = 0; x < w; x++) {
            const c = cRow + (x >> 1) * planes.stepUV, i = 4 * (y * w + x);
            const want = colourBits(rgba[i], rgba[i + 1], rgba[i + 2], boxes);
            if (ylut[(planes.y[yRow + x] << 16) | (planes.u[c] << 8) | planes.v[c]] !== want) return false;
            if (want) hits++;
          }
        }
        return { hits };
      } finally {
        f.close();
      }
    }
  }

  // WebGL2: the same integer HSV threshold per pixel on the GPU (bit k of the red channel set when
  // the pixel matches colour k). The fixed-point tables come in as uniforms so the arithmetic is
  // OpenCV's, integer for integer; texelFetch reads each source pixel unfiltered.
  const VERT = `#version 300 es
in vec2 p; void main() { gl_Position = vec4(p, 0.0, 1.0); }`;
  const hsvShader = `#version 300 es
precision highp float; precision highp int;
uniform highp sampler2D frame; uniform ivec4 SDIV4[64]; uniform ivec4 HDIV4[64];
uniform ivec3 lo[8]; uniform ivec3 hi[8]; uniform int n;
out vec4 outBits;
int sdiv(int v) { return SDIV4[v >> 2][v & 3]; }
int hdiv(int d) { return HDIV4[d >> 2][d & 3]; }
bool inr(ivec3 p, ivec3 a, ivec3 b) { return all(greaterThanEqual(p, a)) && all(lessThanEqual(p, b)); }
void main() {
  ivec3 c = ivec3(round(texelFetch(frame, ivec2(gl_FragCoord.xy), 0).rgb * 255.0));
  int r = c.r, g = c.g, b = c.b;
  int v = max(b, max(g, r)), vmin = min(b, min(g, r)), diff = v - vmin;
  int vr = v == r ? -1 : 0, vg = v == g ? -1 : 0;
  int s = (diff * sdiv(v) + 2048) >> 12;
  int h = (vr & (g - b)) + (~vr & ((vg & (b - r + 2 * diff)) + (~vg & (r - g + 4 * diff))));
  h = (h * hdiv(diff) + 2048) >> 12; if (h < 0) h += 180;
  ivec3 p = ivec3(h, s, v); int bits = 0;
  for (int k = 0; k < 8; k++) {
    if (k >= n) break;
    bool m = lo[k].x <= hi[k].x ? inr(p, lo[k], hi[k])
      : (inr(p, lo[k], ivec3(179, hi[k].yz)) || inr(p, ivec3(0, lo[k].yz), hi[k]));
    if (m) bits |= 1 << k;
  }
  outBits = vec4(float(bits) / 255.0, 0.0, 0.0, 1.0);
}`;

  class GlThreshold {
    constructor(colours) {
      const canvas = typeof OffscreenCanvas !== "undefined" ? new OffscreenCanvas(1, 1) : document.createElement("canvas");
      const gl = canvas.getContext("webgl2", { antialias: false, premultipliedAlpha: false, depth: false });
      if (!gl) throw new Error("no WebGL2 in this browser");
      this.gl = gl; this.canvas = canvas; this.w = 0; this.h = 0; this.out = null;
      const sh = (type, src) => {
        const o = gl.createShader(type); gl.shaderSource(o, src); gl.compileShader(o);
        if (!gl.getShaderParameter(o, gl.COMPILE_STATUS)) throw new Error("shader: " + gl.getShaderInfoLog(o));
        return o;
      };
      const prog = gl.createProgram();
      gl.attachShader(prog, sh(gl.VERTEX_SHADER, VERT));
      gl.attachShader(prog, sh(gl.FRAGMENT_SHADER, hsvShader));
      gl.linkProgram(prog);
      if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error("link: " + gl.getProgramInfoLog(prog));
      gl.useProgram(prog);
      const buf = gl.createBuffer();
      gl.bindBuffer(gl.ARRAY_BUFFER, buf);
      gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([-1, -1, 3, -1, -1, 3]), gl.STATIC_DRAW);
      const loc = gl.getAttribLocation(prog, "p");
      gl.enableVertexAttribArray(loc);
      gl.vertexAttribPointer(loc, 2, gl.FLOAT, false, 0, 0);
      const pack = (t) => { const a = new Int32Array(256); a.set(t); return a; };
      gl.uniform4iv(gl.getUniformLocation(prog, "SDIV4"), pack(SDIV));
      gl.uniform4iv(gl.getUniformLocation(prog, "HDIV4"), pack(HDIV));
      const n = Math.min(colours.length, 8), lo = new Int32Array(24), hi = new Int32Array(24);
      for (let k = 0; k < n; k++) { lo.set(colours[k].hsv_low, 3 * k); hi.set(colours[k].hsv_high, 3 * k); }
      gl.uniform3iv(gl.getUniformLocation(prog, "lo"), lo);
      gl.uniform3iv(gl.getUniformLocation(prog, "hi"), hi);
      gl.uniform1i(gl.getUniformLocation(prog, "n"), n);
      gl.uniform1i(gl.getUniformLocation(prog, "frame"), 0);
      this.tex = gl.createTexture();
      gl.activeTexture(gl.TEXTURE0);
      gl.bindTexture(gl.TEXTURE_2D, this.tex);
      for (const [k, v] of [[gl.TEXTURE_MIN_FILTER, gl.NEAREST], [gl.TEXTURE_MAG_FILTER, gl.NEAREST],
        [gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE], [gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE]]) gl.texParameteri(gl.TEXTURE_2D, k, v);
      gl.pixelStorei(gl.UNPACK_PREMULTIPLY_ALPHA_WEBGL, false);
      gl.pixelStorei(gl.UNPACK_COLORSPACE_CONVERSION_WEBGL, gl.NONE);
      gl.pixelStorei(gl.UNPACK_FLIP_Y_WEBGL, false);
    }

    // The GPU's name; software renderers (SwiftShader, llvmpipe) are slower than the lookup table.
    renderer() {
      const gl = this.gl, ext = gl.getExtension("WEBGL_debug_renderer_info");
      return String(gl.getParameter(ext ? ext.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
    }

    get software() {
      return /swiftshader|llvmpipe|software|softpipe/i.test(this.renderer());
    }

    // source: a video element, ImageData or canvas of w x h; returns RGBA bytes, row 0 = top.
    run(source, w, h) {
      const gl = this.gl;
      if (w !== this.w || h !== this.h) {
        this.canvas.width = w; this.canvas.height = h; this.w = w; this.h = h;
        this.out = new Uint8Array(w * h * 4);
        gl.viewport(0, 0, w, h);
      }
      gl.bindTexture(gl.TEXTURE_2D, this.tex);
      gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA, gl.RGBA, gl.UNSIGNED_BYTE, source);
      gl.drawArrays(gl.TRIANGLES, 0, 3);
      gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, this.out);
      return this.out;
    }
  }

  // True when the GPU threshold agrees with the exact integer HSV for every colour in a test
  // image (a GPU with less than 32-bit integers, or a colour-managed upload, would not).
  function glSelfTest(gl, colours) {
    const w = 256, h = 64, data = new Uint8ClampedArray(w * h * 4);
    let seed = 12345;
    const rnd = () => ((seed = (seed * 1103515245 + 12345) & 0x7fffffff) >>> 7) & 255;
    for (let i = 0; i < w * h; i++) {
      const c = colours[i % colours.length].rgb || [rnd(), rnd(), rnd()];
      const jitter = i % 3 === 0;
      data[4 * i] = jitter ? rnd() : Math.max(0, Math.min(255, c[0] + (rnd() % 41) - 20));
      data[4 * i + 1] = jitter ? rnd() : Math.max(0, Math.min(255, c[1] + (rnd() % 41) - 20));
      data[4 * i + 2] = jitter ? rnd() : Math.max(0, Math.min(255, c[2] + (rnd() % 41) - 20));
      data[4 * i + 3] = 255;
    }
    const out = gl.run(new ImageData(data, w, h), w, h);
    const boxes = colourBoxes(colours);
    for (let i = 0; i < w * h; i++) {
      if (out[4 * i] !== colourBits(data[4 * i], data[4 * i + 1], data[4 * i + 2], boxes)) return false;
    }
    return true;
  }

  global.PortcasSeg = { Segmenter, GlThreshold, glSelfTest, buildLut, buildYuvLut, YuvFrames, colourBits, colourBoxes, ellipseKernel, outerContours, contourMoments, hsvShader };
})(typeof self !== "undefined" ? self : this);
