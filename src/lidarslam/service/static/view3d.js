// The 3D view (three.js): the point map coloured by height, the camera path from a green start, the camera's
// frustum at its current pose, a 1 m grid on the floor; orbit (drag), zoom (wheel or pinch), Fit and Follow.
// The mapper's world is its first camera's frame (OpenCV axes: x right, y down, z forward), so height is -y.
"use strict";
import { state, floats, pathXYZ, currentPose, Growable, legendRow } from "./common.js";

const BACKGROUND = 0x1b1e23;

// A perceptual blue-green-yellow ramp (viridis at five stops), t in [0, 1] -> [r, g, b] in [0, 1].
const RAMP = [[0.267, 0.005, 0.329], [0.229, 0.322, 0.546], [0.128, 0.567, 0.551], [0.369, 0.789, 0.383],
  [0.993, 0.906, 0.144]];
const RAMP_LINEAR = RAMP.map((c) => c.map((v) => Math.pow(v, 2.2))); // three.js takes vertex colours as linear
function ramp(t, out, o) {
  const x = Math.min(1, Math.max(0, t)) * (RAMP.length - 1);
  const i = Math.min(RAMP.length - 2, Math.floor(x)), f = x - i;
  for (let k = 0; k < 3; k++) out[o + k] = RAMP_LINEAR[i][k] * (1 - f) + RAMP_LINEAR[i + 1][k] * f;
}

export async function make3D(mapEl, legendEl, showError) {
  let THREE, OrbitControls;
  try {
    THREE = await import("three");
    ({ OrbitControls } = await import("three/addons/controls/OrbitControls.js"));
  } catch (err) {
    showError("three.js could not be loaded (" + err.message + "): run npm install at the repository root.");
    throw err;
  }
  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setSize(mapEl.clientWidth, mapEl.clientHeight);
  renderer.setClearColor(BACKGROUND);
  mapEl.prepend(renderer.domElement);
  const scene = new THREE.Scene();
  const camera = new THREE.PerspectiveCamera(60, mapEl.clientWidth / mapEl.clientHeight, 0.01, 1000);
  camera.position.set(0, -3, -3);
  camera.up.set(0, -1, 0); // OpenCV camera axes: y down
  const controls = new OrbitControls(camera, renderer.domElement);
  const cloud = new Growable();
  const colours = new Growable();
  let uploaded = null; // the Float32Array the GPU buffer was made from (replaced when the cloud outgrows it)
  let changedFrom = Infinity; // the first float changed since the last upload (0 after a full refresh)
  const points = new THREE.Points(new THREE.BufferGeometry(),
    new THREE.PointsMaterial({ size: 0.02, vertexColors: true }));
  points.frustumCulled = false; // the cloud grows: no bounding sphere to keep up to date
  const path = new THREE.Line(new THREE.BufferGeometry(), new THREE.LineBasicMaterial({ color: 0xff4433 }));
  path.frustumCulled = false;
  const start = new THREE.Mesh(new THREE.SphereGeometry(0.04, 12, 8), new THREE.MeshBasicMaterial({ color: 0x22cc22 }));
  start.visible = false;
  // The camera: a pyramid from its centre to a 4:3 image 0.2 m ahead (z forward), with a tick for "up" (-y).
  const d = 0.2, w = 0.13, h = 0.1;
  const corners = [[-w, -h, d], [w, -h, d], [w, h, d], [-w, h, d]];
  const seg = [];
  for (const c of corners) seg.push(0, 0, 0, ...c);
  for (let i = 0; i < 4; i++) seg.push(...corners[i], ...corners[(i + 1) % 4]);
  seg.push(-w / 2, -h, d, 0, -h * 1.6, d, 0, -h * 1.6, d, w / 2, -h, d);
  const frustumGeo = new THREE.BufferGeometry();
  frustumGeo.setAttribute("position", new THREE.BufferAttribute(new Float32Array(seg), 3));
  const frustum = new THREE.LineSegments(frustumGeo, new THREE.LineBasicMaterial({ color: 0xffcc33 }));
  frustum.matrixAutoUpdate = false;
  frustum.visible = false;
  let floorGrid = null;
  scene.add(points, path, start, frustum, new THREE.AxesHelper(0.3));
  const view = { follow: false, auto: true };
  state.view = view;
  state.frustum = { visible: false };
  function render() { renderer.render(scene, camera); }
  controls.addEventListener("change", render);
  controls.addEventListener("start", () => { view.auto = false; });
  new ResizeObserver(() => { // the window's size and the header's (its status line wraps)
    camera.aspect = mapEl.clientWidth / mapEl.clientHeight;
    camera.updateProjectionMatrix();
    renderer.setSize(mapEl.clientWidth, mapEl.clientHeight);
    render();
  }).observe(mapEl);

  // ---------------------------------------------------------------- colour by height
  const legendBar = document.createElement("div");
  legendBar.className = "ramp";
  legendBar.style.background = "linear-gradient(to right, " +
    RAMP.map((c) => `rgb(${c.map((v) => Math.round(255 * v)).join(",")})`).join(", ") + ")";
  const legendRange = document.createElement("div");
  legendRange.className = "ramp-labels";
  legendEl.append(legendBar, legendRange,
    legendRow({ background: "#ff4433", height: "3px" }, "camera path"),
    legendRow({ background: "#22cc22", borderRadius: "50%" }, "start"),
    legendRow({ border: "2px solid #ffcc33", background: "transparent" }, "camera now"),
    legendRow({ border: "1px solid #666", background: "transparent" }, "floor grid, 1 m"));

  function heights(lo, hi) { // colour points [from, length) by height -y in the range [lo, hi]
    const span = Math.max(hi - lo, 0.05);
    return (from) => {
      const xyz = cloud.data, rgb = colours.data;
      for (let i = from; i < cloud.length; i += 3) ramp((-xyz[i + 1] - lo) / span, rgb, i);
    };
  }
  function percentileHeights() {
    const n = cloud.length / 3, step = Math.max(1, Math.floor(n / 20000));
    const hs = [];
    for (let i = 0; i < n; i += step) hs.push(-cloud.data[3 * i + 1]);
    hs.sort((a, b) => a - b);
    return [hs[Math.floor(0.02 * (hs.length - 1))], hs[Math.floor(0.98 * (hs.length - 1))]];
  }
  function recolour(from) {
    if (!cloud.length) return;
    let range = state.heightRange;
    const [lo, hi] = percentileHeights();
    const span = range ? range[1] - range[0] : 0;
    if (!range || from === 0 || lo < range[0] - 0.2 * span || hi > range[1] + 0.2 * span) {
      range = state.heightRange = [lo, hi]; // the map grew out of the ramp: colour it all again
      from = 0;
      changedFrom = 0;
      legendRange.textContent = `height ${lo.toFixed(1)} m … ${hi.toFixed(1)} m (above the first camera)`;
    }
    heights(range[0], range[1])(from);
  }

  // ---------------------------------------------------------------- fit, follow, grid
  function sphere() {
    const geo = new THREE.BufferGeometry();
    const all = new Float32Array(cloud.length + state.poses.length * 3);
    all.set(cloud.view()); all.set(pathXYZ(), cloud.length);
    geo.setAttribute("position", new THREE.BufferAttribute(all, 3));
    geo.computeBoundingSphere();
    return geo.boundingSphere;
  }
  function fit() {
    const { center, radius } = sphere();
    controls.target.copy(center);
    const r = Math.max(radius, 0.5);
    camera.position.set(center.x, center.y - r * 1.3, center.z - r * 1.3);
    controls.update();
  }
  let followed = null;
  function follow() {
    const p = currentPose();
    if (!p) return;
    const target = new THREE.Vector3(p.x, p.y, p.z);
    if (followed) camera.position.add(target.clone().sub(followed)); // keep the viewing offset
    controls.target.copy(target);
    followed = target;
    controls.update();
    state.target = [target.x, target.y, target.z];
  }
  function updateFloor() {
    if (!state.heightRange || floorGrid) return;
    const { center, radius } = sphere();
    const size = Math.max(2, Math.ceil(2 * radius));
    floorGrid = new THREE.GridHelper(size, size, 0x777777, 0x444444);
    floorGrid.position.set(center.x, -state.heightRange[0], center.z); // the grid's plane is y = const
    scene.add(floorGrid);
  }

  function draw() {
    path.geometry.dispose();
    path.geometry = new THREE.BufferGeometry();
    path.geometry.setAttribute("position", new THREE.BufferAttribute(pathXYZ(), 3));
    const xyz = pathXYZ();
    if (xyz.length) { start.position.set(xyz[0], xyz[1], xyz[2]); start.visible = true; }
    const p = currentPose();
    if (p) {
      const m = p.m;
      frustum.matrix.set(m[0], m[1], m[2], p.x, m[4], m[5], m[6], p.y, m[8], m[9], m[10], p.z, 0, 0, 0, 1);
      frustum.matrixWorldNeedsUpdate = true;
      frustum.visible = true;
      state.frustum = { visible: true, x: p.x, y: p.y, z: p.z };
    }
    if (changedFrom < cloud.length) recolour(changedFrom);
    if (cloud.data !== uploaded) { // a new (larger) array: a new GPU buffer; else only the appended range
      points.geometry.dispose();
      points.geometry = new THREE.BufferGeometry();
      points.geometry.setAttribute("position", new THREE.BufferAttribute(cloud.data, 3));
      points.geometry.setAttribute("color", new THREE.BufferAttribute(colours.data, 3));
      uploaded = cloud.data;
    } else if (changedFrom < cloud.length) {
      for (const name of ["position", "color"]) {
        const attr = points.geometry.attributes[name];
        attr.clearUpdateRanges();
        attr.addUpdateRange(changedFrom, cloud.length - changedFrom);
        attr.needsUpdate = true;
      }
    }
    changedFrom = Infinity;
    points.geometry.setDrawRange(0, cloud.length / 3);
    if (cloud.length > 0) {
      if (view.auto) fit();
      updateFloor();
    }
    if (view.follow) follow();
    render();
    state.drawn = state.mapSeq >= 0 && cloud.length > 0;
  }
  function applyDelta(msg) {
    if (msg.full) { cloud.clear(); colours.clear(); }
    changedFrom = Math.min(changedFrom, cloud.length);
    const pts = floats(msg.points);
    cloud.push(pts);
    colours.push(new Float32Array(pts.length));
    state.mapPoints = cloud.length / 3;
  }
  return {
    applyDelta, draw,
    fit: () => { view.auto = true; view.follow = false; followed = null; fit(); render(); },
    setFollow: (on) => { view.follow = on; followed = null; if (on) view.auto = false; draw(); },
    zoom: (factor) => { camera.position.lerp(controls.target, 1 - 1 / factor); view.auto = false; controls.update(); render(); },
  };
}
