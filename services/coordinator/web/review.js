// The review page: an annotator's four panels over the coordinator's review API
// (/v1/openapi.json, the `review` routes). Every change is sent as it is made and the
// store's answer replaces the page's state, so what the page shows is what is stored.
//
// Frames: boxes and points are in the camera frame of the image (OpenCV axes: x right,
// y down, z forward), metres. A box is Omni3D's: `center_cam`, `dimensions` [w, h, l],
// `R_cam` (columns are the box's own axes: x carries l, y carries h, z carries w).
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

const TOKEN_KEY = "la3d-token";
const ANNOTATOR_KEY = "la3d-annotator";
const LEASE_KEY = "la3d-review-lease";
const STEP_M = 0.05;
const STEP_RAD = (5 * Math.PI) / 180;
const MIN_DIMENSION_M = 0.01;
const RENEW_MS = 30000;

const $ = (id) => document.getElementById(id);
const body = document.body;

// ---- the API ---------------------------------------------------------------------------

class ApiError extends Error {
  constructor(status, code, message) {
    super(message);
    this.status = status;
    this.code = code;
  }
}

async function api(path, options = {}) {
  const headers = Object.assign({}, options.headers || {});
  const token = localStorage.getItem(TOKEN_KEY);
  if (token) headers.Authorization = "Bearer " + token;
  if (options.json !== undefined) {
    headers["Content-Type"] = "application/json";
    options = Object.assign({}, options, { method: options.method || "POST", body: JSON.stringify(options.json) });
  }
  const response = await fetch(path, Object.assign({}, options, { headers }));
  if (response.status === 401) {
    $("token-form").classList.add("shown");
    throw new ApiError(401, "unauthorized", "a valid annotator (or admin) token is needed");
  }
  if (!response.ok) {
    let code = "http_" + response.status, message = path + ": HTTP " + response.status;
    try {
      const e = (await response.json()).error || {};
      code = e.code || code;
      message = e.message || message;
    } catch (_) { /* not JSON */ }
    throw new ApiError(response.status, code, message);
  }
  return response;
}

const apiJson = async (path, options) => {
  const r = await api(path, options);
  return r.status === 204 ? null : r.json();
};

// ---- box geometry (the same conventions as la3d-geometry's box_edit) -------------------

const col = (R, i) => [R[0][i], R[1][i], R[2][i]];
const matMul = (A, B) => A.map((row) => [0, 1, 2].map((j) => row[0] * B[0][j] + row[1] * B[1][j] + row[2] * B[2][j]));
const matVec = (A, v) => A.map((row) => row[0] * v[0] + row[1] * v[1] + row[2] * v[2]);
const matTVec = (A, v) => [0, 1, 2].map((j) => A[0][j] * v[0] + A[1][j] * v[1] + A[2][j] * v[2]);
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const copyBox = (b) => ({ center_cam: b.center_cam.slice(), dimensions: b.dimensions.slice(), R_cam: b.R_cam.map((r) => r.slice()) });
// Local axis i (x, y, z) carries dimensions[DIM[i]] ([w, h, l]).
const DIM = [2, 1, 0];
const halfExtents = (b) => [b.dimensions[2] / 2, b.dimensions[1] / 2, b.dimensions[0] / 2];

function corners(b) {
  const h = halfExtents(b);
  const out = [];
  for (let i = 0; i < 8; i++) {
    const local = [(i & 1 ? 1 : -1) * h[0], (i & 2 ? 1 : -1) * h[1], (i & 4 ? 1 : -1) * h[2]];
    out.push(add(b.center_cam, matVec(b.R_cam, local)));
  }
  return out;
}
// The front (+x) face, the box's heading: corners 1, 3, 7, 5 in order around it.
const FRONT = [1, 3, 7, 5];
// A canvas's 2D context drawn in CSS pixels: its backing store sized to `w` x `h` at the
// device's pixel ratio (resized only when that changed, which clears it).
function canvas2d(canvas, w, h) {
  const dpr = window.devicePixelRatio || 1;
  if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
    canvas.width = Math.round(w * dpr);
    canvas.height = Math.round(h * dpr);
  }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  return ctx;
}
const EDGES = [];
for (let i = 0; i < 8; i++) for (const bit of [1, 2, 4]) if (!(i & bit)) EDGES.push([i, i | bit]);

function nudge(b, axis, by) {
  const n = copyBox(b);
  n.center_cam = add(b.center_cam, scale(col(b.R_cam, axis), by));
  return n;
}
function rotateAboutUp(b, angle) {
  // About the box's own y axis through its centre: R' = R Ry(angle).
  const c = Math.cos(angle), s = Math.sin(angle);
  const n = copyBox(b);
  n.R_cam = matMul(b.R_cam, [[c, 0, s], [0, 1, 0], [-s, 0, c]]);
  return n;
}
function flipHeading(b) {
  const n = copyBox(b);
  n.R_cam = matMul(b.R_cam, [[-1, 0, 0], [0, 1, 0], [0, 0, -1]]);
  return n;
}
function resize(b, axis, by) {
  const n = copyBox(b);
  n.dimensions[DIM[axis]] = Math.max(MIN_DIMENSION_M, b.dimensions[DIM[axis]] + by);
  return n;
}
// Half extents and a centre shift, both in the box's own frame, applied at once.
function reshaped(b, half, shiftLocal) {
  const n = copyBox(b);
  for (let i = 0; i < 3; i++) n.dimensions[DIM[i]] = Math.max(MIN_DIMENSION_M, 2 * half[i]);
  n.center_cam = add(b.center_cam, matVec(b.R_cam, shiftLocal));
  return n;
}
function euler(R) {
  // R = Ry(yaw) Rx(pitch) Rz(roll).
  const pitch = Math.asin(Math.max(-1, Math.min(1, -R[1][2])));
  return [Math.atan2(R[0][2], R[2][2]), pitch, Math.atan2(R[1][0], R[1][1])];
}
function fromEuler(yaw, pitch, roll) {
  const cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
  const cr = Math.cos(roll), sr = Math.sin(roll);
  const Ry = [[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]];
  const Rx = [[1, 0, 0], [0, cp, -sp], [0, sp, cp]];
  const Rz = [[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]];
  return matMul(Ry, matMul(Rx, Rz));
}

// ---- state -----------------------------------------------------------------------------

const S = {
  dataset: null,
  annotator: "",
  order: "score",
  lease: null,          // the lease token of the image held
  image: null,          // the ImageReview as the store last answered
  selected: null,       // annotation id
  draft: null,          // a box being dragged, not yet sent
  cloud: null,          // { k, width, height, positions, colours, count }
  picture: null,        // ImageBitmap of the source image
  history: [],          // images submitted in this session, oldest first
  back: null,           // while going back through them: the index shown, else null
  held: null,           // while going back: { image, lease } of the image this tab holds
  readOnly: false,
  openedAt: 0,
  pending: 0,
  generation: 0,
  seen: new Set(),      // boxes selected while this image is shown
  warned: null,         // the version at which unseen boxes were pointed out
};
let chain = Promise.resolve();

function setStatus(text, error = false) {
  $("status").textContent = text;
  $("status").classList.toggle("error", error);
}
function banner(text) {
  $("banner").textContent = text || "";
  $("banner").classList.toggle("shown", Boolean(text));
}
const selectedBox = () => S.image && S.image.boxes.find((b) => b.annotation_id === S.selected);
const shownBox = (b) => (S.draft && b.annotation_id === S.selected ? S.draft : b.box);

// ---- sending changes -------------------------------------------------------------------

function send(change, optimistic) {
  if (!S.image || S.readOnly || !S.lease) return Promise.resolve();
  if (S.image.discarded && change.annotation_id !== undefined) {
    banner("this image is discarded: restore it to change its boxes");
    return Promise.resolve();
  }
  const image = S.image.image_id;
  const generation = S.generation;
  // From the key press (or the drag's end) to the store's answer drawn: the bench's figure.
  const started = performance.now();
  if (optimistic) {
    const b = S.image.boxes.find((x) => x.annotation_id === change.annotation_id);
    if (b) b.box = optimistic;
  }
  S.pending += 1;
  body.dataset.pending = String(S.pending);
  draw();
  chain = chain.then(async () => {
    if (generation !== S.generation || !S.image || S.image.image_id !== image) return;
    let same = false;
    try {
      const asked = performance.now();
      const answer = await apiJson(`/v1/datasets/${S.dataset}/review/images/${image}/changes`, {
        json: { token: S.lease, version: S.image.version, change },
      });
      body.dataset.lastStoreMs = (performance.now() - asked).toFixed(2);
      if (S.image && S.image.image_id === image) {
        // The answer is what was drawn already when it carries the box sent: only the
        // side panel and the box colours change, not the views' points.
        same = Boolean(optimistic) && sameBox(answer, change.annotation_id, optimistic);
        S.image = answer;
      }
      banner("");
    } catch (e) {
      // Drop what was queued after the refused change, and show the store's state.
      S.generation += 1;
      banner(`${change.action} refused: ${e.message}`);
      if (e.code === "lease_lost") stopRenewing();
      try {
        S.image = await apiJson(`/v1/datasets/${S.dataset}/review/images/${image}`);
      } catch (_) { /* keep what is shown */ }
    } finally {
      S.pending -= 1;
      body.dataset.pending = String(S.pending);
      body.dataset.version = String(S.image ? S.image.version : "");
      if (same) drawAnswered();
      else draw();
      body.dataset.lastEditMs = (performance.now() - started).toFixed(2);
      body.dataset.edits = String(Number(body.dataset.edits || 0) + 1);
    }
  });
  return chain;
}

function sameBox(answer, annotationId, box) {
  const b = answer.boxes.find((x) => x.annotation_id === annotationId);
  return Boolean(b && b.box) && JSON.stringify(b.box) === JSON.stringify(box);
}

function edit(newBox) {
  const b = selectedBox();
  if (!b || !b.box) return;
  send({ action: "edit", annotation_id: b.annotation_id, box: newBox }, newBox);
}

// ---- leases ----------------------------------------------------------------------------

let renewTimer = null;
function stopRenewing() {
  if (renewTimer) clearInterval(renewTimer);
  renewTimer = null;
}
// Every lease this tab has: the image shown, and the one it went back from (still its own).
function startRenewing() {
  stopRenewing();
  renewTimer = setInterval(async () => {
    const leases = [];
    if (S.image && S.lease) leases.push({ id: S.image.image_id, token: S.lease, shown: true });
    if (S.held) leases.push({ id: S.held.image.image_id, token: S.held.lease, shown: false });
    for (const lease of leases) {
      try {
        await apiJson(`/v1/datasets/${S.dataset}/review/images/${lease.id}/renew`, { json: { token: lease.token } });
      } catch (e) {
        if (e.code !== "lease_lost") continue;
        if (lease.shown) {
          banner("the lease on this image was lost (it may be another annotator's now): press n for another");
          S.lease = null;
        } else {
          banner(`the lease on image ${lease.id} was lost while you looked back: n takes another`);
          S.held = null;
        }
      }
    }
  }, RENEW_MS);
}

// ---- loading an image ------------------------------------------------------------------

function parseCloud(buffer) {
  const bytes = new Uint8Array(buffer);
  const magic = String.fromCharCode(...bytes.subarray(0, 8));
  if (magic !== "LA3DPTS1") throw new Error("the point cloud is not LA3DPTS1");
  const view = new DataView(buffer);
  const width = view.getUint32(8, true), height = view.getUint32(12, true);
  const count = view.getUint32(20, true);
  const k = [0, 1, 2].map((r) => [0, 1, 2].map((c) => view.getFloat64(24 + 8 * (3 * r + c), true)));
  if (buffer.byteLength !== 96 + 15 * count) throw new Error("the point cloud's length does not match its count");
  return {
    width, height, count, k,
    positions: new Float32Array(buffer, 96, 3 * count),
    colours: new Uint8Array(buffer, 96 + 12 * count, 3 * count),
  };
}

async function show(imageReview, lease, readOnly = false) {
  S.image = imageReview;
  S.lease = lease;
  S.readOnly = readOnly;
  S.draft = null;
  S.generation += 1;
  const first = imageReview.boxes.filter((b) => b.box && b.status !== "rejected")
    .sort((a, b) => (a.score ?? 1) - (b.score ?? 1))[0] || imageReview.boxes[0];
  S.selected = first ? first.annotation_id : null;
  S.seen = new Set(S.selected == null ? [] : [S.selected]);
  S.warned = null;
  body.dataset.unseen = "";
  clearReject();
  body.dataset.ready = "loading";
  const id = imageReview.image_id;
  const started = performance.now();
  const [cloudBuffer, pictureBlob] = await Promise.all([
    api(`/v1/datasets/${S.dataset}/images/${id}/points`).then((r) => r.arrayBuffer()),
    api(`/v1/datasets/${S.dataset}/images/${id}/image.png`).then((r) => r.blob()),
  ]);
  S.cloud = parseCloud(cloudBuffer);
  S.picture = await createImageBitmap(pictureBlob);
  scene3d.setCloud(S.cloud);
  const loadedMs = performance.now() - started;
  S.openedAt = Date.now();
  if (lease) {
    sessionStorage.setItem(LEASE_KEY, JSON.stringify({ dataset: S.dataset, image: id, token: lease }));
    startRenewing();
  }
  draw();
  scene3d.viewBox();
  body.dataset.image = String(id);
  body.dataset.version = String(imageReview.version);
  body.dataset.pointsMs = loadedMs.toFixed(1);
  body.dataset.points = String(S.cloud.count);
  body.dataset.readOnly = String(readOnly);
  body.dataset.ready = "true";
  setStatus(`image ${id}${readOnly ? " (read only)" : ""}: ${imageReview.boxes.length} boxes, ` +
    `${S.cloud.count.toLocaleString()} points in ${loadedMs.toFixed(0)} ms`);
}

async function claimNext() {
  stopRenewing();
  sessionStorage.removeItem(LEASE_KEY);
  // A link may name the image to open first (`&image=`); when it is not free, the next one
  // in the order instead.
  const wanted = S.wanted;
  S.wanted = null;
  const claim = (extra) => apiJson(`/v1/datasets/${S.dataset}/review/claim`, {
    json: Object.assign({ annotator: S.annotator, order: S.order }, extra),
  });
  let answer = await claim(wanted ? { image: wanted } : {});
  if (!answer.image && wanted) {
    banner(`image ${wanted} is not free for review; the next one instead`);
    answer = await claim({});
  }
  if (!answer.image) {
    S.image = null;
    S.lease = null;
    draw();
    body.dataset.image = "";
    body.dataset.ready = "empty";
    setStatus("no image left to review in this dataset");
    return;
  }
  await show(answer.image, answer.image.lease_token);
}

async function start() {
  S.dataset = Number($("dataset").value);
  S.annotator = $("annotator").value.trim();
  S.order = $("order").value;
  if (!Number.isInteger(S.dataset) || S.dataset <= 0 || !S.annotator) {
    setStatus("give a dataset id and your name, then Start");
    return;
  }
  localStorage.setItem(ANNOTATOR_KEY, S.annotator);
  const url = new URL(location.href);
  url.searchParams.set("dataset", String(S.dataset));
  url.searchParams.set("annotator", S.annotator);
  url.searchParams.set("order", S.order);
  history.replaceState(null, "", url);
  // A reload keeps the image this tab held, if its lease is still good.
  const kept = JSON.parse(sessionStorage.getItem(LEASE_KEY) || "null");
  if (kept && kept.dataset === S.dataset) {
    try {
      await apiJson(`/v1/datasets/${S.dataset}/review/images/${kept.image}/renew`, { json: { token: kept.token } });
      const r = await apiJson(`/v1/datasets/${S.dataset}/review/images/${kept.image}`);
      await show(r, kept.token);
      return;
    } catch (_) { /* gone: claim another */ }
  }
  await claimNext();
}

async function submitAndNext() {
  if (S.readOnly) {
    await forward();
    return;
  }
  if (!S.image || !S.lease) {
    await claimNext();
    return;
  }
  await chain;
  const image = S.image;
  // Boxes never selected on this image: said once (per version), the next n submits.
  const unseen = image.discarded ? [] : image.boxes.filter((b) => b.box && !S.seen.has(b.annotation_id));
  body.dataset.unseen = String(unseen.length);
  if (unseen.length && S.warned !== image.version) {
    S.warned = image.version;
    banner(`${unseen.length} box${unseen.length > 1 ? "es were" : " was"} never looked at ` +
      `(${unseen.map((b) => b.annotation_id).join(", ")}): n again submits anyway`);
    return;
  }
  try {
    await apiJson(`/v1/datasets/${S.dataset}/review/images/${image.image_id}/submit`, {
      json: { token: S.lease, version: image.version, time_ms: Date.now() - S.openedAt },
    });
  } catch (e) {
    banner("submit refused: " + e.message);
    return;
  }
  S.history = S.history.filter((id) => id !== image.image_id);
  S.history.push(image.image_id);
  S.lease = null;
  // A reopened image was corrected: back to the image this tab held, if it still does.
  if (S.held) await backToHeld();
  else await claimNext();
}

// The image this tab held before it went back, shown again with its lease.
async function backToHeld() {
  const held = S.held;
  S.held = null;
  S.back = null;
  try {
    await apiJson(`/v1/datasets/${S.dataset}/review/images/${held.image.image_id}/renew`, { json: { token: held.lease } });
    const r = await apiJson(`/v1/datasets/${S.dataset}/review/images/${held.image.image_id}`);
    await show(r, held.lease);
  } catch (_) {
    banner(`image ${held.image.image_id} was no longer yours; the next one instead`);
    await claimNext();
  }
}

// `p`: the image submitted before the one shown, read only. The image this tab holds stays
// its own (its lease is renewed) until `n` comes back to it.
async function previousImage() {
  await chain;
  const at = S.back === null ? S.history.length : S.back;
  if (at === 0) return;
  if (S.back === null && S.image && S.lease && !S.readOnly) S.held = { image: S.image, lease: S.lease };
  S.back = at - 1;
  const r = await apiJson(`/v1/datasets/${S.dataset}/review/images/${S.history[S.back]}`);
  await show(r, null, true);
  startRenewing();
}

// `n` while going back: the next submitted image, then the one this tab holds.
async function forward() {
  if (S.back !== null && S.back + 1 < S.history.length) {
    S.back += 1;
    const r = await apiJson(`/v1/datasets/${S.dataset}/review/images/${S.history[S.back]}`);
    await show(r, null, true);
    startRenewing();
  } else if (S.held) {
    await backToHeld();
  } else {
    S.back = null;
    await claimNext();
  }
}

// `o` on a submitted image shown read only: take it again to correct it.
async function reopen() {
  if (!S.readOnly || !S.image) return;
  const id = S.image.image_id;
  const answer = await apiJson(`/v1/datasets/${S.dataset}/review/claim`, {
    json: { annotator: S.annotator, order: S.order, image: id, reopen: true },
  });
  if (!answer.image) {
    banner(`image ${id} is held by someone else: it cannot be reopened now`);
    return;
  }
  S.back = null;
  await show(answer.image, answer.image.lease_token);
}

// ---- panel 1: the scene's points with every box (three.js) ------------------------------

// Three.js looks down -z with y up; the camera frame looks down +z with y down.
const toThree = (p) => new THREE.Vector3(p[0], -p[1], -p[2]);

const scene3d = (() => {
  const host = $("scene3d");
  // Two layers: the points (WebGL), drawn again only when the view or the cloud changes,
  // and the boxes over them (a 2D canvas, projected by the same camera), drawn again on
  // every edit. Any WebGL frame, even of a few lines, cost 40 to 160 ms in software WebGL:
  // most of an edit's time.
  let renderer = null;
  const overlay = document.createElement("canvas");
  overlay.className = "overlay";
  try {
    renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  } catch (e) {
    renderer = null;
    const p = document.createElement("p");
    p.style.cssText = "color:#ccc;padding:2em";
    p.textContent = "WebGL is not available in this browser: " + e.message;
    host.appendChild(p);
  }
  const scene = new THREE.Scene();
  const camera = new THREE.PerspectiveCamera(55, 1, 0.01, 500);
  let controls = null, points = null;
  // Each box as drawn: its id, colour, corners and front centre in the camera frame.
  let shapes = [];
  // Each edge as drawn on the overlay, in CSS pixels, for clicks.
  let segments = [];
  if (renderer) {
    renderer.setPixelRatio(window.devicePixelRatio || 1);
    // The image's colours are shown as they are, not taken for linear light.
    renderer.outputColorSpace = THREE.LinearSRGBColorSpace;
    host.appendChild(renderer.domElement);
    host.appendChild(overlay);
    controls = new OrbitControls(camera, overlay);
    controls.addEventListener("change", () => render());
  }
  function render() {
    if (!renderer) return;
    renderer.render(scene, camera);
    renderBoxes();
  }
  function renderBoxes() {
    if (!renderer) return;
    const w = host.clientWidth, h = host.clientHeight;
    const ctx = canvas2d(overlay, w, h);
    ctx.clearRect(0, 0, w, h);
    camera.updateMatrixWorld();
    // A point of the camera frame on the overlay; none behind the viewer.
    const screen = (p) => {
      const v = toThree(p);
      if (v.clone().applyMatrix4(camera.matrixWorldInverse).z > -camera.near) return null;
      v.project(camera);
      return [((v.x + 1) / 2) * w, ((1 - v.y) / 2) * h];
    };
    segments = [];
    for (const shape of shapes) {
      const c = shape.corners.map(screen);
      ctx.strokeStyle = shape.colour;
      ctx.lineWidth = shape.selected ? 2 : 1.2;
      ctx.beginPath();
      for (const [i, j] of EDGES) {
        if (!c[i] || !c[j]) continue;
        ctx.moveTo(...c[i]);
        ctx.lineTo(...c[j]);
        segments.push({ id: shape.id, a: c[i], b: c[j] });
      }
      ctx.stroke();
      // The heading: from the centre through the front (+x) face, and a little beyond.
      const from = screen(shape.center), to = screen(shape.beyondFront);
      if (from && to) {
        ctx.strokeStyle = "#ff5252";
        ctx.fillStyle = "#ff5252";
        ctx.lineWidth = 2;
        ctx.beginPath();
        ctx.moveTo(...from);
        ctx.lineTo(...to);
        ctx.stroke();
        const angle = Math.atan2(to[1] - from[1], to[0] - from[0]);
        ctx.beginPath();
        ctx.moveTo(...to);
        ctx.lineTo(to[0] - 8 * Math.cos(angle - 0.4), to[1] - 8 * Math.sin(angle - 0.4));
        ctx.lineTo(to[0] - 8 * Math.cos(angle + 0.4), to[1] - 8 * Math.sin(angle + 0.4));
        ctx.closePath();
        ctx.fill();
      }
    }
    host.dataset.segments = JSON.stringify(segments.map((g) => [g.id, ...g.a, ...g.b].map((x) => Math.round(x))));
  }
  function resize() {
    if (!renderer) return;
    const w = host.clientWidth, h = host.clientHeight;
    renderer.setSize(w, h, false);
    camera.aspect = w / Math.max(1, h);
    camera.updateProjectionMatrix();
    render();
  }
  function setCloud(cloud) {
    if (points) {
      scene.remove(points);
      points.geometry.dispose();
    }
    const g = new THREE.BufferGeometry();
    const flipped = new Float32Array(cloud.positions.length);
    for (let i = 0; i < cloud.positions.length; i += 3) {
      flipped[i] = cloud.positions[i];
      flipped[i + 1] = -cloud.positions[i + 1];
      flipped[i + 2] = -cloud.positions[i + 2];
    }
    g.setAttribute("position", new THREE.BufferAttribute(flipped, 3));
    g.setAttribute("color", new THREE.BufferAttribute(colours(cloud), 3, true));
    points = new THREE.Points(g, new THREE.PointsMaterial({ size: pointSize(), sizeAttenuation: false, vertexColors: true }));
    scene.add(points);
    camera.fov = (2 * Math.atan(cloud.height / 2 / cloud.k[1][1]) * 180) / Math.PI;
    resize();
  }
  // The picture's colours, or depth as a ramp (near warm, far cool) over the 2nd to 98th
  // percentile of the points' depths.
  function colours(cloud) {
    if (!$("depth-colour").checked) return cloud.colours;
    const n = cloud.count, z = new Float32Array(n);
    for (let i = 0; i < n; i++) z[i] = cloud.positions[3 * i + 2];
    const sorted = Float32Array.from(z).sort();
    const lo = sorted[Math.floor(0.02 * (n - 1))] || 0, hi = sorted[Math.floor(0.98 * (n - 1))] || 1;
    const out = new Uint8Array(3 * n);
    for (let i = 0; i < n; i++) {
      const t = Math.min(1, Math.max(0, (z[i] - lo) / Math.max(1e-6, hi - lo)));
      out[3 * i] = Math.round(255 * (1 - t));
      out[3 * i + 1] = Math.round(255 * (1 - Math.abs(2 * t - 1)) * 0.8);
      out[3 * i + 2] = Math.round(255 * t);
    }
    return out;
  }
  const pointSize = () => Number($("point-size").value) || 2;
  function restyle() {
    if (!points || !S.cloud) return;
    points.material.size = pointSize();
    points.geometry.setAttribute("color", new THREE.BufferAttribute(colours(S.cloud), 3, true));
    body.dataset.pointSize = String(points.material.size);
    body.dataset.depthColour = String($("depth-colour").checked);
    render();
  }
  let drawnBoxes = null;
  function setBoxes(image) {
    // Nothing to draw again when the boxes, their statuses and the selection are as drawn.
    const signature = image ? JSON.stringify([S.selected, image.image_id,
      image.boxes.map((b) => [b.annotation_id, b.status, shownBox(b)])]) : "";
    if (signature === drawnBoxes) return;
    drawnBoxes = signature;
    shapes = [];
    for (const b of image ? image.boxes : []) {
      const box = shownBox(b);
      if (!box) continue;
      const selected = b.annotation_id === S.selected;
      shapes.push({
        id: b.annotation_id,
        selected,
        colour: b.status === "rejected" ? "#777" : selected ? "#f0a020" : "#4fc3f7",
        corners: corners(box),
        center: box.center_cam,
        beyondFront: add(box.center_cam, scale(col(box.R_cam, 0), 0.65 * box.dimensions[2])),
      });
    }
    renderBoxes();
  }
  // A click (not a drag of the view) on, or within 6 px of, a box's edge selects it.
  const toSegment = (p, a, b) => {
    const dx = b[0] - a[0], dy = b[1] - a[1];
    const t = Math.max(0, Math.min(1, ((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / Math.max(1e-9, dx * dx + dy * dy)));
    return Math.hypot(p[0] - a[0] - t * dx, p[1] - a[1] - t * dy);
  };
  let downAt = null;
  overlay.addEventListener("pointerdown", (e) => { downAt = [e.clientX, e.clientY]; });
  overlay.addEventListener("pointerup", (e) => {
    if (!downAt || Math.hypot(e.clientX - downAt[0], e.clientY - downAt[1]) > 4) return;
    const r = overlay.getBoundingClientRect();
    const p = [e.clientX - r.left, e.clientY - r.top];
    const near = segments.map((s) => [toSegment(p, s.a, s.b), s.id]).sort((x, y) => x[0] - y[0])[0];
    if (near && near[0] <= 6) select(near[1]);
  });
  function viewBox() {
    if (!controls) return;
    const b = selectedBox();
    const box = b && shownBox(b);
    if (!box) {
      camera.position.set(0, 0, 0);
      controls.target.set(0, 0, -3);
    } else {
      const target = toThree(box.center_cam);
      const diag = Math.hypot(...box.dimensions);
      // From the image's own camera side, a little above, far enough to see the box whole.
      const back = target.clone().negate().normalize();
      camera.position.copy(target).addScaledVector(back, 2.5 * diag + 0.5).add(new THREE.Vector3(0, 0.6 * diag, 0));
      controls.target.copy(target);
    }
    controls.update();
    render();
  }
  new ResizeObserver(resize).observe(host);
  return { setCloud, setBoxes, viewBox, render, restyle, available: () => Boolean(renderer) };
})();

// ---- panel 2: three orthographic views along the selected box's axes --------------------

// Each view: the local axes across (a) and up the screen (b); `down` when +b points down.
const VIEWS = {
  top: { a: 0, b: 2, down: false },
  front: { a: 0, b: 1, down: true },
  side: { a: 2, b: 1, down: true },
};
const HANDLE_PX = 8;
const drag = { view: null, kind: null, ka: 0, kb: 0, x0: 0, y0: 0, start: null, frame: null };

function viewFrame(canvas, box) {
  // Centre and scale (CSS px per metre) of a view: the box fills 55 % of the short side.
  const v = VIEWS[canvas.dataset.view];
  const h = halfExtents(box);
  const w = canvas.clientWidth, ht = canvas.clientHeight;
  const extent = Math.max(2 * h[v.a], 2 * h[v.b], 0.05);
  return { cx: w / 2, cy: ht / 2, s: (0.55 * Math.min(w, ht)) / extent, center: box.center_cam.slice(), R: box.R_cam };
}

function toScreen(frame, v, a, b) {
  return [frame.cx + frame.s * a, v.down ? frame.cy + frame.s * b : frame.cy - frame.s * b];
}

// The points near a view's box, in its frame: one pass over the cloud for the three views
// (and none while the frame is the same), not one pass per view per draw.
const nearMemo = [];
function nearPoints(frame, half) {
  const key = JSON.stringify([frame.center, frame.R, half, S.generation, S.cloud.count]);
  const hit = nearMemo.find((m) => m.key === key);
  if (hit) return hit.value;
  const p = S.cloud.positions;
  const reach = half.map((x) => 1.5 * x + 0.1);
  const radius2 = reach[0] ** 2 + reach[1] ** 2 + reach[2] ** 2;
  const index = [], local = [];
  const [c0, c1, c2] = frame.center, R = frame.R;
  for (let i = 0; i < S.cloud.count; i++) {
    const d0 = p[3 * i] - c0, d1 = p[3 * i + 1] - c1, d2 = p[3 * i + 2] - c2;
    if (d0 * d0 + d1 * d1 + d2 * d2 > radius2) continue;
    const q0 = R[0][0] * d0 + R[1][0] * d1 + R[2][0] * d2;
    const q1 = R[0][1] * d0 + R[1][1] * d1 + R[2][1] * d2;
    const q2 = R[0][2] * d0 + R[1][2] * d1 + R[2][2] * d2;
    if (Math.abs(q0) > reach[0] || Math.abs(q1) > reach[1] || Math.abs(q2) > reach[2]) continue;
    index.push(i);
    local.push(q0, q1, q2);
  }
  const value = { index: Int32Array.from(index), local: Float64Array.from(local) };
  nearMemo.unshift({ key, value });
  nearMemo.length = Math.min(nearMemo.length, 2);
  return value;
}

function drawViews() {
  const b = selectedBox();
  const box = b && shownBox(b);
  for (const canvas of document.querySelectorAll("#views canvas")) {
    const w = canvas.clientWidth, h = canvas.clientHeight;
    const ctx = canvas2d(canvas, w, h);
    ctx.fillStyle = "#fafbfc";
    ctx.fillRect(0, 0, w, h);
    if (!box) {
      delete canvas.dataset.scale;
      continue;
    }
    const v = VIEWS[canvas.dataset.view];
    // During a drag the view keeps the frame it started with, so the handle stays under
    // the pointer.
    const frame = drag.view === canvas && drag.frame ? drag.frame : viewFrame(canvas, box);
    canvas.dataset.scale = String(frame.s);
    canvas.dataset.cx = String(frame.cx);
    canvas.dataset.cy = String(frame.cy);
    const half = halfExtents(box);
    if (S.cloud) {
      const near = nearPoints(frame, half);
      const c = S.cloud.colours;
      for (let n = 0; n < near.index.length; n++) {
        const i = near.index[n];
        const [x, y] = toScreen(frame, v, near.local[3 * n + v.a], near.local[3 * n + v.b]);
        ctx.fillStyle = `rgb(${c[3 * i]},${c[3 * i + 1]},${c[3 * i + 2]})`;
        ctx.fillRect(x - 1, y - 1, 2, 2);
      }
    }
    const offset = matTVec(frame.R, sub(box.center_cam, frame.center));
    const a0 = offset[v.a], b0 = offset[v.b];
    const [x1, y1] = toScreen(frame, v, a0 - half[v.a], b0 - half[v.b]);
    const [x2, y2] = toScreen(frame, v, a0 + half[v.a], b0 + half[v.b]);
    ctx.strokeStyle = "#f0a020";
    ctx.lineWidth = 2;
    ctx.strokeRect(Math.min(x1, x2), Math.min(y1, y2), Math.abs(x2 - x1), Math.abs(y2 - y1));
    // The front (+x) side, where the view shows x: the box's heading.
    if (v.a === 0) {
      const [fx1, fy1] = toScreen(frame, v, a0 + half[0], b0 - half[v.b]);
      const [fx2, fy2] = toScreen(frame, v, a0 + half[0], b0 + half[v.b]);
      ctx.strokeStyle = "#ff5252";
      ctx.lineWidth = 3;
      ctx.beginPath();
      ctx.moveTo(fx1, fy1);
      ctx.lineTo(fx2, fy2);
      ctx.stroke();
      ctx.fillStyle = "#ff5252";
      ctx.font = "11px sans-serif";
      ctx.fillText("front", Math.max(fx1, fx2) + 4, (fy1 + fy2) / 2 + 4);
    }
    ctx.fillStyle = "#f0a020";
    for (const [ka, kb] of handleSigns()) {
      const [x, y] = toScreen(frame, v, a0 + ka * half[v.a], b0 + kb * half[v.b]);
      if (ka === 0 && kb === 0) {
        ctx.beginPath();
        ctx.arc(x, y, 5, 0, 2 * Math.PI);
        ctx.fill();
      } else {
        ctx.fillRect(x - 4, y - 4, 8, 8);
      }
    }
  }
}

function handleSigns() {
  const out = [];
  for (const ka of [-1, 0, 1]) for (const kb of [-1, 0, 1]) out.push([ka, kb]);
  return out;
}

function pointerDown(e) {
  const canvas = e.currentTarget;
  const b = selectedBox();
  if (!b || !b.box || S.readOnly) return;
  const v = VIEWS[canvas.dataset.view];
  const frame = viewFrame(canvas, b.box);
  const half = halfExtents(b.box);
  const r = canvas.getBoundingClientRect();
  const x = e.clientX - r.left, y = e.clientY - r.top;
  let best = null;
  for (const [ka, kb] of handleSigns()) {
    const [hx, hy] = toScreen(frame, v, ka * half[v.a], kb * half[v.b]);
    const d = Math.hypot(hx - x, hy - y);
    if (d <= HANDLE_PX && (!best || d < best.d)) best = { ka, kb, d };
  }
  if (!best) return;
  canvas.setPointerCapture(e.pointerId);
  Object.assign(drag, { view: canvas, ka: best.ka, kb: best.kb, x0: e.clientX, y0: e.clientY, start: copyBox(b.box), frame });
  e.preventDefault();
}

function dragged(e) {
  const v = VIEWS[drag.view.dataset.view];
  const s = drag.frame.s;
  const da = (e.clientX - drag.x0) / s;
  const db = (v.down ? e.clientY - drag.y0 : drag.y0 - e.clientY) / s;
  const half = halfExtents(drag.start);
  const shift = [0, 0, 0];
  if (drag.ka === 0 && drag.kb === 0) {
    shift[v.a] = da;
    shift[v.b] = db;
    return reshaped(drag.start, half, shift);
  }
  // A corner or an edge: the opposite side stays where it is.
  if (drag.ka !== 0) {
    half[v.a] += (drag.ka * da) / 2;
    shift[v.a] = da / 2;
  }
  if (drag.kb !== 0) {
    half[v.b] += (drag.kb * db) / 2;
    shift[v.b] = db / 2;
  }
  return reshaped(drag.start, half, shift);
}

function pointerMove(e) {
  if (!drag.view) return;
  S.draft = dragged(e);
  draw();
}

function pointerUp(e) {
  if (!drag.view) return;
  const moved = e.clientX !== drag.x0 || e.clientY !== drag.y0;
  const box = dragged(e);
  drag.view = null;
  drag.frame = null;
  S.draft = null;
  if (moved) edit(box);
  else draw();
}

for (const canvas of document.querySelectorAll("#views canvas")) {
  canvas.addEventListener("pointerdown", pointerDown);
  canvas.addEventListener("pointermove", pointerMove);
  canvas.addEventListener("pointerup", pointerUp);
  canvas.addEventListener("pointercancel", pointerUp);
}

// ---- panel 4: the source image with every box projected ---------------------------------

function drawImage() {
  const canvas = $("image");
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  canvas.width = Math.round(w * dpr);
  canvas.height = Math.round(h * dpr);
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.fillStyle = "#fff";
  ctx.fillRect(0, 0, w, h);
  if (!S.picture || !S.image || !S.cloud) return;
  const k = S.cloud.k;
  const fit = Math.min(w / S.picture.width, h / S.picture.height);
  const ox = (w - fit * S.picture.width) / 2, oy = (h - fit * S.picture.height) / 2;
  ctx.drawImage(S.picture, ox, oy, fit * S.picture.width, fit * S.picture.height);
  const project = (p) => [ox + fit * ((k[0][0] * p[0] + k[0][1] * p[1] + k[0][2] * p[2]) / p[2]),
    oy + fit * ((k[1][1] * p[1] + k[1][2] * p[2]) / p[2])];
  const order = S.image.boxes.slice().sort((a, b) => (a.annotation_id === S.selected) - (b.annotation_id === S.selected));
  // Boxes are drawn inside the picture only; each box's screen rectangle is kept for clicks.
  ctx.save();
  ctx.beginPath();
  ctx.rect(ox, oy, fit * S.picture.width, fit * S.picture.height);
  ctx.clip();
  S.onImage = [];
  for (const b of order) {
    const box = shownBox(b);
    if (!box) continue;
    const c = corners(box);
    const selected = b.annotation_id === S.selected;
    const colour = b.status === "rejected" ? "#888" : selected ? "#f0a020" : "#29b6f6";
    ctx.strokeStyle = colour;
    ctx.lineWidth = selected ? 2.5 : 1.5;
    ctx.setLineDash(b.status === "rejected" ? [4, 4] : []);
    ctx.beginPath();
    const seen = [];
    for (const [i, j] of EDGES) {
      if (c[i][2] < 0.05 || c[j][2] < 0.05) continue;
      const [x1, y1] = project(c[i]), [x2, y2] = project(c[j]);
      ctx.moveTo(x1, y1);
      ctx.lineTo(x2, y2);
      seen.push([x1, y1], [x2, y2]);
    }
    ctx.stroke();
    // The front face, shaded: which way the box faces.
    if (FRONT.every((i) => c[i][2] >= 0.05)) {
      ctx.fillStyle = "rgba(255, 82, 82, 0.25)";
      ctx.beginPath();
      FRONT.forEach((i, n) => (n ? ctx.lineTo : ctx.moveTo).apply(ctx, project(c[i])));
      ctx.closePath();
      ctx.fill();
    }
    if (seen.length) {
      const xs = seen.map((p) => p[0]), ys = seen.map((p) => p[1]);
      const rect = [Math.min(...xs), Math.min(...ys), Math.max(...xs), Math.max(...ys)];
      S.onImage.push({ id: b.annotation_id, rect });
      // The label at the box's top left, kept inside the picture.
      const text = `${b.category_name}${b.status === "pseudo" ? "" : " · " + b.status}`;
      ctx.font = "11px sans-serif";
      const tw = ctx.measureText(text).width;
      const lx = Math.min(Math.max(rect[0], ox), ox + fit * S.picture.width - tw - 4);
      const ly = Math.max(rect[1], oy + 13);
      ctx.fillStyle = "rgba(0, 0, 0, 0.55)";
      ctx.fillRect(lx, ly - 12, tw + 4, 14);
      ctx.fillStyle = colour;
      ctx.fillText(text, lx + 2, ly - 1);
    }
  }
  ctx.restore();
  ctx.setLineDash([]);
  body.dataset.onImage = JSON.stringify(S.onImage);
}

// A click on the image selects the smallest box whose drawn rectangle holds it.
$("image").addEventListener("click", (e) => {
  const r = $("image").getBoundingClientRect();
  const x = e.clientX - r.left, y = e.clientY - r.top;
  const area = (q) => (q[2] - q[0]) * (q[3] - q[1]);
  const hit = (S.onImage || []).filter((o) => x >= o.rect[0] && x <= o.rect[2] && y >= o.rect[1] && y <= o.rect[3])
    .sort((p, q) => area(p.rect) - area(q.rect))[0];
  if (hit) select(hit.id);
});

// ---- panel 3: attributes, the box list, the buttons -------------------------------------

const FIELDS = ["cx", "cy", "cz", "w", "h", "l", "yaw", "pitch", "roll"];

function drawSide() {
  const list = $("boxes");
  list.textContent = "";
  $("image-id").textContent = S.image ? String(S.image.image_id) : "–";
  $("discarded").textContent = S.image && S.image.discarded ? "discarded: " + S.image.discarded.replace("_", " ") : "";
  for (const b of S.image ? S.image.boxes : []) {
    const li = document.createElement("li");
    li.dataset.annotation = String(b.annotation_id);
    li.classList.toggle("selected", b.annotation_id === S.selected);
    li.classList.toggle("rejected", b.status === "rejected");
    const name = document.createElement("span");
    name.className = "name";
    name.textContent = `${b.annotation_id} ${b.category_name}`;
    const st = document.createElement("span");
    st.className = "st";
    st.textContent = `${b.unsure ? "unsure · " : ""}${b.status}${b.score != null ? " · " + b.score.toFixed(2) : ""}${b.box ? "" : " · no box"}`;
    li.classList.toggle("unsure", Boolean(b.unsure));
    li.append(name, st);
    li.addEventListener("click", () => select(b.annotation_id));
    list.appendChild(li);
  }
  const b = selectedBox();
  const box = b && shownBox(b);
  $("box-id").textContent = b ? String(b.annotation_id) : "–";
  $("box-status").textContent = b ? b.status + (b.reason ? ` (${b.reason})` : "") : "";
  const values = box ? [...box.center_cam, ...box.dimensions, ...euler(box.R_cam).map((r) => (r * 180) / Math.PI)] : [];
  FIELDS.forEach((f, i) => {
    const input = document.querySelector(`[data-f="${f}"]`);
    if (document.activeElement !== input) input.value = box ? values[i].toFixed(i < 6 ? 3 : 1) : "";
    input.disabled = !box || S.readOnly;
  });
  const holding = Boolean(S.image && S.lease && !S.readOnly);
  // A discarded image's boxes stay as they are (the store refuses changes) until restored.
  const editable = holding && !S.image.discarded;
  for (const id of ["accept", "fit", "flip", "reject"]) $(id).disabled = !editable || !box;
  $("unsure").disabled = !editable || !b;
  $("unsure").textContent = b && b.unsure ? "Sure again" : "Unsure";
  $("add").disabled = !editable || !b || Boolean(b.box) || Boolean(b.pseudo);
  $("undo").disabled = !holding || !S.image.can_undo;
  $("redo").disabled = !holding || !S.image.can_redo;
  $("discard").disabled = !holding || Boolean(S.image.discarded);
  $("restore").disabled = !holding || !S.image.discarded;
  $("prev-image").disabled = (S.back === null ? S.history.length : S.back) === 0;
  $("reopen").disabled = !S.readOnly || !S.image;
  $("submit").textContent = holding ? "Submit & next" : "Next image";
  body.dataset.selected = S.selected == null ? "" : String(S.selected);
}

// One field changed: only its quantity changes; the other eight keep the stored box's
// full precision (the fields show them rounded).
function fieldChanged(event) {
  const b = selectedBox();
  if (!b || !b.box) return;
  const i = FIELDS.indexOf(event.target.dataset.f);
  const value = Number(event.target.value);
  if (i < 0 || event.target.value.trim() === "" || !Number.isFinite(value) || (i >= 3 && i < 6 && value <= 0)) {
    banner("every field must be a number, and sizes positive");
    return draw();
  }
  const box = { center_cam: [...b.box.center_cam], dimensions: [...b.box.dimensions], R_cam: b.box.R_cam };
  if (i < 3) box.center_cam[i] = value;
  else if (i < 6) box.dimensions[i - 3] = value;
  else {
    const angles = euler(b.box.R_cam);
    angles[i - 6] = (value * Math.PI) / 180;
    box.R_cam = fromEuler(...angles);
  }
  edit(box);
}
for (const f of FIELDS) document.querySelector(`[data-f="${f}"]`).addEventListener("change", fieldChanged);

// A reject's reason and note are for the box they were chosen for.
function clearReject() {
  $("reject-reason").selectedIndex = 0;
  $("reject-text").value = "";
}

function select(annotationId) {
  if (annotationId !== S.selected) clearReject();
  S.selected = annotationId;
  if (S.seen) S.seen.add(annotationId);
  draw();
  scene3d.viewBox();
}

function cycle(step) {
  if (!S.image || S.image.boxes.length === 0) return;
  const ids = S.image.boxes.map((b) => b.annotation_id);
  const i = ids.indexOf(S.selected);
  select(ids[(i + step + ids.length) % ids.length]);
}

function accept() {
  const b = selectedBox();
  if (b && b.box) send({ action: "accept", annotation_id: b.annotation_id });
}
function reject() {
  const b = selectedBox();
  if (!b || !b.box) return;
  const text = $("reject-text").value.trim();
  const change = { action: "reject", annotation_id: b.annotation_id, reason: $("reject-reason").value };
  if (text) change.text = text;
  clearReject();
  send(change);
}
// `u`: the box is flagged as one the annotator is unsure of (or not any more).
function flagUnsure() {
  const b = selectedBox();
  if (b) send({ action: "flag", annotation_id: b.annotation_id, unsure: !b.unsure });
}
function fit() {
  const b = selectedBox();
  if (b && b.box) send({ action: "fit", annotation_id: b.annotation_id });
}
// A box for an annotation without one: the coordinator's start (its COCO box at the depth
// of the scene's points inside its mask), then edited as any box.
async function addBox() {
  const b = selectedBox();
  if (!b || b.box || b.pseudo || !S.image) return;
  const id = b.annotation_id;
  const box = await apiJson(`/v1/datasets/${S.dataset}/review/images/${S.image.image_id}/boxes/${id}/start`);
  send({ action: "add", annotation_id: id, box }, box);
}

$("accept").addEventListener("click", accept);
$("reject").addEventListener("click", reject);
$("fit").addEventListener("click", fit);
$("unsure").addEventListener("click", flagUnsure);
$("flip").addEventListener("click", () => selectedBox() && selectedBox().box && edit(flipHeading(selectedBox().box)));
$("reset-view").addEventListener("click", () => scene3d.viewBox());
$("add").addEventListener("click", () => addBox().catch(failed));
$("point-size").addEventListener("input", () => scene3d.restyle());
$("depth-colour").addEventListener("change", () => scene3d.restyle());
$("undo").addEventListener("click", () => send({ action: "undo" }));
$("redo").addEventListener("click", () => send({ action: "redo" }));
$("discard").addEventListener("click", () => send({ action: "discard", reason: $("discard-reason").value }));
$("restore").addEventListener("click", () => send({ action: "restore" }));
$("submit").addEventListener("click", () => submitAndNext().catch(failed));
$("prev-image").addEventListener("click", () => previousImage().catch(failed));
$("reopen").addEventListener("click", () => reopen().catch(failed));

// ---- keys ------------------------------------------------------------------------------

const MOVES = { KeyA: [0, -1], KeyD: [0, 1], KeyR: [1, -1], KeyF: [1, 1], KeyS: [2, -1], KeyW: [2, 1] };
const SIZES = { BracketLeft: [0, -1], BracketRight: [0, 1], Comma: [1, -1], Period: [1, 1], Semicolon: [2, -1], Quote: [2, 1] };

window.addEventListener("keydown", (e) => {
  const t = e.target;
  if (t instanceof HTMLInputElement || t instanceof HTMLSelectElement || t instanceof HTMLTextAreaElement) return;
  const b = selectedBox();
  const box = b && b.box;
  const factor = e.altKey ? 0.1 : e.shiftKey ? 5 : 1;
  const ctrl = e.ctrlKey || e.metaKey;
  let handled = true;
  if (ctrl && (e.code === "KeyY" || (e.code === "KeyZ" && e.shiftKey))) send({ action: "redo" });
  else if (ctrl && e.code === "KeyZ") send({ action: "undo" });
  else if (ctrl) handled = false;
  else if (MOVES[e.code] && box) edit(nudge(box, MOVES[e.code][0], MOVES[e.code][1] * STEP_M * factor));
  else if (SIZES[e.code] && box) edit(resize(box, SIZES[e.code][0], SIZES[e.code][1] * STEP_M * factor));
  else if (e.code === "KeyZ" && box) edit(rotateAboutUp(box, STEP_RAD * factor));
  else if (e.code === "KeyC" && box) edit(rotateAboutUp(box, -STEP_RAD * factor));
  else if (e.code === "KeyH" && box) edit(flipHeading(box));
  else if (e.code === "Tab") cycle(e.shiftKey ? -1 : 1);
  else if (e.code === "Enter") accept();
  else if (e.code === "KeyX") reject();
  else if (e.code === "KeyG") fit();
  else if (e.code === "KeyU") flagUnsure();
  else if (e.code === "KeyB") addBox().catch(failed);
  else if (e.code === "Digit0") scene3d.viewBox();
  else if (e.code === "KeyN") submitAndNext().catch(failed);
  else if (e.code === "KeyP") previousImage().catch(failed);
  else if (e.code === "KeyO") reopen().catch(failed);
  else handled = false;
  if (handled) e.preventDefault();
});

// ---- start -----------------------------------------------------------------------------

function draw() {
  drawSide();
  drawImage();
  drawViews();
  scene3d.setBoxes(S.image);
}

// After an answer that changed no geometry on screen: statuses and colours only.
function drawAnswered() {
  drawSide();
  drawImage();
  scene3d.setBoxes(S.image);
}

function failed(e) {
  setStatus(e.message, true);
  body.dataset.ready = "error";
}

new ResizeObserver(() => draw()).observe(document.querySelector("main"));
$("token-form").addEventListener("submit", (e) => {
  e.preventDefault();
  localStorage.setItem(TOKEN_KEY, $("token").value);
  $("token-form").classList.remove("shown");
  start().catch(failed);
});
$("who").addEventListener("submit", (e) => {
  e.preventDefault();
  start().catch(failed);
});
const params = new URLSearchParams(location.search);
$("dataset").value = params.get("dataset") || "";
$("annotator").value = params.get("annotator") || localStorage.getItem(ANNOTATOR_KEY) || "";
$("order").value = params.get("order") || "score";
S.wanted = Number(params.get("image")) || null;
body.dataset.webgl = String(scene3d.available());
if ($("dataset").value && $("annotator").value) start().catch(failed);
else setStatus("give a dataset id and your name, then Start");
draw();
