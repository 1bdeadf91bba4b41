// The 2D view: the occupancy grid ray-cast here from the streamed scans, the map points, the path from its start to
// the current pose (an arrow along the heading); wheel or pinch to zoom, drag to pan, Fit and Follow, a scale bar.
"use strict";
import { state, floats, pathXYZ, currentPose, Growable, niceLength, formatMetres, legendRow } from "./common.js";

// The same update as lidarslam.slam2d.grid.build_occupancy_grid (free cells along each beam sampled every
// 0.7 cell, the end cell a hit, both clipped), on an unbounded lattice of TILE x TILE cell tiles.
const TILE = 128;
const COLOURS = {
  unknown: "#3d434c", free: [246, 246, 243], uncertain: [168, 172, 178], occupied: [17, 17, 17],
  points: "#39f", path: "#f43", start: "#2c2", pose: "#ffcc33",
};

class LiveGrid {
  constructor() { this.tiles = new Map(); this.params = null; this.cells = 0; }
  clear() { this.tiles = new Map(); this.cells = 0; }
  tile(tx, ty) {
    const key = tx + "," + ty;
    let t = this.tiles.get(key);
    if (!t) {
      const canvas = document.createElement("canvas");
      canvas.width = canvas.height = TILE;
      const ctx = canvas.getContext("2d");
      t = { tx, ty, lo: new Float32Array(TILE * TILE), canvas, ctx, img: ctx.createImageData(TILE, TILE), dirty: true };
      this.tiles.set(key, t);
    }
    return t;
  }
  add(cx, cy, delta) {
    const g = this.params;
    const tx = Math.floor(cx / TILE), ty = Math.floor(cy / TILE);
    const t = this.tile(tx, ty);
    const i = (cy - ty * TILE) * TILE + (cx - tx * TILE);
    if (t.lo[i] === 0) this.cells += 1;
    t.lo[i] = Math.min(g.log_odds_max, Math.max(g.log_odds_min, t.lo[i] + delta));
    if (t.lo[i] === 0) this.cells -= 1;
    t.dirty = true;
  }
  castScan(origin, ends) {
    const res = this.params.resolution_m;
    const key = (cx, cy) => (cx + 1048576) * 2097152 + (cy + 1048576);
    const free = new Set(), hit = new Set();
    const [ox, oy] = origin;
    for (let k = 0; k < ends.length; k += 2) {
      const vx = ends[k] - ox, vy = ends[k + 1] - oy;
      const steps = Math.max(Math.ceil(Math.hypot(vx, vy) / (0.7 * res)), 1);
      for (let s = 0; s < steps; s++) {
        const t = s / steps;
        free.add(key(Math.floor((ox + vx * t) / res), Math.floor((oy + vy * t) / res)));
      }
      hit.add(key(Math.floor(ends[k] / res), Math.floor(ends[k + 1] / res)));
    }
    const apply = (k, delta) => this.add(Math.floor(k / 2097152) - 1048576, (k % 2097152) - 1048576, delta);
    for (const k of free) if (!hit.has(k)) apply(k, this.params.log_odds_miss);
    for (const k of hit) apply(k, this.params.log_odds_hit);
  }
  // map_server's three classes: occupied dark, free light, observed but uncertain grey; unobserved stays
  // transparent (the page's unknown colour shows through).
  paint(t) {
    const d = t.img.data;
    for (let row = 0; row < TILE; row++) {
      for (let col = 0; col < TILE; col++) {
        const lo = t.lo[row * TILE + col];
        const o = 4 * ((TILE - 1 - row) * TILE + col); // image row 0 is the tile's top (largest y)
        if (lo === 0) { d[o + 3] = 0; continue; }
        const p = 1 / (1 + Math.exp(-lo));
        const c = p >= 0.65 ? COLOURS.occupied : p <= 0.196 ? COLOURS.free : COLOURS.uncertain;
        d[o] = c[0]; d[o + 1] = c[1]; d[o + 2] = c[2]; d[o + 3] = 255;
      }
    }
    t.ctx.putImageData(t.img, 0, 0);
    t.dirty = false;
  }
}

export function make2D(mapEl, legendEl) {
  const canvas = document.createElement("canvas");
  mapEl.prepend(canvas);
  const ctx = canvas.getContext("2d");
  const grid = new LiveGrid();
  const points = new Growable(); // x, y, z
  // world (x, y) -> screen: centre (cx, cy) at the canvas middle, scale px per metre; auto: refit as the map grows
  const view = { cx: 0, cy: 0, scale: 50, follow: false, auto: true };
  state.view = view;
  let dpr = 1;
  function resize() {
    dpr = window.devicePixelRatio || 1;
    canvas.width = Math.round(mapEl.clientWidth * dpr); canvas.height = Math.round(mapEl.clientHeight * dpr);
    canvas.style.width = mapEl.clientWidth + "px"; canvas.style.height = mapEl.clientHeight + "px";
  }
  const W = () => canvas.width / dpr, H = () => canvas.height / dpr;
  const toScreen = (x, y) => [W() / 2 + (x - view.cx) * view.scale, H() / 2 - (y - view.cy) * view.scale];
  const toWorld = (sx, sy) => [view.cx + (sx - W() / 2) / view.scale, view.cy - (sy - H() / 2) / view.scale];
  state.toScreen = toScreen;

  function bounds() {
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    const add = (x, y) => { x0 = Math.min(x0, x); y0 = Math.min(y0, y); x1 = Math.max(x1, x); y1 = Math.max(y1, y); };
    const pts = points.view();
    for (let i = 0; i < pts.length; i += 3) add(pts[i], pts[i + 1]);
    const path = pathXYZ();
    for (let i = 0; i < path.length; i += 3) add(path[i], path[i + 1]);
    return isFinite(x0) ? { x0: x0 - 0.5, y0: y0 - 0.5, x1: x1 + 0.5, y1: y1 + 0.5 } : null;
  }
  function fit() {
    const b = bounds();
    if (!b) return;
    view.cx = (b.x0 + b.x1) / 2; view.cy = (b.y0 + b.y1) / 2;
    view.scale = Math.min(W() / (b.x1 - b.x0), H() / (b.y1 - b.y0));
  }
  function follow() {
    const p = currentPose();
    if (p) { view.cx = p.x; view.cy = p.y; }
  }

  function draw() {
    if (view.auto) fit();
    if (view.follow) follow();
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.fillStyle = COLOURS.unknown;
    ctx.fillRect(0, 0, W(), H());
    if (grid.params) {
      const size = TILE * grid.params.resolution_m;
      ctx.imageSmoothingEnabled = false;
      for (const t of grid.tiles.values()) {
        if (t.dirty) grid.paint(t);
        const [sx, sy] = toScreen(t.tx * size, (t.ty + 1) * size);
        ctx.drawImage(t.canvas, sx, sy, size * view.scale, size * view.scale);
      }
    }
    drawGrid();
    const pts = points.view();
    const r = Math.min(4, Math.max(1.5, 0.05 * view.scale)); // about a 5 cm cell, kept visible
    ctx.fillStyle = COLOURS.points;
    for (let i = 0; i < pts.length; i += 3) {
      const [sx, sy] = toScreen(pts[i], pts[i + 1]);
      if (sx > -4 && sy > -4 && sx < W() + 4 && sy < H() + 4) ctx.fillRect(sx - r / 2, sy - r / 2, r, r);
    }
    const path = pathXYZ();
    if (path.length) {
      ctx.strokeStyle = COLOURS.path;
      ctx.lineWidth = 2;
      ctx.lineJoin = "round";
      ctx.beginPath();
      for (let i = 0; i < path.length; i += 3) {
        const [sx, sy] = toScreen(path[i], path[i + 1]);
        if (i) ctx.lineTo(sx, sy); else ctx.moveTo(sx, sy);
      }
      ctx.stroke();
      const [x0, y0] = toScreen(path[0], path[1]);
      ctx.fillStyle = COLOURS.start;
      ctx.strokeStyle = "#111";
      ctx.lineWidth = 1.5;
      ctx.beginPath(); ctx.arc(x0, y0, 6, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
      drawPose();
    }
    drawScaleBar();
    state.drawn = state.mapSeq >= 0;
  }
  // Faint lines every scale-bar length (1, 2 or 5 x 10^k m), on the map and off it.
  function drawGrid() {
    const step = niceLength(view.scale, 60);
    const [x0, y1] = toWorld(0, 0), [x1, y0] = toWorld(W(), H());
    ctx.strokeStyle = "rgba(128, 138, 150, 0.28)";
    ctx.lineWidth = 1;
    ctx.beginPath();
    for (let x = Math.ceil(x0 / step) * step; x <= x1; x += step) {
      const sx = Math.round(toScreen(x, 0)[0]) + 0.5;
      ctx.moveTo(sx, 0); ctx.lineTo(sx, H());
    }
    for (let y = Math.ceil(y0 / step) * step; y <= y1; y += step) {
      const sy = Math.round(toScreen(0, y)[1]) + 0.5;
      ctx.moveTo(0, sy); ctx.lineTo(W(), sy);
    }
    ctx.stroke();
    state.gridStepM = step;
  }
  // The current pose: an arrow along the heading (atan2 of the rotation's first column).
  function drawPose() {
    const p = currentPose();
    const [sx, sy] = toScreen(p.x, p.y);
    const heading = Math.atan2(p.m[4], p.m[0]);
    ctx.save();
    ctx.translate(sx, sy);
    ctx.rotate(-heading); // screen y points down
    ctx.fillStyle = COLOURS.pose;
    ctx.strokeStyle = "#111";
    ctx.lineWidth = 1.5;
    ctx.beginPath(); ctx.moveTo(14, 0); ctx.lineTo(-8, 8); ctx.lineTo(-4, 0); ctx.lineTo(-8, -8); ctx.closePath();
    ctx.fill(); ctx.stroke();
    ctx.restore();
    state.poseMarker = { sx, sy, heading };
  }
  function drawScaleBar() {
    const metres = niceLength(view.scale, 60);
    const px = metres * view.scale;
    const x = 12, y = H() - 16;
    ctx.fillStyle = "rgba(20, 22, 26, 0.75)";
    ctx.fillRect(x - 6, y - 22, px + 12, 32);
    ctx.strokeStyle = "#fff";
    ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(x, y - 6); ctx.lineTo(x, y); ctx.lineTo(x + px, y); ctx.lineTo(x + px, y - 6); ctx.stroke();
    ctx.fillStyle = "#fff";
    ctx.font = "12px system-ui, sans-serif";
    ctx.fillText(formatMetres(metres), x + 2, y - 8);
    state.scaleBar = { metres, px };
  }

  // ---------------------------------------------------------------- interaction
  function zoomAt(sx, sy, factor) {
    const [wx, wy] = toWorld(sx, sy);
    view.scale = Math.min(2000, Math.max(0.05, view.scale * factor));
    if (!view.follow) { // the point under the cursor stays put
      view.cx = wx - (sx - W() / 2) / view.scale;
      view.cy = wy + (sy - H() / 2) / view.scale;
    }
    view.auto = false;
    draw();
  }
  function panBy(dx, dy) {
    view.cx -= dx / view.scale; view.cy += dy / view.scale;
    view.auto = false; view.follow = false;
    draw();
  }
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    const rect = canvas.getBoundingClientRect();
    zoomAt(e.clientX - rect.left, e.clientY - rect.top, Math.exp(-e.deltaY * 0.0015));
  }, { passive: false });
  const pointers = new Map(); // pointerId -> [x, y]: one drags, two pinch
  canvas.addEventListener("pointerdown", (e) => {
    try { canvas.setPointerCapture(e.pointerId); } catch (err) { /* a synthetic event: no capture needed */ }
    pointers.set(e.pointerId, [e.clientX, e.clientY]);
  });
  canvas.addEventListener("pointermove", (e) => {
    const last = pointers.get(e.pointerId);
    if (!last) return;
    if (pointers.size === 1) {
      panBy(e.clientX - last[0], e.clientY - last[1]);
    } else if (pointers.size === 2) {
      const other = [...pointers.entries()].find(([id]) => id !== e.pointerId)[1];
      const before = Math.hypot(last[0] - other[0], last[1] - other[1]);
      const after = Math.hypot(e.clientX - other[0], e.clientY - other[1]);
      const rect = canvas.getBoundingClientRect();
      if (before > 0) zoomAt((e.clientX + other[0]) / 2 - rect.left, (e.clientY + other[1]) / 2 - rect.top, after / before);
    }
    pointers.set(e.pointerId, [e.clientX, e.clientY]);
  });
  for (const type of ["pointerup", "pointercancel"]) canvas.addEventListener(type, (e) => pointers.delete(e.pointerId));
  canvas.style.touchAction = "none";
  // the map's box changes with the window and with the header (its status line wraps): redraw at the new size
  new ResizeObserver(() => { resize(); draw(); }).observe(mapEl);
  resize();

  legendEl.append(
    legendRow({ background: `rgb(${COLOURS.occupied})`, border: "1px solid #888" }, "occupied"),
    legendRow({ background: `rgb(${COLOURS.free})` }, "free"),
    legendRow({ background: COLOURS.unknown, border: "1px solid #888" }, "not seen"),
    legendRow({ background: COLOURS.points }, "map points"),
    legendRow({ background: COLOURS.path, height: "3px" }, "path"),
    legendRow({ background: COLOURS.start, borderRadius: "50%" }, "start"),
    legendRow({ background: COLOURS.pose, clipPath: "polygon(0 0, 100% 50%, 0 100%, 30% 50%)" }, "current pose"),
    legendRow({ border: "1px solid rgb(128, 138, 150)", background: "transparent" }, "grid: the scale bar's step"),
  );

  function applyDelta(msg) {
    if (msg.full) { points.clear(); grid.clear(); }
    if (msg.grid) grid.params = msg.grid;
    points.push(floats(msg.points));
    for (const scan of msg.scans || []) grid.castScan(scan.origin, floats(scan.ends));
    state.mapPoints = points.length / 3;
    state.gridCells = grid.cells;
  }
  return {
    applyDelta, draw,
    fit: () => { view.auto = true; view.follow = false; draw(); },
    setFollow: (on) => { view.follow = on; if (on) view.auto = false; draw(); },
    zoom: (factor) => zoomAt(W() / 2, H() / 2, factor),
  };
}
