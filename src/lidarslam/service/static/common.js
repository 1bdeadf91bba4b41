// What the 2D and 3D views share: the viewer's state (window.lidarslamViewer, which the browser tests read), the
// decoding of the event stream's base64 floats, the path with loop-closure corrections, a growable float array.
"use strict";

// poses: every frame's 16-number pose (row-major T_world_sensor), in stream order (seqs beside); corrected:
// seq -> [x, y, z] of the newest full refresh (the loop-closed path); mapSeq: the newest frame the shown map holds.
export const state = {
  kind: null, poses: [], seqs: [], corrected: new Map(), mapPoints: 0, mapSeq: -1, checkpointSeq: -1,
  deltas: 0, fulls: 0, gridCells: 0, drawn: false, errors: 0,
  status: null, // the latest GET /api/v1/sessions/{id}: frames received / processed / pending, updated_at
  finished: false, // every frame received is mapped and none came for idleFinishedS seconds
  idleFinishedS: 30,
  view: null, // the 2D view's {cx, cy, scale, follow, auto} or the 3D view's {follow, auto}
  scaleBar: null, // {metres, px} as drawn
  downloads: {}, // name -> {bytes} or {error} of each download button pressed
  heightRange: null, // 3D: [lo, hi] metres of the colour ramp
  map: null, // a session created in another's map: {session, seq, mode} (the map drawn is that session's)
  localization: null, // its newest frame's {status, score, reason?}; localized: frames per status so far
  localized: {},
};
window.lidarslamViewer = state;

export function floats(b64) {
  const bin = atob(b64 || "");
  const bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  return new Float32Array(bytes.buffer);
}

// The path: each frame's own pose, or its corrected position from the newest full refresh.
export function pathXYZ() {
  const out = new Float32Array(state.poses.length * 3);
  state.poses.forEach((p, i) => {
    const c = state.corrected.get(state.seqs[i]);
    out[3 * i] = c ? c[0] : p[3]; out[3 * i + 1] = c ? c[1] : p[7]; out[3 * i + 2] = c ? c[2] : p[11];
  });
  return out;
}

// The newest pose: its (corrected) position and its 16 numbers (for the heading and the camera's axes).
export function currentPose() {
  const n = state.poses.length;
  if (!n) return null;
  const p = state.poses[n - 1];
  const c = state.corrected.get(state.seqs[n - 1]);
  return { x: c ? c[0] : p[3], y: c ? c[1] : p[7], z: c ? c[2] : p[11], m: p };
}

export function correctPath(msg) {
  state.corrected = new Map();
  const xyz = floats(msg.path);
  msg.path_seqs.forEach((s, i) => state.corrected.set(s, [xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2]]));
}

// A Float32Array that grows by appending (amortised doubling).
export class Growable {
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

// A round length for a scale bar: 1, 2 or 5 times a power of ten metres, drawn between minPx and about 2.5 x minPx.
export function niceLength(pxPerMetre, minPx) {
  const raw = minPx / pxPerMetre;
  const base = Math.pow(10, Math.floor(Math.log10(raw)));
  for (const k of [1, 2, 5, 10]) if (k * base >= raw) return k * base;
  return 10 * base;
}

export function formatMetres(m) {
  if (m >= 1000) return `${m / 1000} km`;
  if (m >= 1) return `${m} m`;
  return `${Math.round(m * 100)} cm`;
}

export function legendRow(swatch, label) {
  const row = document.createElement("div");
  row.className = "row";
  const sw = document.createElement("span");
  sw.className = "swatch";
  Object.assign(sw.style, swatch);
  const text = document.createElement("span");
  text.textContent = label;
  row.append(sw, text);
  return row;
}
