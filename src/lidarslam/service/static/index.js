// The session list: GET /api/v1/sessions with the admin token (from the form or the URL fragment #admin=...), newest
// first, each row with when it started, its counts and its status from GET /api/v1/sessions/{id} (mapping while
// frames wait, finished once every frame is mapped and none came for finishedAfterS); refreshed every few seconds.
"use strict";
const STATUS_ROWS = 50; // the newest sessions get a status request each refresh
const listing = { sessions: [], statuses: {}, finishedAfterS: 30, loaded: false, refresh: null };
window.lidarslamSessions = listing;

function fragment() {
  const out = {};
  for (const part of location.hash.replace(/^#/, "").split("&")) {
    const [k, v] = part.split("=");
    if (k) out[decodeURIComponent(k)] = decodeURIComponent(v || "");
  }
  return out;
}

function started(seconds) {
  const d = new Date(seconds * 1000);
  const today = new Date().toDateString() === d.toDateString();
  const time = d.toLocaleTimeString([], { hour: "2-digit", minute: "2-digit", second: "2-digit" });
  return today ? time : `${d.toLocaleDateString([], { year: "numeric", month: "short", day: "numeric" })} ${time}`;
}

// [label, css class] of a session from its status (null: not fetched)
function phase(s, st) {
  if (!st) return s.next_seq < s.frames_received ? ["mapping", "mapping"] : ["…", ""];
  if (st.frames_received === 0) return ["no frames yet", "empty"];
  if (st.frames_pending > 0) {
    return st.waiting_for_seq !== null ? [`waiting for frame ${st.waiting_for_seq}`, "mapping"]
      : [`mapping, lag ${st.frames_pending}`, "mapping"];
  }
  if (Date.now() / 1000 - st.updated_at > listing.finishedAfterS) return ["finished", "finished"];
  return ["live", "live"];
}

function render(admin) {
  const tbody = document.querySelector("#sessions tbody");
  tbody.innerHTML = "";
  for (const s of listing.sessions) {
    const st = listing.statuses[s.id];
    const tr = document.createElement("tr");
    tr.dataset.id = s.id;
    const link = document.createElement("a");
    link.href = "/view/" + s.id + "#token=" + encodeURIComponent(admin);
    link.textContent = s.name || s.id.slice(0, 12);
    link.title = s.id;
    const [label, cls] = phase(s, st);
    const badge = document.createElement("span");
    badge.className = "state " + cls;
    badge.textContent = label;
    const processed = st ? st.frames_processed : s.next_seq;
    const cells = [[started(s.created_at)], [link], [badge], [s.kind === "lidar2d" ? "2D" : "3D"],
      [s.frames_received, "num"], [processed, "num"], [s.errors, "num"]];
    for (const [c, cl] of cells) {
      const td = document.createElement("td");
      if (cl) td.className = cl;
      if (c instanceof Node) td.appendChild(c); else td.textContent = String(c);
      tr.appendChild(td);
    }
    tbody.appendChild(tr);
  }
  document.getElementById("status").textContent = listing.sessions.length + " sessions";
}

async function list(admin) {
  const err = document.getElementById("error");
  const headers = { Authorization: "Bearer " + admin };
  const res = await fetch("/api/v1/sessions", { headers });
  const body = await res.json();
  if (!res.ok) { err.className = "error"; err.textContent = body.error || res.statusText; return false; }
  err.className = ""; err.textContent = "";
  listing.sessions = body.sessions.slice().sort((a, b) => b.created_at - a.created_at); // newest first
  render(admin);
  await Promise.all(listing.sessions.slice(0, STATUS_ROWS).map(async (s) => {
    const r = await fetch(`/api/v1/sessions/${s.id}`, { headers });
    if (r.ok) listing.statuses[s.id] = await r.json();
  }));
  render(admin);
  listing.loaded = true;
  return true;
}

let timer = null;
function watch(admin) {
  clearTimeout(timer);
  listing.refresh = () => watch(admin);
  list(admin).then((ok) => { if (ok) timer = setTimeout(() => watch(admin), 5000); });
}
document.getElementById("adminform").addEventListener("submit", (e) => {
  e.preventDefault();
  watch(document.getElementById("admin").value);
});
document.getElementById("openform").addEventListener("submit", (e) => {
  e.preventDefault();
  const sid = document.getElementById("sid").value.trim();
  location.href = "/view/" + sid + "#token=" + encodeURIComponent(document.getElementById("tok").value.trim());
});
const frag = fragment();
if (frag.admin) watch(frag.admin);
