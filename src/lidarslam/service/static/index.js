// The session list: GET /api/v1/sessions with the admin token (from the form or the URL fragment #admin=...).
"use strict";
function fragment() {
  const out = {};
  for (const part of location.hash.replace(/^#/, "").split("&")) {
    const [k, v] = part.split("=");
    if (k) out[decodeURIComponent(k)] = decodeURIComponent(v || "");
  }
  return out;
}
async function list(admin) {
  const err = document.getElementById("error");
  err.textContent = "";
  const res = await fetch("/api/v1/sessions", { headers: { Authorization: "Bearer " + admin } });
  const body = await res.json();
  if (!res.ok) { err.className = "error"; err.textContent = body.error || res.statusText; return; }
  const tbody = document.querySelector("#sessions tbody");
  tbody.innerHTML = "";
  for (const s of body.sessions) {
    const tr = document.createElement("tr");
    const link = document.createElement("a");
    link.href = "/view/" + s.id + "#token=" + encodeURIComponent(admin);
    link.textContent = s.id;
    const cells = [link, s.kind, s.name, s.frames_received, s.next_seq, s.errors];
    for (const c of cells) {
      const td = document.createElement("td");
      if (c instanceof Node) td.appendChild(c); else td.textContent = String(c);
      tr.appendChild(td);
    }
    tbody.appendChild(tr);
  }
  document.getElementById("status").textContent = body.sessions.length + " sessions";
}
document.getElementById("adminform").addEventListener("submit", (e) => {
  e.preventDefault();
  list(document.getElementById("admin").value);
});
document.getElementById("openform").addEventListener("submit", (e) => {
  e.preventDefault();
  const sid = document.getElementById("sid").value.trim();
  location.href = "/view/" + sid + "#token=" + encodeURIComponent(document.getElementById("tok").value.trim());
});
const frag = fragment();
if (frag.admin) list(frag.admin);
