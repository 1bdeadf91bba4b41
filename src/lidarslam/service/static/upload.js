// The start page's drop zone: a capture (a zip, a folder, or one 2D log) dropped or picked is sent to
// /api/v1/uploads in chunks, each PUT at the offset the server has received so far; a reload or a dropped network
// continues there (the upload's id and token are kept in localStorage under the file's name, size and sha256, so
// dropping the same file again resumes it; the server refuses a chunk at any other offset, so none lands twice).
// Once every byte is in, the server unpacks it and feeds its frames to a session: the page goes to that session's
// live view (with #upload=ID, where the feeding progress is shown). A folder is zipped here first (fflate, which
// ships with three.js), uncompressed and with each file's own time, so the same folder makes the same zip again.
// The fragment's chunk=BYTES asks for smaller chunks (the browser tests use it to get many).
"use strict";

const up = { phase: "idle", name: "", size: 0, sent: 0, resumedFrom: null, retries: 0, puts: 0, id: null,
  session: null, error: null, startedAt: null, sentAt: null };
window.lidarslamUpload = up; // read by the browser tests
const bar = document.getElementById("upbar");
const statusEl = document.getElementById("upstatus");
const KEY = "lidarslam.upload:";

function say(text, error = false) {
  statusEl.textContent = text;
  statusEl.className = error ? "error" : "";
}

function fragmentChunk() {
  const v = new URLSearchParams(location.hash.replace(/^#/, "")).get("chunk");
  return v ? Math.max(1024, parseInt(v, 10)) : Infinity;
}

const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

const HASH_MAX_BYTES = 512 * 1048576; // crypto.subtle hashes a whole buffer: beyond this, no hash (no check)

async function sha256hex(blob) {
  if (!(window.crypto && crypto.subtle)) return null; // not a secure context: the server skips the check
  if (blob.size > HASH_MAX_BYTES) return null;
  const digest = await crypto.subtle.digest("SHA-256", await blob.arrayBuffer());
  return Array.from(new Uint8Array(digest), (b) => b.toString(16).padStart(2, "0")).join("");
}

function mb(bytes) { return (bytes / 1048576).toFixed(1) + " MB"; }

function show() {
  bar.hidden = false;
  bar.max = up.size || 1;
  bar.value = up.sent;
  const pct = up.size ? Math.floor((100 * up.sent) / up.size) : 0;
  const again = up.resumedFrom ? ` (continued from ${mb(up.resumedFrom)})` : "";
  say(`uploading ${up.name}: ${mb(up.sent)} of ${mb(up.size)}, ${pct} %${again}`);
}

// fetch that answers a network failure with null instead of throwing
async function tryFetch(url, init) {
  try { return await fetch(url, init); } catch (err) { return null; }
}

async function uploadInfo(id, token) {
  for (let wait = 250; ; wait = Math.min(2 * wait, 4000)) {
    const res = await tryFetch(`/api/v1/uploads/${id}`, { headers: { Authorization: "Bearer " + token } });
    if (res && (res.ok || (res.status >= 400 && res.status < 500 && res.status !== 429))) return res;
    up.retries += 1;
    await sleep(wait);
  }
}

async function send(blob, info, token) {
  const auth = { Authorization: "Bearer " + token };
  const chunk = Math.min(info.chunk_bytes, fragmentChunk());
  let offset = info.received;
  let wait = 250;
  while (offset < up.size) {
    const res = await tryFetch(`/api/v1/uploads/${info.id}?offset=${offset}`, {
      method: "PUT", headers: { ...auth, "Content-Type": "application/octet-stream" },
      body: blob.slice(offset, offset + chunk),
    });
    if (res && res.ok) {
      up.puts += 1;
      info = await res.json();
      offset = up.sent = info.received;
      wait = 250;
      show();
      continue;
    }
    if (res && res.status >= 400 && res.status < 500 && res.status !== 409 && res.status !== 429) {
      throw new Error((await res.json()).error || res.statusText); // refused: the archive, the token, a limit
    }
    // The network dropped, the server restarted (5xx), a rate limit or a 409 (the last answer was lost): ask
    // where the server is and go on from there.
    up.retries += 1;
    if (!res || res.status !== 409) await sleep(wait);
    wait = Math.min(2 * wait, 4000);
    const now = await uploadInfo(info.id, token);
    if (!now.ok) throw new Error((await now.json()).error || now.statusText);
    info = await now.json();
    if (info.state !== "receiving") break;
    offset = up.sent = info.received;
    show();
  }
  return info;
}

export async function uploadCapture(blob, name) {
  Object.assign(up, { phase: "hashing", name, size: blob.size, sent: 0, resumedFrom: null, retries: 0, puts: 0,
    error: null, startedAt: performance.now(), sentAt: null });
  say(`reading ${name} (${mb(blob.size)})…`);
  try {
    const sha = await sha256hex(blob);
    const key = `${KEY}${name}:${blob.size}:${sha || blob.lastModified || ""}`;
    let info = null, token = null;
    const saved = JSON.parse(localStorage.getItem(key) || "null");
    if (saved) {
      const res = await uploadInfo(saved.id, saved.token);
      if (res.ok) {
        info = await res.json();
        token = saved.token;
        if (info.state === "failed") info = null; // refused before: try again from the start
        else up.resumedFrom = info.received;
      }
    }
    if (!info) {
      const res = await fetch("/api/v1/uploads", { method: "POST", headers: { "Content-Type": "application/json" },
        body: JSON.stringify({ name, size: blob.size, ...(sha ? { sha256: sha } : {}) }) });
      const body = await res.json();
      if (!res.ok) throw new Error(body.error || res.statusText);
      info = body;
      token = body.token;
      localStorage.setItem(key, JSON.stringify({ id: info.id, token, name, size: blob.size, at: Date.now() }));
    }
    up.id = info.id;
    up.phase = "uploading";
    up.sent = info.received;
    show();
    if (info.state === "receiving") {
      say(`uploading ${name}…`);
      info = await send(blob, info, token);
    }
    while (info.state === "receiving" && info.received === info.size) {
      // Every byte is in but the server stopped before it opened the session: it does so on a later GET.
      await sleep(2000);
      info = await (await uploadInfo(info.id, token)).json();
    }
    if (info.state === "failed") throw new Error(info.error);
    up.sentAt = performance.now();
    up.phase = "processing";
    up.session = info.session;
    bar.value = bar.max;
    say(`${name}: ${info.frames_total} frames (${info.format}); opening the live map…`);
    // What the upload took, for the view page's header (and the browser tests): it survives the navigation.
    sessionStorage.setItem("lidarslam.lastUpload", JSON.stringify(up));
    location.href = `/view/${info.session}#token=${encodeURIComponent(token)}&upload=${info.id}`;
  } catch (err) {
    up.phase = "failed";
    up.error = err.message;
    say(`${name}: ${err.message}`, true);
  }
}

// ---------------------------------------------------------------- folders: zipped here, then uploaded as one file
async function zipFiles(entries, name) {
  const { zipSync } = await import("/vendor/three/jsm/libs/fflate.module.js");
  say(`zipping ${entries.length} files of ${name}…`);
  const tree = {};
  entries.sort((a, b) => (a.path < b.path ? -1 : a.path > b.path ? 1 : 0));
  for (const { path, file } of entries) {
    tree[path] = [new Uint8Array(await file.arrayBuffer()), { level: 0, mtime: file.lastModified }];
  }
  const blob = new Blob([zipSync(tree)], { type: "application/zip" });
  blob.lastModified = Math.max(...entries.map((e) => e.file.lastModified));
  return blob;
}

function readAll(reader) {
  return new Promise((resolve, reject) => {
    const out = [];
    const next = () => reader.readEntries((batch) => {
      if (!batch.length) resolve(out); else { out.push(...batch); next(); }
    }, reject);
    next();
  });
}

async function walk(entry, prefix, out) {
  if (entry.isFile) {
    out.push({ path: prefix + entry.name, file: await new Promise((ok, ko) => entry.file(ok, ko)) });
  } else if (entry.isDirectory) {
    for (const child of await readAll(entry.createReader())) await walk(child, `${prefix}${entry.name}/`, out);
  }
}

async function takeFolderFiles(files) {
  const entries = Array.from(files, (f) => ({ path: f.webkitRelativePath || f.name, file: f }));
  const top = entries[0].path.split("/")[0];
  await uploadCapture(await zipFiles(entries, top), top + ".zip");
}

const drop = document.getElementById("drop");
document.getElementById("capture").addEventListener("change", (e) => {
  if (e.target.files.length) uploadCapture(e.target.files[0], e.target.files[0].name);
});
document.getElementById("capturedir").addEventListener("change", (e) => {
  if (e.target.files.length) takeFolderFiles(e.target.files);
});
drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
drop.addEventListener("dragleave", () => drop.classList.remove("over"));
drop.addEventListener("drop", async (e) => {
  e.preventDefault();
  drop.classList.remove("over");
  const item = e.dataTransfer.items && e.dataTransfer.items[0];
  const entry = item && item.webkitGetAsEntry ? item.webkitGetAsEntry() : null;
  if (entry && entry.isDirectory) {
    const out = [];
    await walk(entry, "", out);
    await uploadCapture(await zipFiles(out, entry.name), entry.name + ".zip");
  } else if (e.dataTransfer.files.length) {
    uploadCapture(e.dataTransfer.files[0], e.dataTransfer.files[0].name);
  }
});

// Uploads this browser left unfinished (a reload, a closed tab): named, so the user drops the same file again.
const unfinished = Object.keys(localStorage).filter((k) => k.startsWith(KEY)).map((k) => JSON.parse(localStorage[k]));
Promise.all(unfinished.map(async (u) => {
  const res = await tryFetch(`/api/v1/uploads/${u.id}`, { headers: { Authorization: "Bearer " + u.token } });
  return res && res.ok ? { ...u, info: await res.json() } : null;
})).then((rows) => {
  const open = rows.filter((r) => r && r.info.state === "receiving");
  if (open.length && up.phase === "idle") {
    say("unfinished: " + open.map((r) => `${r.name} (${Math.floor((100 * r.info.received) / r.size)} %)`).join(", ")
      + " — drop or choose the same file to continue");
  }
});
