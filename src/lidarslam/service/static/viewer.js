// One session, live: the 2D occupancy grid with the robot's path (view2d.js), or the 3D point map with the camera
// trajectory in three.js (view3d.js). Everything comes from the server-sent event stream
// /api/v1/sessions/{id}/events (read with fetch so the bearer token travels in the Authorization header):
// `pose` per processed frame, `mapdelta` per commit group with what the map gained (appended here, no download),
// a `full` mapdelta after a loop closure moved the poses (replaces the map and corrects the path). The status line
// polls the session (frames received, mapped, behind, finished); the download buttons fetch each output.
"use strict";
import { state, correctPath } from "./common.js";

const sid = location.pathname.split("/").filter(Boolean).pop();
const fragment = new URLSearchParams(location.hash.replace(/^#/, ""));
const token = fragment.get("token") || "";
const auth = { Authorization: "Bearer " + token };
const statusEl = document.getElementById("status");
const mapEl = document.getElementById("map");
const legendEl = document.getElementById("legend");
const OUTPUTS = {
  lidar2d: ["trajectory.tum", "map.png", "map.pgm", "map.yaml", "map.ply"],
  depth: ["trajectory.tum", "map.ply", "mesh.ply"],
};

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

// ---------------------------------------------------------------- the status line
function ago(seconds) {
  if (seconds < 90) return `${Math.round(seconds)} s`;
  if (seconds < 5400) return `${Math.round(seconds / 60)} min`;
  return `${Math.round(seconds / 3600)} h`;
}

function updateStatus() {
  const st = state.status;
  const parts = [];
  if (st) {
    parts.push(`${st.frames_received} frames received`, `${st.frames_processed} mapped`);
    if (st.frames_pending > 0) {
      parts.push(st.waiting_for_seq !== null ? `waiting for frame ${st.waiting_for_seq}`
        : `lag ${st.frames_pending} frame${st.frames_pending === 1 ? "" : "s"}`);
    }
    if (st.errors) parts.push(`${st.errors} failed`);
  } else {
    parts.push(`${state.poses.length} poses`);
  }
  parts.push(`map ${state.mapPoints.toLocaleString("en")} points`);
  if (st && st.map) parts.push(localizationText(st));
  const idle = st ? Date.now() / 1000 - st.updated_at : 0;
  state.finished = Boolean(st && st.frames_received > 0 && st.frames_pending === 0 && idle > state.idleFinishedS);
  let phase = "live";
  if (st && st.frames_received === 0) phase = "waiting for the first frame";
  else if (state.finished) phase = `finished (no frame for ${ago(idle)})`;
  else if (st && st.frames_pending > 0) phase = "mapping";
  statusEl.textContent = parts.join(" · ");
  const phaseEl = document.getElementById("phase");
  phaseEl.textContent = phase;
  phaseEl.className = state.finished ? "finished" : st && st.frames_pending > 0 ? "busy" : "live";
}

// A session in another's map: whose map, and the newest frame's localization (status and score, or why not).
function localizationText(st) {
  const where = `${st.map.mode === "localize" ? "localized in" : "extending"} the map of session ${st.map.session.slice(0, 8)}`;
  const loc = state.localization || (st.localization && st.localization.status ? st.localization : null);
  if (!loc) return where;
  if (loc.status === "not localized") return `${where}: not localized${loc.reason ? " (" + loc.reason + ")" : ""}`;
  if (st.map.mode === "extend") return `${where}: localized in it, mapping on`;
  return `${where}: ${loc.status}, score ${Number(loc.score).toFixed(2)}`;
}

async function pollStatus() {
  for (;;) {
    try { state.status = await getJSON(`/api/v1/sessions/${sid}`); updateStatus(); } catch (err) { /* next round */ }
    await new Promise((r) => setTimeout(r, 2000));
  }
}

// ---------------------------------------------------------------- toolbar: fit, follow, zoom, downloads
function setupTools(view, kind) {
  const followBtn = document.getElementById("follow");
  const setFollow = (on) => { followBtn.setAttribute("aria-pressed", String(on)); view.setFollow(on); };
  document.getElementById("fit").addEventListener("click", () => {
    followBtn.setAttribute("aria-pressed", "false");
    view.fit();
  });
  followBtn.addEventListener("click", () => setFollow(followBtn.getAttribute("aria-pressed") !== "true"));
  document.getElementById("zoomin").addEventListener("click", () => view.zoom(1.5));
  document.getElementById("zoomout").addEventListener("click", () => view.zoom(1 / 1.5));
  window.addEventListener("keydown", (e) => {
    if (e.target instanceof HTMLInputElement) return;
    if (e.key === "f") document.getElementById("fit").click();
    else if (e.key === "c") followBtn.click();
    else if (e.key === "+" || e.key === "=") view.zoom(1.5);
    else if (e.key === "-") view.zoom(1 / 1.5);
  });
  const box = document.getElementById("downloads");
  const localizing = state.map && state.map.mode === "localize"; // a session localizing in a map fuses no mesh
  for (const name of (OUTPUTS[kind] || []).filter((n) => !(localizing && n === "mesh.ply"))) {
    const btn = document.createElement("button");
    btn.textContent = name;
    btn.title = `Download ${name} (rendered from the newest checkpoint)`;
    btn.dataset.output = name;
    btn.addEventListener("click", () => download(name, btn));
    box.appendChild(btn);
  }
}

async function download(name, btn) {
  btn.disabled = true;
  try {
    const res = await fetch(`/api/v1/sessions/${sid}/${name}`, { headers: auth });
    if (!res.ok) throw new Error(((await res.json()).error) || res.statusText);
    const blob = await res.blob();
    const a = document.createElement("a");
    a.href = URL.createObjectURL(blob);
    a.download = name;
    document.body.appendChild(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(a.href), 10000);
    state.downloads[name] = { bytes: blob.size };
  } catch (err) {
    state.downloads[name] = { error: err.message };
    showError(`${name}: ${err.message}`);
  } finally {
    btn.disabled = false;
  }
}

// ---------------------------------------------------------------- event stream
// The map is drawn at most every DRAW_EVERY_MS while events pour in (a capture fed at 100+ frames/s sends many
// small reads; drawing a large point map for each one costs the page more than the map gains).
const DRAW_EVERY_MS = 250;
let drawTimer = null, lastDraw = -Infinity;
function scheduleDraw(view) {
  if (drawTimer !== null) return;
  const wait = Math.max(0, lastDraw + DRAW_EVERY_MS - performance.now());
  drawTimer = setTimeout(() => { drawTimer = null; lastDraw = performance.now(); view.draw(); }, wait);
}

// A finite catch-up request first (everything committed so far, then the response ends), then the live stream;
// the cursors (last pose seq, last map delta seq) let a reconnection continue where the last one stopped.
async function stream(view) {
  let after = -1, mapAfter = -1;
  function handle(event, msg) {
    if (event === "pose") {
      after = msg.seq;
      if (msg.pose) { state.poses.push(msg.pose); state.seqs.push(msg.seq); } else if (!msg.localization) state.errors += 1;
      if (msg.localization) { // a session in a map: a frame not localized has no pose and is no error
        state.localization = msg.localization;
        state.localized[msg.localization.status] = (state.localized[msg.localization.status] || 0) + 1;
      }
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
      scheduleDraw(view);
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
  state.status = status;
  state.map = status.map || null;
  const what = status.kind === "lidar2d" ? "2D" : "3D";
  document.getElementById("title").textContent = `${what} · ${status.name || sid.slice(0, 8)}`
    + (status.map ? ` · in the map of ${status.map.session.slice(0, 8)}` : "");
  document.title = `${status.name || sid.slice(0, 8)} · lidarslam`;
  let view;
  if (status.kind === "lidar2d") {
    const { make2D } = await import("./view2d.js");
    view = make2D(mapEl, legendEl);
  } else {
    const { make3D } = await import("./view3d.js");
    view = await make3D(mapEl, legendEl, showError);
  }
  state.api = view; // fit(), setFollow(on), zoom(factor), draw(): for scripts and the browser tests
  setupTools(view, status.kind);
  updateStatus();
  pollStatus();
  if (fragment.get("upload")) import("./upload_progress.js").then((m) => m.watchUpload(fragment.get("upload"), auth));
  stream(view);
}
main();
