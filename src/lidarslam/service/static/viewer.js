// One session, live: the 2D occupancy grid with the robot's path on a canvas, or the 3D point map with the
// camera trajectory in three.js (orbit and zoom). Updates come from the server-sent event stream
// /api/v1/sessions/{id}/events, read with fetch so the bearer token travels in the Authorization header.
"use strict";

const sid = location.pathname.split("/").filter(Boolean).pop();
const token = new URLSearchParams(location.hash.replace(/^#/, "")).get("token") || "";
const auth = { Authorization: "Bearer " + token };
const statusEl = document.getElementById("status");
const mapEl = document.getElementById("map");
const state = { kind: null, poses: [], mapPoints: 0, mapSeq: -1, drawn: false, errors: 0 };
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
  statusEl.textContent = `${state.poses.length} poses · map ${state.mapPoints} points (checkpoint ${state.mapSeq})` +
    (state.errors ? ` · ${state.errors} frame errors` : "");
}

// ------------------------------------------------------------------ 2D canvas
// The point map (map.ply, cheap to render) is fetched on every map update; the occupancy grid (map.png, a
// full re-render on the server) at most every GRID_EVERY_MS, drawn underneath.
const GRID_EVERY_MS = 4000;

async function fetchPly(path) {
  const res = await fetch(path, { headers: auth });
  if (!res.ok) return null;
  const buf = await res.arrayBuffer();
  const head = new TextDecoder().decode(new Uint8Array(buf, 0, Math.min(buf.byteLength, 512)));
  const end = head.indexOf("end_header\n") + "end_header\n".length;
  const count = parseInt(head.match(/element vertex (\d+)/)[1], 10);
  return new Float32Array(buf.slice(end, end + count * 12));
}

function make2D() {
  const canvas = document.createElement("canvas");
  mapEl.appendChild(canvas);
  const ctx = canvas.getContext("2d");
  let grid = null; // {img, res, ox, oy, w, h}
  let points = null; // Float32Array x, y, z
  let gridAt = -Infinity;
  function resize() {
    canvas.width = mapEl.clientWidth;
    canvas.height = mapEl.clientHeight;
  }
  window.addEventListener("resize", () => { resize(); draw(); });
  resize();
  function bounds() {
    if (grid) return { x0: grid.ox, y0: grid.oy, x1: grid.ox + grid.w * grid.res, y1: grid.oy + grid.h * grid.res };
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    const add = (x, y) => { x0 = Math.min(x0, x); y0 = Math.min(y0, y); x1 = Math.max(x1, x); y1 = Math.max(y1, y); };
    if (points) for (let i = 0; i < points.length; i += 3) add(points[i], points[i + 1]);
    for (const p of state.poses) add(p[3], p[7]);
    if (!isFinite(x0)) return null;
    const m = 0.5;
    return { x0: x0 - m, y0: y0 - m, x1: x1 + m, y1: y1 + m };
  }
  function draw() {
    ctx.fillStyle = "#111";
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    const b = bounds();
    if (!b) return;
    const s = Math.min(canvas.width / (b.x1 - b.x0), canvas.height / (b.y1 - b.y0));
    const ox = (canvas.width - (b.x1 - b.x0) * s) / 2, oy = (canvas.height - (b.y1 - b.y0) * s) / 2;
    const px = (x) => ox + (x - b.x0) * s;
    const py = (y) => oy + (b.y1 - y) * s;
    if (grid) {
      ctx.imageSmoothingEnabled = false;
      ctx.drawImage(grid.img, px(b.x0), py(b.y1), (b.x1 - b.x0) * s, (b.y1 - b.y0) * s);
    }
    if (points) {
      ctx.fillStyle = "#39f";
      for (let i = 0; i < points.length; i += 3) ctx.fillRect(px(points[i]) - 1, py(points[i + 1]) - 1, 2, 2);
    }
    ctx.strokeStyle = "#f43";
    ctx.lineWidth = 2;
    ctx.beginPath();
    state.poses.forEach((p, i) => (i ? ctx.lineTo(px(p[3]), py(p[7])) : ctx.moveTo(px(p[3]), py(p[7]))));
    ctx.stroke();
  }
  async function loadGrid() {
    gridAt = performance.now();
    const yaml = await (await fetch(`/api/v1/sessions/${sid}/map.yaml`, { headers: auth })).text();
    const field = (k) => yaml.match(new RegExp("^" + k + ":\\s*(.+)$", "m"))[1];
    const origin = JSON.parse(field("origin"));
    const res = await fetch(`/api/v1/sessions/${sid}/map.png`, { headers: auth });
    if (!res.ok) return;
    const img = await createImageBitmap(await res.blob());
    grid = { img, res: parseFloat(field("resolution")), ox: origin[0], oy: origin[1], w: img.width, h: img.height };
  }
  async function loadMap() {
    const pts = await fetchPly(`/api/v1/sessions/${sid}/map.ply`);
    if (pts) { points = pts; state.mapPoints = pts.length / 3; state.drawn = true; }
    draw();
    if (performance.now() - gridAt > GRID_EVERY_MS) { await loadGrid(); draw(); }
  }
  return { loadMap, draw };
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
  const points = new THREE.Points(new THREE.BufferGeometry(), new THREE.PointsMaterial({ size: 0.02, color: 0x66ccff }));
  const path = new THREE.Line(new THREE.BufferGeometry(), new THREE.LineBasicMaterial({ color: 0xff4433 }));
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
  function draw() {
    const xyz = new Float32Array(state.poses.length * 3);
    state.poses.forEach((p, i) => { xyz[3 * i] = p[3]; xyz[3 * i + 1] = p[7]; xyz[3 * i + 2] = p[11]; });
    path.geometry.dispose();
    path.geometry = new THREE.BufferGeometry();
    path.geometry.setAttribute("position", new THREE.BufferAttribute(xyz, 3));
    render();
  }
  async function loadMap() {
    const xyz = await fetchPly(`/api/v1/sessions/${sid}/map.ply`);
    if (!xyz) return;
    const count = xyz.length / 3;
    points.geometry.dispose();
    points.geometry = new THREE.BufferGeometry();
    points.geometry.setAttribute("position", new THREE.BufferAttribute(xyz, 3));
    state.mapPoints = count;
    if (!fitted && count > 0) {
      points.geometry.computeBoundingSphere();
      const { center, radius } = points.geometry.boundingSphere;
      controls.target.copy(center);
      camera.position.set(center.x, center.y - radius * 1.2, center.z - radius * 1.2);
      controls.update();
      fitted = true;
    }
    state.drawn = true;
    render();
  }
  return { loadMap, draw };
}

// ------------------------------------------------------------------ event stream
async function stream(view) {
  let after = -1;
  let mapBusy = false;
  let mapWanted = false;
  async function refreshMap() {
    if (mapBusy) { mapWanted = true; return; }
    mapBusy = true;
    try { await view.loadMap(); } catch (err) { showError("map: " + err.message); }
    mapBusy = false;
    updateStatus();
    if (mapWanted) { mapWanted = false; setTimeout(refreshMap, 300); }
  }
  refreshMap();
  for (;;) {
    try {
      const res = await fetch(`/api/v1/sessions/${sid}/events?after=${after}`, { headers: auth });
      if (!res.ok) { showError((await res.json()).error); return; }
      const reader = res.body.getReader();
      const decoder = new TextDecoder();
      let buffer = "";
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buffer += decoder.decode(value, { stream: true });
        let cut;
        while ((cut = buffer.indexOf("\n\n")) >= 0) {
          const block = buffer.slice(0, cut);
          buffer = buffer.slice(cut + 2);
          let event = "message", data = "";
          for (const line of block.split("\n")) {
            if (line.startsWith("event: ")) event = line.slice(7);
            else if (line.startsWith("data: ")) data += line.slice(6);
          }
          if (!data) continue;
          const msg = JSON.parse(data);
          if (event === "pose") {
            after = msg.seq;
            if (msg.pose) state.poses.push(msg.pose); else state.errors += 1;
          } else if (event === "map") {
            state.mapSeq = msg.checkpoint_seq;
            refreshMap();
          } else if (event === "deleted") {
            showError("this session was deleted");
            return;
          }
        }
        view.draw();
        updateStatus();
      }
    } catch (err) {
      console.warn("event stream interrupted", err);
    }
    await new Promise((r) => setTimeout(r, 1000));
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
