// One session, live: the 2D occupancy grid with the robot's path on a canvas, or the 3D point map with the
// camera trajectory in three.js (orbit and zoom). Everything comes from the server-sent event stream
// /api/v1/sessions/{id}/events (read with fetch so the bearer token travels in the Authorization header):
// `pose` per processed frame, `mapdelta` per commit group with what the map gained (appended here, no download),
// a `full` mapdelta after a loop closure moved the poses (replaces the map and corrects the path).
"use strict";

const sid = location.pathname.split("/").filter(Boolean).pop();
const token = new URLSearchParams(location.hash.replace(/^#/, "")).get("token") || "";
const auth = { Authorization: "Bearer " + token };
const statusEl = document.getElementById("status");
const mapEl = document.getElementById("map");
// poses: every frame's 16-number pose, in stream order (seqs beside); corrected: seq -> [x, y, z] of the newest
// full refresh (the loop-closed path); mapSeq: the newest frame the shown map includes.
const state = {
  kind: null, poses: [], seqs: [], corrected: new Map(), mapPoints: 0, mapSeq: -1, checkpointSeq: -1,
  deltas: 0, fulls: 0, gridCells: 0, drawn: false, errors: 0,
};
window.lidarslamViewer = state;

function showError(message) {
  const el = document.getElementById("error");
  el.className = "error";
  el.textContent = message;
}

async function getJSON(path) {
  const res = await fetch(path, { headers: auth });
  const body = await res.json();
  if (!res.ok) throw new Error(body.error || res.statusText);
  return body;
}

function updateStatus() {
  statusEl.textContent = `${state.poses.length} poses · map ${state.mapPoints} points up to frame ${state.mapSeq}` +
    ` (${state.deltas} updates, ${state.fulls} full)` + (state.errors ? ` · ${state.errors} frame errors` : "");
}

function floats(b64) {
  const bin = atob(b64 || "");
  const bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  return new Float32Array(bytes.buffer);
}

// The path: each frame's own pose, or its corrected position from the newest full refresh.
function pathXYZ() {
  const out = new Float32Array(state.poses.length * 3);
  state.poses.forEach((p, i) => {
    const c = state.corrected.get(state.seqs[i]);
    out[3 * i] = c ? c[0] : p[3]; out[3 * i + 1] = c ? c[1] : p[7]; out[3 * i + 2] = c ? c[2] : p[11];
  });
  return out;
}

function correctPath(msg) {
  state.corrected = new Map();
  const xyz = floats(msg.path);
  msg.path_seqs.forEach((s, i) => state.corrected.set(s, [xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2]]));
}

// A Float32Array that grows by appending (amortised doubling).
class Growable {
  constructor() { this.data = new Float32Array(3 * 4096); this.length = 0; }
  clear() { this.length = 0; }
  push(values) {
    if (this.length + values.length > this.data.length) {
      const next = new Float32Array(Math.max(2 * this.data.length, this.length + values.length));
      next.set(this.data.subarray(0, this.length));
      this.data = next;
    }
    this.data.set(values, this.length);
    this.length += values.length;
  }
  view() { return this.data.subarray(0, this.length); }
}

// ------------------------------------------------------------------ 2D: log-odds grid ray-cast here
// The same update as lidarslam.slam2d.grid.build_occupancy_grid (free cells along each beam sampled every
// 0.7 cell, the end cell a hit, both clipped), on an unbounded lattice of TILE x TILE cell tiles.
const TILE = 128;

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
  bounds() {
    if (!this.tiles.size || !this.params) return null;
    const s = TILE * this.params.resolution_m;
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    for (const t of this.tiles.values()) {
      x0 = Math.min(x0, t.tx * s); y0 = Math.min(y0, t.ty * s); x1 = Math.max(x1, (t.tx + 1) * s); y1 = Math.max(y1, (t.ty + 1) * s);
    }
    return { x0, y0, x1, y1 };
  }
  // map_server colours: occupied black, free white, observed but uncertain grey; unobserved stays transparent.
  paint(t) {
    const d = t.img.data;
    for (let row = 0; row < TILE; row++) {
      for (let col = 0; col < TILE; col++) {
        const lo = t.lo[row * TILE + col];
        const o = 4 * ((TILE - 1 - row) * TILE + col); // image row 0 is the tile's top (largest y)
        if (lo === 0) { d[o + 3] = 0; continue; }
        const p = 1 / (1 + Math.exp(-lo));
        const v = p >= 0.65 ? 0 : p <= 0.196 ? 254 : 205;
        d[o] = d[o + 1] = d[o + 2] = v; d[o + 3] = 255;
      }
    }
    t.ctx.putImageData(t.img, 0, 0);
    t.dirty = false;
  }
}

function make2D() {
  const canvas = document.createElement("canvas");
  mapEl.appendChild(canvas);
  const ctx = canvas.getContext("2d");
  const grid = new LiveGrid();
  const points = new Growable(); // x, y, z
  function resize() { canvas.width = mapEl.clientWidth; canvas.height = mapEl.clientHeight; }
  window.addEventListener("resize", () => { resize(); draw(); });
  resize();
  function bounds(path) {
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    const add = (x, y) => { x0 = Math.min(x0, x); y0 = Math.min(y0, y); x1 = Math.max(x1, x); y1 = Math.max(y1, y); };
    const pts = points.view();
    for (let i = 0; i < pts.length; i += 3) add(pts[i], pts[i + 1]);
    for (let i = 0; i < path.length; i += 3) add(path[i], path[i + 1]);
    if (!isFinite(x0)) return null;
    const m = 0.5;
    return { x0: x0 - m, y0: y0 - m, x1: x1 + m, y1: y1 + m };
  }
  function draw() {
    ctx.fillStyle = "#111";
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    const path = pathXYZ();
    const b = bounds(path);
    if (!b) return;
    const s = Math.min(canvas.width / (b.x1 - b.x0), canvas.height / (b.y1 - b.y0));
    const ox = (canvas.width - (b.x1 - b.x0) * s) / 2, oy = (canvas.height - (b.y1 - b.y0) * s) / 2;
    const px = (x) => ox + (x - b.x0) * s;
    const py = (y) => oy + (b.y1 - y) * s;
    if (grid.params) {
      const size = TILE * grid.params.resolution_m;
      ctx.imageSmoothingEnabled = false;
      for (const t of grid.tiles.values()) {
        if (t.dirty) grid.paint(t);
        ctx.drawImage(t.canvas, px(t.tx * size), py((t.ty + 1) * size), size * s, size * s);
      }
    }
    const pts = points.view();
    ctx.fillStyle = "#39f";
    for (let i = 0; i < pts.length; i += 3) ctx.fillRect(px(pts[i]) - 1, py(pts[i + 1]) - 1, 2, 2);
    ctx.strokeStyle = "#f43";
    ctx.lineWidth = 2;
    ctx.beginPath();
    for (let i = 0; i < path.length; i += 3) (i ? ctx.lineTo(px(path[i]), py(path[i + 1])) : ctx.moveTo(px(path[i]), py(path[i + 1])));
    ctx.stroke();
    state.drawn = state.mapSeq >= 0;
  }
  function applyDelta(msg) {
    if (msg.full) { points.clear(); grid.clear(); }
    if (msg.grid) grid.params = msg.grid;
    points.push(floats(msg.points));
    for (const scan of msg.scans || []) grid.castScan(scan.origin, floats(scan.ends));
    state.mapPoints = points.length / 3;
    state.gridCells = grid.cells;
  }
  return { applyDelta, draw };
}

// ------------------------------------------------------------------ 3D three.js
async function make3D() {
  let THREE, OrbitControls;
  try {
    THREE = await import("three");
    ({ OrbitControls } = await import("three/addons/controls/OrbitControls.js"));
  } catch (err) {
    showError("three.js could not be loaded (" + err.message + "): run npm install at the repository root.");
    throw err;
  }
  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setSize(mapEl.clientWidth, mapEl.clientHeight);
  renderer.setClearColor(0x111111);
  mapEl.appendChild(renderer.domElement);
  const scene = new THREE.Scene();
  const camera = new THREE.PerspectiveCamera(60, mapEl.clientWidth / mapEl.clientHeight, 0.01, 1000);
  camera.position.set(0, -3, -3);
  camera.up.set(0, -1, 0); // OpenCV camera axes: y down
  const controls = new OrbitControls(camera, renderer.domElement);
  const cloud = new Growable();
  let uploaded = null; // the Float32Array the GPU buffer was made from (replaced when the cloud outgrows it)
  let changedFrom = Infinity; // the first float changed since the last upload (0 after a full refresh)
  const points = new THREE.Points(new THREE.BufferGeometry(), new THREE.PointsMaterial({ size: 0.02, color: 0x66ccff }));
  points.frustumCulled = false; // the cloud grows: no bounding sphere to keep up to date
  const path = new THREE.Line(new THREE.BufferGeometry(), new THREE.LineBasicMaterial({ color: 0xff4433 }));
  path.frustumCulled = false;
  scene.add(points, path, new THREE.AxesHelper(0.3));
  let fitted = false;
  function render() { renderer.render(scene, camera); }
  controls.addEventListener("change", render);
  window.addEventListener("resize", () => {
    camera.aspect = mapEl.clientWidth / mapEl.clientHeight;
    camera.updateProjectionMatrix();
    renderer.setSize(mapEl.clientWidth, mapEl.clientHeight);
    render();
  });
  function fit() {
    const geo = new THREE.BufferGeometry();
    geo.setAttribute("position", new THREE.BufferAttribute(cloud.view(), 3));
    geo.computeBoundingSphere();
    const { center, radius } = geo.boundingSphere;
    controls.target.copy(center);
    camera.position.set(center.x, center.y - radius * 1.2, center.z - radius * 1.2);
    controls.update();
    fitted = true;
  }
  function draw() {
    path.geometry.dispose();
    path.geometry = new THREE.BufferGeometry();
    path.geometry.setAttribute("position", new THREE.BufferAttribute(pathXYZ(), 3));
    if (cloud.data !== uploaded) { // a new (larger) array: a new GPU buffer; else only the appended range
      points.geometry.dispose();
      points.geometry = new THREE.BufferGeometry();
      points.geometry.setAttribute("position", new THREE.BufferAttribute(cloud.data, 3));
      uploaded = cloud.data;
    } else if (changedFrom < cloud.length) {
      const attr = points.geometry.attributes.position;
      attr.clearUpdateRanges();
      attr.addUpdateRange(changedFrom, cloud.length - changedFrom);
      attr.needsUpdate = true;
    }
    changedFrom = Infinity;
    points.geometry.setDrawRange(0, cloud.length / 3);
    if (!fitted && cloud.length > 0) fit();
    render();
    state.drawn = state.mapSeq >= 0 && cloud.length > 0;
  }
  function applyDelta(msg) {
    if (msg.full) cloud.clear();
    changedFrom = Math.min(changedFrom, cloud.length);
    cloud.push(floats(msg.points));
    state.mapPoints = cloud.length / 3;
  }
  return { applyDelta, draw };
}

// ------------------------------------------------------------------ event stream
// A finite catch-up request first (everything committed so far, then the response ends), then the live stream;
// the cursors (last pose seq, last map delta seq) let a reconnection continue where the last one stopped.
async function stream(view) {
  let after = -1, mapAfter = -1;
  function handle(event, msg) {
    if (event === "pose") {
      after = msg.seq;
      if (msg.pose) { state.poses.push(msg.pose); state.seqs.push(msg.seq); } else state.errors += 1;
    } else if (event === "mapdelta") {
      view.applyDelta(msg);
      if (msg.full) { correctPath(msg); state.fulls += 1; }
      mapAfter = state.mapSeq = msg.seq;
      state.deltas += 1;
    } else if (event === "map") {
      state.checkpointSeq = msg.checkpoint_seq;
    } else if (event === "deleted") {
      showError("this session was deleted");
      return false;
    }
    return true;
  }
  async function read(follow) {
    const res = await fetch(`/api/v1/sessions/${sid}/events?after=${after}&map_after=${mapAfter}&follow=${follow}`,
      { headers: auth });
    if (!res.ok) { showError((await res.json()).error); return false; }
    let buffer = "";
    function consume() { // every complete event in the buffer; false after a 'deleted' event
      let cut;
      while ((cut = buffer.indexOf("\n\n")) >= 0) {
        const block = buffer.slice(0, cut);
        buffer = buffer.slice(cut + 2);
        let event = "message", data = "";
        for (const line of block.split("\n")) {
          if (line.startsWith("event: ")) event = line.slice(7);
          else if (line.startsWith("data: ")) data += line.slice(6);
        }
        if (data && !handle(event, JSON.parse(data))) return false;
      }
      view.draw();
      updateStatus();
      return true;
    }
    if (!follow) { buffer = await res.text(); return consume(); } // finite: read whole (waited for by headless)
    const reader = res.body.getReader();
    const decoder = new TextDecoder();
    for (;;) {
      const { value, done } = await reader.read();
      if (done) return true;
      buffer += decoder.decode(value, { stream: true });
      if (!consume()) return false;
    }
  }
  for (let follow = false; ; follow = true) {
    try {
      if (!(await read(follow))) return;
    } catch (err) {
      console.warn("event stream interrupted", err);
    }
    view.draw();
    updateStatus();
    if (follow) await new Promise((r) => setTimeout(r, 1000)); // the live stream ended: reconnect shortly
  }
}

async function main() {
  if (!sid || !token) { showError("open this page as /view/SESSION_ID#token=TOKEN"); return; }
  let status;
  try { status = await getJSON(`/api/v1/sessions/${sid}`); } catch (err) { showError(err.message); return; }
  state.kind = status.kind;
  document.getElementById("title").textContent = `${status.kind} session ${status.name || sid.slice(0, 8)}`;
  const view = status.kind === "lidar2d" ? make2D() : await make3D();
  stream(view);
}
main();
