// Canopy's web viewer: the shared map's occupied voxels as instanced cubes coloured by
// height, free space on demand, the latest plans with their corridors, and the map's info.
// It polls /api/version and refetches what changed. The data routes and their formats are
// described in server/src/service/viewer.rs.
//
// State for tests and scripts: <body> carries data-state (loading, ready, unauthorized,
// error), data-map-version and data-voxels (the map version and count of occupied voxels
// drawn), data-info-version and data-occupied-leaves (the last /api/info), data-plans (plans
// drawn) and, once the first frame with voxels is drawn, data-first-paint-ms
// (performance.now() then, after gl.finish()).

import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const POLL_MS = 250;
const FREE_MAX = 1000000;
// The legend's colour stops (index.html), low to high.
const STOPS = [
  0x4662d7, 0x36aaf9, 0x1ae4b6, 0x72fe5e, 0xc8ef34, 0xfaba39, 0xf66b19, 0xca2a04, 0x7a0403,
].map((c) => [((c >> 16) & 255) / 255, ((c >> 8) & 255) / 255, (c & 255) / 255]);

const $ = (id) => document.getElementById(id);
const body = document.body;

// The token: from ?token= once (then kept for the tab and taken out of the address bar),
// else from this tab's storage, else asked for when the server answers 401.
const params = new URLSearchParams(location.search);
let token = sessionStorage.getItem('canopy-token');
if (params.has('token')) {
  token = params.get('token');
  sessionStorage.setItem('canopy-token', token);
  params.delete('token');
  const rest = params.toString();
  history.replaceState(null, '', location.pathname + (rest ? '?' + rest : ''));
}
// ?free=1 shows free space from the start; ?slice=LO,HI (metres) sets the height slice.
if (params.get('free') === '1') $('show-free').checked = true;
const initialSlice = (params.get('slice') || '').split(',').map(Number);
$('login').addEventListener('submit', (e) => {
  e.preventDefault();
  token = $('token').value.trim();
  sessionStorage.setItem('canopy-token', token);
  $('login').style.display = 'none';
});

class Unauthorized extends Error {}

async function api(path, binary) {
  const headers = token ? { Authorization: 'Bearer ' + token } : {};
  const r = await fetch(path, { headers, cache: 'no-store' });
  if (r.status === 401) throw new Unauthorized(await r.text());
  if (!r.ok) throw new Error(`${path}: ${r.status} ${(await r.text()).trim()}`);
  return binary ? r.arrayBuffer() : r.json();
}

// The binary voxel format: a 40-byte header, then [i32 key x, y, z, u32 edge] per leaf.
function decodeVoxels(buf) {
  const dv = new DataView(buf);
  const magic = String.fromCharCode(...new Uint8Array(buf, 0, 4));
  if (magic !== 'CNVX' || dv.getUint32(4, true) !== 1) throw new Error('voxels: unknown format');
  const count = dv.getUint32(32, true);
  return {
    versionFirst: Number(dv.getBigUint64(8, true)),
    versionLast: Number(dv.getBigUint64(16, true)),
    resolution: dv.getFloat64(24, true),
    count,
    leftOut: (dv.getUint32(36, true) & 1) === 1,
    records: new Int32Array(buf, 40, count * 4),
  };
}

// Scene: z is up, as in the map.
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
renderer.setSize(window.innerWidth, window.innerHeight);
renderer.localClippingEnabled = true;
$('view').appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x11151c);
const camera = new THREE.PerspectiveCamera(50, window.innerWidth / window.innerHeight, 0.05, 5000);
camera.up.set(0, 0, 1);
camera.position.set(-20, -30, 20);
const controls = new OrbitControls(camera, renderer.domElement);
controls.addEventListener('change', requestRender);
scene.add(new THREE.AmbientLight(0xffffff, 1.2));
const sun = new THREE.DirectionalLight(0xffffff, 2.0);
sun.position.set(0.5, 0.8, 2.0);
scene.add(sun);
const fill = new THREE.DirectionalLight(0xffffff, 0.6);
fill.position.set(-1.0, -0.5, 0.6);
scene.add(fill);
const cube = new THREE.BoxGeometry(1, 1, 1);
const sliceBelow = new THREE.Plane(new THREE.Vector3(0, 0, 1), 0);
const sliceAbove = new THREE.Plane(new THREE.Vector3(0, 0, -1), 0);
const occupiedMaterial = new THREE.MeshLambertMaterial({ clippingPlanes: [sliceBelow, sliceAbove] });
const freeMaterial = new THREE.MeshBasicMaterial({
  color: 0x58a6ff,
  transparent: true,
  opacity: 0.05,
  depthWrite: false,
  clippingPlanes: [sliceBelow, sliceAbove],
});

let occupied = null; // { mesh, z: Float32Array of centres' heights, zMin, zMax }
let free = null;
let plansGroup = null;
let framed = false;
let renderQueued = false;
let firstPaint = null;
const t0 = performance.now();

function requestRender() {
  if (!renderQueued) {
    renderQueued = true;
    requestAnimationFrame(draw);
  }
}

function draw() {
  renderQueued = false;
  renderer.render(scene, camera);
  if (firstPaint === null && occupied && occupied.mesh.count > 0) {
    renderer.getContext().finish();
    firstPaint = performance.now();
    body.dataset.firstPaintMs = firstPaint.toFixed(1);
    $('i-paint').textContent = `${firstPaint.toFixed(0)} ms`;
  }
}

window.addEventListener('resize', () => {
  camera.aspect = window.innerWidth / window.innerHeight;
  camera.updateProjectionMatrix();
  renderer.setSize(window.innerWidth, window.innerHeight);
  requestRender();
});

function heightColour(t, out, o) {
  const x = Math.min(Math.max(t, 0), 1) * (STOPS.length - 1);
  const i = Math.min(Math.floor(x), STOPS.length - 2);
  const f = x - i;
  for (let c = 0; c < 3; c++) out[o + c] = STOPS[i][c] * (1 - f) + STOPS[i + 1][c] * f;
}

// One instanced cube per leaf, scaled to its edge; coloured by height when `colour`.
function leafMesh(v, material, colour) {
  const n = v.count;
  const mesh = new THREE.InstancedMesh(cube, material, Math.max(n, 1));
  mesh.count = n;
  mesh.frustumCulled = false;
  const m = mesh.instanceMatrix.array;
  const z = new Float32Array(n);
  const r = v.records;
  const res = v.resolution;
  let zMin = Infinity;
  let zMax = -Infinity;
  for (let i = 0; i < n; i++) {
    const e = r[4 * i + 3] >>> 0;
    const s = e * res;
    const o = 16 * i;
    m[o] = s;
    m[o + 5] = s;
    m[o + 10] = s;
    m[o + 12] = (r[4 * i] + e / 2) * res;
    m[o + 13] = (r[4 * i + 1] + e / 2) * res;
    const cz = (r[4 * i + 2] + e / 2) * res;
    m[o + 14] = cz;
    z[i] = cz;
    if (cz < zMin) zMin = cz;
    if (cz > zMax) zMax = cz;
  }
  mesh.instanceMatrix.needsUpdate = true;
  // Colours span the 1st to 99th percentile of the heights: a few outliers (a bird, a
  // reflection) do not wash the rest out.
  const [cLo, cHi] = [quantile(z, 0.01), quantile(z, 0.99)];
  if (colour) {
    const colours = new Float32Array(3 * Math.max(n, 1));
    const span = cHi > cLo ? cHi - cLo : 1;
    for (let i = 0; i < n; i++) heightColour((z[i] - cLo) / span, colours, 3 * i);
    mesh.instanceColor = new THREE.InstancedBufferAttribute(colours, 3);
  }
  return { mesh, z, zMin, zMax, cLo, cHi, count: n, leftOut: v.leftOut };
}

// The q-quantile of `values`, estimated from at most 20,000 of them.
function quantile(values, q) {
  if (!values.length) return 0;
  const step = Math.max(1, Math.floor(values.length / 20000));
  const sample = [];
  for (let i = 0; i < values.length; i += step) sample.push(values[i]);
  sample.sort((a, b) => a - b);
  return sample[Math.min(sample.length - 1, Math.floor(q * sample.length))];
}

function replace(old, next) {
  if (old) {
    scene.remove(old.mesh);
    old.mesh.dispose();
  }
  if (next) scene.add(next.mesh);
  return next;
}

// Points the camera at the bulk of the voxels (5th to 95th percentile on each axis).
function frame(o) {
  const m = o.mesh.instanceMatrix.array;
  const axis = (a) => Float32Array.from({ length: o.count }, (_, i) => m[16 * i + 12 + a]);
  const lo = [];
  const hi = [];
  for (let a = 0; a < 3; a++) {
    const c = axis(a);
    lo.push(quantile(c, 0.05));
    hi.push(quantile(c, 0.95));
  }
  const box = new THREE.Box3(new THREE.Vector3(...lo), new THREE.Vector3(...hi));
  const centre = box.getCenter(new THREE.Vector3());
  const radius = Math.max(box.getSize(new THREE.Vector3()).length() / 2, 1);
  controls.target.copy(centre);
  camera.position.copy(centre).add(new THREE.Vector3(-0.55, -0.75, 0.6).multiplyScalar(radius * 1.5));
  camera.near = radius / 500;
  camera.far = radius * 20;
  camera.updateProjectionMatrix();
  controls.update();
}

// The height slice: the sliders span the occupied voxels' heights.
function slice() {
  if (!occupied) return;
  const lo = occupied.zMin - 1;
  const hi = occupied.zMax + 1;
  const a = lo + ((hi - lo) * $('slice-lo').value) / 1000;
  const b = lo + ((hi - lo) * $('slice-hi').value) / 1000;
  sliceBelow.constant = -a;
  sliceAbove.constant = b;
  $('slice-lo-v').textContent = a.toFixed(2);
  $('slice-hi-v').textContent = b.toFixed(2);
  let n = 0;
  for (const z of occupied.z) if (z >= a && z <= b) n++;
  $('i-slice').textContent = n.toLocaleString('en');
  requestRender();
}
$('slice-lo').addEventListener('input', slice);
$('slice-hi').addEventListener('input', slice);

function showInfo(info) {
  $('i-version').textContent = info.map_version;
  $('i-resolution').textContent = `${info.resolution_m} m`;
  $('i-frames').textContent = info.frames_ingested.toLocaleString('en');
  $('i-leaves').textContent = info.leaves.toLocaleString('en');
  $('i-occupied').textContent = info.occupied_leaves.toLocaleString('en');
  $('i-memory').textContent = `${(info.memory_bytes / 1048576).toFixed(1)} MiB`;
  const b = info.bounds_world;
  $('i-bounds').textContent = b
    ? [0, 1, 2].map((a) => `${b.min[a].toFixed(0)}…${b.max[a].toFixed(0)}`).join(', ') + ' m'
    : 'empty';
  body.dataset.infoVersion = info.map_version;
  body.dataset.occupiedLeaves = info.occupied_leaves;
}

let drawnVersion = null;

async function refreshMap() {
  const start = performance.now();
  const buf = await api('/api/voxels?state=occupied', true);
  const fetched = performance.now();
  const v = decodeVoxels(buf);
  occupied = replace(occupied, leafMesh(v, occupiedMaterial, true));
  // The last refresh: fetching the voxels, and building the mesh, milliseconds.
  body.dataset.refreshMs = `${(fetched - start).toFixed(0)}+${(performance.now() - fetched).toFixed(0)}`;
  if (!framed && occupied.count > 0) {
    frame(occupied);
    framed = true;
    if (initialSlice.length === 2 && initialSlice.every(Number.isFinite)) {
      const lo = occupied.zMin - 1;
      const span = occupied.zMax + 1 - lo;
      $('slice-lo').value = Math.round((1000 * (initialSlice[0] - lo)) / span);
      $('slice-hi').value = Math.round((1000 * (initialSlice[1] - lo)) / span);
    }
  }
  // A walk that saw frames arrive is drawn, and fetched again at the next poll.
  drawnVersion = v.versionFirst;
  $('i-drawn').textContent =
    occupied.count.toLocaleString('en') + (occupied.leftOut ? ' (more left out)' : '');
  $('z-lo').textContent = `${occupied.cLo.toFixed(1)} m`;
  $('z-hi').textContent = `${occupied.cHi.toFixed(1)} m`;
  body.dataset.mapVersion = v.versionLast;
  body.dataset.voxels = occupied.count;
  document.title = `Canopy map v${v.versionLast}: ${occupied.count} occupied voxels`;
  requestRender();
  // The info after the voxels: its statistics walk the whole tree again.
  showInfo(await api('/api/info'));
  if ($('show-free').checked) await refreshFree();
  slice();
}

async function refreshFree() {
  const v = decodeVoxels(await api(`/api/voxels?state=free&max=${FREE_MAX}`, true));
  free = replace(free, leafMesh(v, freeMaterial, false));
  $('i-free').textContent = free.count.toLocaleString('en') + (free.leftOut ? ' (more left out)' : '');
  requestRender();
}

$('show-free').addEventListener('change', async () => {
  if ($('show-free').checked) {
    await refreshFree().catch(failed);
  } else {
    free = replace(free, null);
    $('i-free').textContent = '–';
    requestRender();
  }
});

function boxEdges(boxes) {
  const p = [];
  for (const { min: a, max: b } of boxes) {
    if (!a || !b) continue;
    const c = [0, 1, 2, 3, 4, 5, 6, 7].map((i) => [i & 1 ? b[0] : a[0], i & 2 ? b[1] : a[1], i & 4 ? b[2] : a[2]]);
    for (const [i, j] of [[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6], [3, 7]]) {
      p.push(...c[i], ...c[j]);
    }
  }
  return new THREE.BufferGeometry().setAttribute('position', new THREE.Float32BufferAttribute(p, 3));
}

let plansSeen = null;

async function refreshPlans() {
  const j = await api('/api/plans');
  plansSeen = j.plans_made;
  if (plansGroup) {
    scene.remove(plansGroup);
    plansGroup.traverse((o) => o.geometry && o.geometry.dispose());
  }
  plansGroup = new THREE.Group();
  plansGroup.visible = $('show-plans').checked;
  const list = $('plans');
  list.replaceChildren();
  j.plans.forEach((p, k) => {
    const newest = k === 0;
    const ok = p.status === 'PLAN_STATUS_SUCCESS';
    const li = document.createElement('li');
    li.className = ok ? 'ok' : 'fail';
    const what = p.status.replace('PLAN_STATUS_', '').toLowerCase().replaceAll('_', ' ');
    li.textContent = ok
      ? `#${p.number} ${what}: ${p.length_m.toFixed(1)} m, ${p.duration_s.toFixed(1)} s, ${p.corridor.length} boxes (v${p.map_version})`
      : `#${p.number} ${what}: ${p.message} (v${p.map_version})`;
    list.appendChild(li);
    const opacity = newest ? 1.0 : 0.35;
    if (p.corridor.length) {
      plansGroup.add(new THREE.LineSegments(boxEdges(p.corridor),
        new THREE.LineBasicMaterial({ color: 0xf2cc60, transparent: true, opacity })));
    }
    const traj = p.trajectory.filter((q) => q);
    if (traj.length > 1) {
      plansGroup.add(new THREE.Line(
        new THREE.BufferGeometry().setFromPoints(traj.map((q) => new THREE.Vector3(...q))),
        new THREE.LineBasicMaterial({ color: 0xff4fd8, transparent: true, opacity })));
    }
    const path = p.path.filter((q) => q);
    if (path.length) {
      plansGroup.add(new THREE.Points(
        new THREE.BufferGeometry().setFromPoints(path.map((q) => new THREE.Vector3(...q))),
        new THREE.PointsMaterial({ color: 0xffffff, size: 4, sizeAttenuation: false, transparent: true, opacity })));
    }
  });
  if (!j.plans.length) list.innerHTML = '<li>none yet</li>';
  scene.add(plansGroup);
  body.dataset.plans = j.plans.length;
  requestRender();
}

$('show-plans').addEventListener('change', () => {
  if (plansGroup) plansGroup.visible = $('show-plans').checked;
  requestRender();
});

function failed(e) {
  const s = $('status');
  s.className = 'error';
  if (e instanceof Unauthorized) {
    body.dataset.state = 'unauthorized';
    s.textContent = `token needed: ${e.message}`;
    $('login').style.display = 'block';
  } else {
    body.dataset.state = 'error';
    s.textContent = String(e.message || e);
  }
}

async function poll() {
  try {
    const v = await api('/api/version');
    if (drawnVersion === null || ($('follow').checked && v.map_version !== drawnVersion)) {
      await refreshMap();
    }
    if (v.plans_made !== plansSeen) await refreshPlans();
    body.dataset.state = 'ready';
    $('status').className = '';
    $('status').textContent = `live, polling every ${POLL_MS} ms`;
  } catch (e) {
    failed(e);
  }
  setTimeout(poll, POLL_MS);
}

body.dataset.scriptMs = (performance.now() - t0).toFixed(1);
poll();
