// The live view of a session that an uploaded capture feeds (#upload=ID in the fragment): two progress bars in the
// header, frames the server has fed to the mapper and frames mapped, out of the capture's frames; polled from
// GET /api/v1/uploads/{id} (which also lets a restarted server take the feeding over) and the session's status.
"use strict";
import { state } from "./common.js";

export async function watchUpload(id, auth) {
  const box = document.getElementById("upload");
  box.innerHTML = "";
  const row = (label) => {
    const wrap = document.createElement("label");
    const bar = document.createElement("progress");
    const text = document.createElement("span");
    wrap.append(label, " ", bar, " ", text);
    box.appendChild(wrap);
    return { bar, text };
  };
  const fed = row("unpacked");
  const mapped = row("mapped");
  for (;;) {
    let info = null;
    try {
      const res = await fetch(`/api/v1/uploads/${id}`, { headers: auth });
      info = await res.json();
      if (!res.ok) { box.textContent = `upload: ${info.error}`; return; }
    } catch (err) { /* the network: next round */ }
    if (info) {
      state.upload = info;
      const total = info.frames_total || 1;
      const done = state.status ? state.status.frames_processed : 0;
      fed.bar.max = mapped.bar.max = total;
      fed.bar.value = info.frames_fed;
      mapped.bar.value = Math.min(done, total);
      fed.text.textContent = `${info.frames_fed} / ${info.frames_total} frames (${info.format})`;
      mapped.text.textContent = `${done} / ${info.frames_total}`;
      if (info.state === "failed") { box.append(` — stopped: ${info.error}`); return; }
      if (info.state === "done" && done >= info.frames_total) return;
    }
    await new Promise((r) => setTimeout(r, 500));
  }
}
