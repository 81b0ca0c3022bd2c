// The pmg studio: edit a request (text, frame count, keyframes), stream its stages
// from POST v1/generate over SSE, play the motion on a stick figure, download it.
// Served by the pmg binary itself (server/src/api/studio.rs); three.js comes from the
// npm package pinned in package.json, embedded at build time. No build step: this is
// a plain ES module, `three` resolves through the page's import map.

import * as THREE from 'three';
import { OrbitControls } from './OrbitControls.js';
import { TransformControls } from './TransformControls.js';

// --- skeleton (HumanML3D order, models/pmg/motion.py) -----------------------------

const JOINT_NAMES = [
  'pelvis', 'left_hip', 'right_hip', 'spine1', 'left_knee', 'right_knee', 'spine2',
  'left_ankle', 'right_ankle', 'spine3', 'left_foot', 'right_foot', 'neck',
  'left_collar', 'right_collar', 'head', 'left_shoulder', 'right_shoulder',
  'left_elbow', 'right_elbow', 'left_wrist', 'right_wrist',
];
const KINEMATIC_CHAIN = [
  [0, 2, 5, 8, 11], [0, 1, 4, 7, 10], [0, 3, 6, 9, 12, 15], [9, 14, 17, 19, 21], [9, 13, 16, 18, 20],
];
const J = JOINT_NAMES.length;
const PARENTS = new Array(J).fill(-1);
for (const chain of KINEMATIC_CHAIN) for (let i = 1; i < chain.length; i++) PARENTS[chain[i]] = chain[i - 1];
const CHILDREN = JOINT_NAMES.map((_, j) => PARENTS.flatMap((p, c) => (p === j ? [c] : [])));
const LEFT = new Set(JOINT_NAMES.flatMap((n, j) => (n.startsWith('left_') ? [j] : [])));
const FACE = { rHip: 2, lHip: 1, rShoulder: 17, lShoulder: 16 };

// Stage colours (stage k uses STAGE_COLORS[k - 1]); given frames (keyframes) are white.
const STAGE_COLORS = ['#ff8a4c', '#ffd23f', '#58d68d', '#3fc1ff', '#9b7bff', '#ff5fa2', '#c6f03c', '#f0a0ff'];
const GIVEN_COLOR = '#ffffff';
const KEYFRAME_COLOR = '#ff6bd5';
const UNKNOWN_COLOR = '#3a404c';

const $ = (id) => document.getElementById(id);

// --- small helpers -----------------------------------------------------------------

const round4 = (v) => Math.round(v * 1e4) / 1e4;
const clamp = (v, lo, hi) => Math.min(hi, Math.max(lo, v));
const deg = (r) => (r * 180) / Math.PI;
const rad = (d) => (d * Math.PI) / 180;

/** The heading (radians) of a pose: 0 facing +Z, pi/2 facing +X (pmg.motion.facing_direction). */
function headingOf(joints) {
  const a = [0, 2].map((c) => joints[FACE.rHip][c] - joints[FACE.lHip][c] + joints[FACE.rShoulder][c] - joints[FACE.lShoulder][c]);
  // forward = up x across = (across.z, 0, -across.x)
  return Math.atan2(a[1], -a[0]);
}

/** Turns a point about +Y by `h` radians (+Z goes to (sin h, 0, cos h)). */
function turn([x, y, z], h) {
  const c = Math.cos(h), s = Math.sin(h);
  return [x * c + z * s, y, -x * s + z * c];
}

/** A pose in world space as (canonical pose at the origin facing +Z, x, z, heading). */
function decompose(joints) {
  const h = headingOf(joints);
  const [x0, , z0] = joints[0];
  const base = joints.map(([x, y, z]) => turn([x - x0, y, z - z0], -h));
  return { base, x: x0, z: z0, heading: deg(h) };
}

function place(kf) {
  const h = rad(kf.heading);
  return kf.base.map((p) => {
    const [x, y, z] = turn(p, h);
    return [x + kf.x, y, z + kf.z];
  });
}

function download(name, data, type) {
  const url = URL.createObjectURL(data instanceof Blob ? data : new Blob([data], { type }));
  const a = document.createElement('a');
  a.href = url;
  a.download = name;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10_000);
}

function base64Bytes(text) {
  const bin = atob(text);
  const out = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out;
}

// --- state -------------------------------------------------------------------------

const state = {
  model: null, // GET v1/model
  poses: [], // training poses (studio/poses.json)
  keyframes: [], // {id, frame, name, base: [22][3] at the origin facing +Z, x, z, heading (deg), original}
  selected: null, // id of the keyframe being edited
  joint: 0, // the joint the gizmo edits
  nextId: 1,
  result: null, // {frames, stages, samples: [{poses: [frames] pose|null, stageOf: Int8Array}], response}
  sample: 0,
  frame: 0,
  playing: false,
  streaming: null, // AbortController of the running request
  lastRequest: null, // the body that made `result`
  events: [], // the events of the last stream: {event, sample, stage, stages, frames, at (ms)}
  dirty: true,
};

const apiKey = () => $('apikey').value.trim();
const authHeaders = () => (apiKey() ? { Authorization: `Bearer ${apiKey()}` } : {});
const frameCount = () => Math.max(1, parseInt($('frames').value, 10) || 1);

async function errorText(response) {
  let body = null;
  try {
    body = await response.json();
  } catch {
    /* not JSON */
  }
  const what = body && body.error ? body.error : response.statusText;
  const kind = body && body.type ? ` ${body.type}` : '';
  const field = body && body.field ? ` (field ${body.field})` : '';
  if (response.status === 401) {
    showKeyMessage(`401 unauthorized: ${what}.\nEnter this server's API key above and press Connect.`);
  }
  return `${response.status}${kind}${field}: ${what}`;
}

function showKeyMessage(text, ok = false) {
  const m = $('key-message');
  m.hidden = !text;
  m.textContent = text || '';
  m.classList.toggle('ok', ok);
}

function showFileMessage(text, ok = false) {
  const m = $('file-message');
  m.hidden = !text;
  m.textContent = text || '';
  m.classList.toggle('ok', ok);
}

function setStatus(kind, text, extra = {}) {
  const s = $('status');
  s.dataset.state = kind;
  for (const [k, v] of Object.entries(extra)) s.dataset[k] = String(v);
  s.textContent = text;
}

// --- scene -------------------------------------------------------------------------

const canvas = $('canvas');
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true });
renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
const scene = new THREE.Scene();
scene.background = new THREE.Color('#1b1f27');
const camera = new THREE.PerspectiveCamera(45, 1, 0.05, 200);
camera.position.set(2.8, 1.9, 4.2);
const orbit = new OrbitControls(camera, canvas);
orbit.target.set(0, 0.9, 0);
orbit.update();
orbit.addEventListener('change', () => (state.dirty = true));

scene.add(new THREE.HemisphereLight('#dfe8ff', '#30343c', 1.6));
const sun = new THREE.DirectionalLight('#ffffff', 1.8);
sun.position.set(3, 6, 4);
scene.add(sun);
const grid = new THREE.GridHelper(20, 40, '#5d6675', '#353b46');
scene.add(grid);
const floor = new THREE.Mesh(
  new THREE.PlaneGeometry(20, 20),
  new THREE.MeshStandardMaterial({ color: '#20252e', roughness: 1 }),
);
floor.rotation.x = -Math.PI / 2;
floor.position.y = -0.002;
scene.add(floor);
// +Z marker: a short arrow at the origin (the facing of an unturned pose)
scene.add(new THREE.ArrowHelper(new THREE.Vector3(0, 0, 1), new THREE.Vector3(0, 0.002, 0), 0.5, '#7d8799', 0.12, 0.07));

const SPHERE = new THREE.SphereGeometry(1, 14, 10);
const CYLINDER = new THREE.CylinderGeometry(1, 1, 1, 10);
const UP = new THREE.Vector3(0, 1, 0);

/** A stick figure: a sphere per joint, a cylinder per bone, a nose showing the facing. */
class Figure {
  constructor(color, { joint = 0.03, bone = 0.018, opacity = 1 } = {}) {
    this.group = new THREE.Group();
    this.material = new THREE.MeshStandardMaterial({ color, roughness: 0.55, transparent: opacity < 1, opacity });
    this.leftMaterial = this.material.clone();
    this.joints = JOINT_NAMES.map((name, j) => {
      const m = new THREE.Mesh(SPHERE, LEFT.has(j) ? this.leftMaterial : this.material);
      m.scale.setScalar(j === 15 ? joint * 2.6 : joint);
      m.userData.joint = j;
      this.group.add(m);
      return m;
    });
    this.bones = PARENTS.map((p, j) => {
      if (p < 0) return null;
      const m = new THREE.Mesh(CYLINDER, LEFT.has(j) ? this.leftMaterial : this.material);
      m.userData.radius = bone;
      this.group.add(m);
      return m;
    });
    this.nose = new THREE.Mesh(new THREE.ConeGeometry(0.025, 0.09, 10), this.material);
    this.group.add(this.nose);
    this.setColor(color);
    scene.add(this.group);
  }

  setColor(color) {
    const c = new THREE.Color(color);
    this.material.color.copy(c);
    // the body's left side a little lighter, so that left and right can be told apart
    this.leftMaterial.color.copy(c).lerp(new THREE.Color('#ffffff'), 0.35);
  }

  setOpacity(o) {
    for (const m of [this.material, this.leftMaterial]) {
      m.opacity = o;
      m.transparent = o < 1;
      m.depthWrite = o >= 1;
    }
  }

  set visible(v) {
    this.group.visible = v;
  }

  setPose(pose) {
    const a = new THREE.Vector3(), b = new THREE.Vector3();
    pose.forEach((p, j) => this.joints[j].position.set(p[0], p[1], p[2]));
    this.bones.forEach((m, j) => {
      if (!m) return;
      a.fromArray(pose[PARENTS[j]]);
      b.fromArray(pose[j]);
      const len = a.distanceTo(b);
      m.position.copy(a).add(b).multiplyScalar(0.5);
      if (len > 1e-6) m.quaternion.setFromUnitVectors(UP, b.clone().sub(a).divideScalar(len));
      const r = m.userData.radius;
      m.scale.set(r, Math.max(len, 1e-6), r);
    });
    const h = headingOf(pose);
    const head = pose[15];
    const fwd = new THREE.Vector3(Math.sin(h), 0, Math.cos(h));
    this.nose.position.set(head[0], head[1], head[2]).addScaledVector(fwd, 0.1);
    this.nose.quaternion.setFromUnitVectors(UP, fwd);
  }
}

const resultFigure = new Figure(STAGE_COLORS[0], { joint: 0.032, bone: 0.02 });
resultFigure.visible = false;
const keyframeFigures = new Map(); // keyframe id -> Figure

// All frames received so far, coloured by stage: the paths of the pelvis, head, wrists and feet.
const TRAIL_JOINTS = [0, 15, 20, 21, 10, 11];
const trailGeometry = new THREE.BufferGeometry();
const trail = new THREE.Points(
  trailGeometry,
  new THREE.PointsMaterial({ size: 0.02, vertexColors: true, transparent: true, opacity: 0.7, depthWrite: false }),
);
scene.add(trail);

// The gizmo of the keyframe editor, on a proxy object at the edited joint.
const proxy = new THREE.Object3D();
scene.add(proxy);
const gizmo = new TransformControls(camera, canvas);
gizmo.setSize(0.7);
gizmo.attach(proxy);
const gizmoHelper = gizmo.getHelper();
scene.add(gizmoHelper);
gizmo.addEventListener('dragging-changed', (e) => {
  orbit.enabled = !e.value;
  if (!e.value) syncProxy();
});
gizmo.addEventListener('change', () => (state.dirty = true));
gizmo.addEventListener('objectChange', () => dragJoint(proxy.position));

function resize() {
  const { clientWidth: w, clientHeight: h } = canvas.parentElement;
  if (!w || !h) return;
  renderer.setSize(w, h, false);
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
  drawTimeline();
  state.dirty = true;
}
new ResizeObserver(resize).observe(canvas.parentElement);

// --- what is shown at a frame ------------------------------------------------------

function currentSample() {
  return state.result ? state.result.samples[state.sample] : null;
}

/** The result's pose at `f` (or the nearest frame received so far) and its stage. */
function resultPose(f) {
  const s = currentSample();
  if (!s || !s.poses.length) return null;
  if (f < s.poses.length && s.poses[f]) return { pose: s.poses[f], stage: s.stageOf[f], exact: true };
  for (let d = 1; d < s.poses.length; d++) {
    for (const g of [f - d, f + d]) {
      if (g >= 0 && g < s.poses.length && s.poses[g]) return { pose: s.poses[g], stage: s.stageOf[g], exact: false };
    }
  }
  return null;
}

const selectedKeyframe = () => state.keyframes.find((k) => k.id === state.selected) || null;

function showFrame() {
  const f = state.frame;
  const r = resultPose(f);
  resultFigure.visible = !!r;
  if (r) {
    resultFigure.setPose(r.pose);
    resultFigure.setColor(r.stage > 0 ? STAGE_COLORS[(r.stage - 1) % STAGE_COLORS.length] : GIVEN_COLOR);
    resultFigure.setOpacity(r.exact ? 1 : 0.35);
  }
  for (const kf of state.keyframes) {
    const fig = keyframeFigures.get(kf.id);
    const here = kf.frame === f;
    const sel = kf.id === state.selected;
    fig.setPose(place(kf));
    fig.setColor(sel ? KEYFRAME_COLOR : '#e9a9dc');
    fig.setOpacity(here ? (r ? 0.6 : 0.95) : sel ? 0.3 : 0.16);
  }
  // the gizmo edits the selected keyframe at its own frame
  const kf = selectedKeyframe();
  const editing = !!kf && kf.frame === f;
  gizmo.enabled = editing;
  gizmoHelper.visible = editing;
  if (editing && !gizmo.dragging) syncProxy();
  if ($('follow').checked && !gizmo.dragging) {
    const p = r ? r.pose[0] : kf ? place(kf)[0] : null;
    if (p) {
      const delta = new THREE.Vector3(p[0] - orbit.target.x, 0, p[2] - orbit.target.z);
      orbit.target.add(delta);
      camera.position.add(delta);
      orbit.update();
    }
  }
  $('scrub').value = String(f);
  $('frame-label').textContent = `${f} / ${frameCount() - 1}`;
  $('add-frame').textContent = String(f);
  drawTimeline();
  state.dirty = true;
}

function seek(f) {
  state.frame = clamp(Math.round(f), 0, frameCount() - 1);
  showFrame();
}

function updateTrail() {
  const s = currentSample();
  const pts = [], cols = [];
  if (s && $('trail').checked) {
    const c = new THREE.Color();
    s.poses.forEach((pose, f) => {
      if (!pose) return;
      c.set(s.stageOf[f] > 0 ? STAGE_COLORS[(s.stageOf[f] - 1) % STAGE_COLORS.length] : GIVEN_COLOR);
      for (const j of TRAIL_JOINTS) {
        const p = pose[j];
        pts.push(p[0], p[1], p[2]);
        cols.push(c.r, c.g, c.b);
      }
    });
  }
  trailGeometry.setAttribute('position', new THREE.Float32BufferAttribute(pts, 3));
  trailGeometry.setAttribute('color', new THREE.Float32BufferAttribute(cols, 3));
  trailGeometry.computeBoundingSphere();
  state.dirty = true;
}

// --- timeline ----------------------------------------------------------------------

const timeline = $('timeline');
const MARKER_ROW = 12;

function frameAtX(x) {
  const n = frameCount();
  return clamp(Math.floor((x / timeline.clientWidth) * n), 0, n - 1);
}

function drawTimeline() {
  const w = timeline.clientWidth, h = timeline.clientHeight;
  if (!w) return;
  const dpr = window.devicePixelRatio || 1;
  if (timeline.width !== Math.round(w * dpr)) {
    timeline.width = Math.round(w * dpr);
    timeline.height = Math.round(h * dpr);
  }
  const g = timeline.getContext('2d');
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.clearRect(0, 0, w, h);
  const n = frameCount();
  const cw = w / n;
  const s = currentSample();
  const given = new Set(state.keyframes.map((k) => k.frame));
  for (let f = 0; f < n; f++) {
    let color = UNKNOWN_COLOR;
    if (s && f < s.poses.length && s.poses[f]) {
      color = s.stageOf[f] > 0 ? STAGE_COLORS[(s.stageOf[f] - 1) % STAGE_COLORS.length] : GIVEN_COLOR;
    } else if (given.has(f)) {
      color = '#6b5a68';
    }
    g.fillStyle = color;
    g.fillRect(f * cw, MARKER_ROW + 2, Math.max(cw - (cw > 3 ? 1 : 0), 1), h - MARKER_ROW - 6);
  }
  for (const kf of state.keyframes) {
    const x = (kf.frame + 0.5) * cw;
    g.fillStyle = kf.frame >= n ? '#ff6b6b' : kf.id === state.selected ? KEYFRAME_COLOR : '#e9a9dc';
    g.beginPath();
    g.moveTo(x, 1);
    g.lineTo(x + 5, MARKER_ROW / 2 + 1);
    g.lineTo(x, MARKER_ROW + 1);
    g.lineTo(x - 5, MARKER_ROW / 2 + 1);
    g.fill();
  }
  const x = (state.frame + 0.5) * cw;
  g.fillStyle = '#ffffff';
  g.fillRect(x - 1, MARKER_ROW, 2, h - MARKER_ROW);
}

let timelineDrag = null; // {id} while a keyframe marker is dragged, {seek: true} while scrubbing
timeline.addEventListener('pointerdown', (e) => {
  const f = frameAtX(e.offsetX);
  const tolerance = Math.max(1, Math.round((8 / timeline.clientWidth) * frameCount()));
  const hit = e.offsetY <= MARKER_ROW + 3
    ? state.keyframes.filter((k) => Math.abs(k.frame - f) <= tolerance).sort((a, b) => Math.abs(a.frame - f) - Math.abs(b.frame - f))[0]
    : null;
  timeline.setPointerCapture(e.pointerId);
  if (hit) {
    timelineDrag = { id: hit.id };
    selectKeyframe(hit.id);
  } else {
    timelineDrag = { seek: true };
    seek(f);
  }
});
timeline.addEventListener('pointermove', (e) => {
  if (!timelineDrag) return;
  const f = frameAtX(e.offsetX);
  if (timelineDrag.seek) return seek(f);
  const kf = state.keyframes.find((k) => k.id === timelineDrag.id);
  if (kf && kf.frame !== f && !state.keyframes.some((k) => k !== kf && k.frame === f)) {
    kf.frame = f;
    renderKeyframes();
    seek(f);
  }
});
timeline.addEventListener('pointerup', () => (timelineDrag = null));

// --- keyframes ---------------------------------------------------------------------

function addKeyframe() {
  const source = $('pose-source').value;
  const frame = state.frame;
  let kf;
  if (source === 'result') {
    const r = resultPose(frame);
    if (!r) return;
    kf = { ...decompose(r.pose), name: `result frame ${frame}` };
  } else {
    const pose = state.poses[Number(source)];
    if (!pose) return;
    const d = decompose(pose.joints);
    kf = { base: d.base, x: 0, z: 0, heading: 0, name: pose.name };
  }
  kf.id = state.nextId++;
  kf.frame = frame;
  kf.original = kf.base.map((p) => p.slice());
  // one keyframe per frame: a new one replaces the old
  for (const old of state.keyframes.filter((k) => k.frame === frame)) removeKeyframe(old.id, false);
  state.keyframes.push(kf);
  keyframeFigures.set(kf.id, new Figure(KEYFRAME_COLOR, { joint: 0.03, bone: 0.018, opacity: 0.9 }));
  selectKeyframe(kf.id);
}

function removeKeyframe(id, refresh = true) {
  const fig = keyframeFigures.get(id);
  if (fig) scene.remove(fig.group);
  keyframeFigures.delete(id);
  state.keyframes = state.keyframes.filter((k) => k.id !== id);
  if (state.selected === id) state.selected = null;
  if (refresh) {
    renderKeyframes();
    showFrame();
  }
}

function clearKeyframes() {
  for (const kf of [...state.keyframes]) removeKeyframe(kf.id, false);
}

function selectKeyframe(id) {
  state.selected = id;
  const kf = selectedKeyframe();
  if (kf) state.frame = clamp(kf.frame, 0, frameCount() - 1);
  renderKeyframes();
  showFrame();
}

function renderKeyframes() {
  const list = $('keyframe-list');
  list.replaceChildren();
  const n = frameCount();
  for (const kf of [...state.keyframes].sort((a, b) => a.frame - b.frame)) {
    const li = document.createElement('li');
    li.classList.toggle('selected', kf.id === state.selected);
    li.classList.toggle('bad', kf.frame >= n);
    li.title = kf.frame >= n ? `beyond the last frame (${n - 1})` : 'edit this keyframe';
    const label = document.createElement('span');
    label.textContent = `frame ${kf.frame}: ${kf.name}`;
    const where = document.createElement('span');
    where.className = 'muted small';
    where.textContent = `x ${kf.x.toFixed(2)} z ${kf.z.toFixed(2)} ${Math.round(kf.heading)}°`;
    li.append(label, where);
    li.addEventListener('click', () => selectKeyframe(kf.id === state.selected ? null : kf.id));
    list.append(li);
  }
  const kf = selectedKeyframe();
  $('keyframe-editor').hidden = !kf;
  if (kf) {
    // the field being typed in keeps its text
    const set = (id, v) => document.activeElement !== $(id) && ($(id).value = v);
    set('kf-frame', String(kf.frame));
    set('kf-x', kf.x.toFixed(3));
    set('kf-z', kf.z.toFixed(3));
    set('kf-heading', String(Math.round(kf.heading)));
    set('kf-heading-num', String(Math.round(kf.heading)));
    set('kf-joint', String(state.joint));
  }
  const fromResult = $('pose-source').querySelector('option[value=result]');
  if (fromResult) fromResult.disabled = !state.result;
}

/** Puts the gizmo's proxy on the edited joint (the pelvis: translate in x/z only). */
function syncProxy() {
  const kf = selectedKeyframe();
  if (!kf) return;
  proxy.position.fromArray(place(kf)[state.joint]);
  gizmo.showY = state.joint !== 0;
  state.dirty = true;
}

/** The gizmo moved to `target` (world): move the root, or turn the joint's limb about its parent. */
function dragJoint(target) {
  const kf = selectedKeyframe();
  if (!kf) return;
  const j = state.joint;
  if (j === 0) {
    kf.x = round4(target.x);
    kf.z = round4(target.z);
  } else {
    // into the keyframe's own frame (at the origin, facing +Z)
    const local = turn([target.x - kf.x, target.y, target.z - kf.z], -rad(kf.heading));
    const parent = new THREE.Vector3().fromArray(kf.base[PARENTS[j]]);
    const from = new THREE.Vector3().fromArray(kf.base[j]).sub(parent);
    const to = new THREE.Vector3().fromArray(local).sub(parent);
    if (from.lengthSq() < 1e-12 || to.lengthSq() < 1e-12) return;
    const q = new THREE.Quaternion().setFromUnitVectors(from.normalize(), to.normalize());
    const stack = [j];
    while (stack.length) {
      const d = stack.pop();
      const v = new THREE.Vector3().fromArray(kf.base[d]).sub(parent).applyQuaternion(q).add(parent);
      kf.base[d] = [v.x, v.y, v.z];
      stack.push(...CHILDREN[d]);
    }
  }
  renderKeyframes();
  showFrame();
}

function bindKeyframeEditor() {
  const edit = (fn) => () => {
    const kf = selectedKeyframe();
    if (!kf) return;
    fn(kf);
    renderKeyframes();
    showFrame();
  };
  $('kf-x').addEventListener('input', edit((kf) => (kf.x = parseFloat($('kf-x').value) || 0)));
  $('kf-z').addEventListener('input', edit((kf) => (kf.z = parseFloat($('kf-z').value) || 0)));
  $('kf-heading').addEventListener('input', edit((kf) => (kf.heading = parseFloat($('kf-heading').value) || 0)));
  $('kf-heading-num').addEventListener('input', edit((kf) => (kf.heading = parseFloat($('kf-heading-num').value) || 0)));
  $('kf-frame').addEventListener('change', edit((kf) => {
    const f = Math.max(0, parseInt($('kf-frame').value, 10) || 0);
    if (!state.keyframes.some((k) => k !== kf && k.frame === f)) kf.frame = f;
    state.frame = clamp(kf.frame, 0, frameCount() - 1);
  }));
  $('kf-joint').addEventListener('change', () => {
    state.joint = Number($('kf-joint').value);
    syncProxy();
  });
  $('kf-reset').addEventListener('click', edit((kf) => (kf.base = kf.original.map((p) => p.slice()))));
  $('kf-delete').addEventListener('click', () => state.selected && removeKeyframe(state.selected));
  $('kf-joint').replaceChildren(...JOINT_NAMES.map((n, j) => new Option(j === 0 ? 'pelvis (move the root)' : n.replace('_', ' '), String(j))));

  // clicking a joint of the selected keyframe's figure picks it for the gizmo
  const ray = new THREE.Raycaster();
  let down = null;
  canvas.addEventListener('pointerdown', (e) => (down = [e.clientX, e.clientY]));
  canvas.addEventListener('pointerup', (e) => {
    if (!down || Math.hypot(e.clientX - down[0], e.clientY - down[1]) > 4 || gizmo.dragging) return;
    const kf = selectedKeyframe();
    if (!kf) return;
    const r = canvas.getBoundingClientRect();
    ray.setFromCamera(new THREE.Vector2(((e.clientX - r.left) / r.width) * 2 - 1, -((e.clientY - r.top) / r.height) * 2 + 1), camera);
    const hit = ray.intersectObjects(keyframeFigures.get(kf.id).joints, false)[0];
    if (hit) {
      state.joint = hit.object.userData.joint;
      $('kf-joint').value = String(state.joint);
      syncProxy();
    }
  });
}

// --- the request -------------------------------------------------------------------

function optionalNumber(id, parse = parseFloat) {
  const v = $(id).value.trim();
  return v === '' ? undefined : parse(v, 10);
}

/** The body of POST v1/generate for the editor's fields (what "Save request" writes). */
function buildRequest() {
  const body = { text: $('text').value, frames: frameCount() };
  const keyframes = [...state.keyframes]
    .sort((a, b) => a.frame - b.frame)
    .map((kf) => ({ frame: kf.frame, joints: place(kf).map((p) => p.map(round4)) }));
  if (keyframes.length) body.keyframes = keyframes;
  const fields = {
    stages: optionalNumber('stages', parseInt),
    steps: optionalNumber('steps', parseInt),
    guidance: optionalNumber('guidance'),
    samples: optionalNumber('samples', parseInt),
  };
  for (const [k, v] of Object.entries(fields)) if (v !== undefined && !Number.isNaN(v)) body[k] = v;
  const seed = $('seed').value.trim();
  // seeds are u64: one past 2^53 stays a string of digits, which requestJson writes unquoted
  if (/^\d+$/.test(seed)) body.seed = Number.isSafeInteger(Number(seed)) ? Number(seed) : seed;
  body.foot_lock = $('foot-lock').checked;
  body.self_check = $('self-check').checked;
  body.formats = ['joints'];
  return body;
}

/** JSON text of a request body; a seed kept as a digit string (past 2^53) goes in as a number. */
function requestJson(body, space) {
  if (typeof body.seed !== 'string') return JSON.stringify(body, null, space);
  const mark = `seed-${Math.random()}`;
  return JSON.stringify({ ...body, seed: mark }, null, space).replace(`"${mark}"`, body.seed);
}

/** A random seed that JavaScript numbers hold exactly (< 2^53), so that the BVH and GLB
 * downloads can ask for the same motion again. */
function randomSeed() {
  const [hi, lo] = crypto.getRandomValues(new Uint32Array(2));
  return (hi & 0x1fffff) * 2 ** 32 + lo;
}

/** JSON.parse, keeping a u64 seed past 2^53 exactly (as a digit string). */
function parseKeepingSeed(text) {
  const json = JSON.parse(text);
  const big = /"seed"\s*:\s*(\d{16,})/.exec(text);
  if (big && json && typeof json === 'object' && !Number.isSafeInteger(json.seed)) json.seed = big[1];
  return json;
}

function applyRequest(body) {
  if (typeof body !== 'object' || body === null || Array.isArray(body)) throw new Error('not a JSON object');
  $('text').value = body.text ?? '';
  if (body.frames !== undefined) $('frames').value = String(body.frames);
  for (const k of ['stages', 'steps', 'guidance', 'seed', 'samples']) $(k).value = String(body[k] ?? (k === 'samples' ? '1' : ''));
  $('foot-lock').checked = body.foot_lock !== false;
  $('self-check').checked = body.self_check !== false;
  clearKeyframes();
  for (const given of body.keyframes ?? []) {
    if (!Array.isArray(given.joints) || given.joints.length !== J) throw new Error(`keyframe at frame ${given.frame}: joints must be ${J} [x, y, z] rows`);
    const kf = { ...decompose(given.joints), id: state.nextId++, frame: given.frame, name: 'loaded' };
    kf.original = kf.base.map((p) => p.slice());
    state.keyframes.push(kf);
    keyframeFigures.set(kf.id, new Figure(KEYFRAME_COLOR, { opacity: 0.9 }));
  }
  state.selected = null;
  frameCountChanged();
}

function frameCountChanged() {
  const n = frameCount();
  $('scrub').max = String(n - 1);
  state.frame = clamp(state.frame, 0, n - 1);
  renderKeyframes();
  showFrame();
}

// --- generation (SSE over fetch: EventSource can neither POST nor send a key) -----------

function newResult(frames, samples, stages) {
  return {
    frames,
    stages,
    samples: Array.from({ length: samples }, () => ({ poses: new Array(frames).fill(null), stageOf: new Int8Array(frames) })),
    response: null,
  };
}

function givenFrames(body, sample) {
  for (const kf of body.keyframes ?? []) {
    if (kf.frame < sample.poses.length) {
      sample.poses[kf.frame] = kf.joints;
      sample.stageOf[kf.frame] = 0;
    }
  }
}

function setSampleChoices(count) {
  $('sample-label').hidden = count < 2;
  $('sample').replaceChildren(...Array.from({ length: count }, (_, i) => new Option(String(i + 1), String(i))));
  state.sample = Math.min(state.sample, count - 1);
  $('sample').value = String(state.sample);
}

function setLegend(stages) {
  const items = [['given', GIVEN_COLOR]];
  for (let k = 1; k <= stages; k++) items.push([`stage ${k}`, STAGE_COLORS[(k - 1) % STAGE_COLORS.length]]);
  $('legend').replaceChildren(...items.map(([name, color]) => {
    const s = document.createElement('span');
    s.style.setProperty('--c', color);
    s.textContent = name;
    return s;
  }));
}

async function generate() {
  if (state.streaming) return;
  const body = buildRequest();
  if (body.seed === undefined) body.seed = randomSeed();
  const abort = new AbortController();
  state.streaming = abort;
  $('generate').disabled = true;
  $('stop').disabled = false;
  setStatus('streaming', 'sending the request…', { stage: 0, stages: 0 });
  const samples = body.samples ?? 1;
  let result = null;
  let received = 0;
  state.events = [];
  try {
    const response = await fetch('v1/generate', {
      method: 'POST',
      headers: { 'Content-Type': 'application/json', Accept: 'text/event-stream', ...authHeaders() },
      body: requestJson(body),
      signal: abort.signal,
    });
    if (!response.ok) throw new Error(await errorText(response));
    showKeyMessage('');
    setStatus('streaming', 'waiting for stage 1…');
    const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
    let buffer = '';
    let finished = false;
    while (!finished) {
      const { value, done } = await reader.read();
      if (done) break;
      buffer += value.replace(/\r\n?/g, '\n');
      let cut;
      while (!finished && (cut = buffer.indexOf('\n\n')) >= 0) {
        const block = buffer.slice(0, cut);
        buffer = buffer.slice(cut + 2);
        let event = 'message';
        const data = [];
        for (const line of block.split('\n')) {
          if (line.startsWith('event:')) event = line.slice(6).trim();
          else if (line.startsWith('data:')) data.push(line.slice(5).replace(/^ /, ''));
        }
        if (!data.length) continue; // a keep-alive comment
        const payload = JSON.parse(data.join('\n'));
        if (event === 'stage') {
          if (!result) {
            result = newResult(body.frames, samples, payload.stages);
            result.samples.forEach((s) => givenFrames(body, s));
            state.result = result;
            state.lastRequest = body;
            setSampleChoices(samples);
            setLegend(payload.stages);
            for (const id of ['dl-json', 'dl-bvh', 'dl-glb', 'dl-glb_bones']) $(id).disabled = true;
            if (!state.playing) togglePlay(true);
          }
          const s = result.samples[payload.sample];
          payload.frames.forEach((f, i) => {
            s.poses[f] = payload.joints[i];
            s.stageOf[f] = payload.stage;
          });
          received++;
          state.events.push({ event: 'stage', sample: payload.sample, stage: payload.stage, stages: payload.stages, frames: payload.frames.length, at: performance.now() });
          const of = samples > 1 ? ` (sample ${payload.sample + 1}/${samples})` : '';
          const win = payload.windows > 1 ? `window ${payload.window}/${payload.windows}, ` : '';
          setStatus('streaming', `${win}stage ${payload.stage}/${payload.stages} received${of}: ${payload.frames.length} frames`, {
            stage: payload.stage,
            stages: payload.stages,
            received,
          });
          updateTrail();
          showFrame();
        } else if (event === 'window' && result) {
          // a window of a long motion is final: its frames as the result will have them
          const s = result.samples[payload.sample];
          payload.frames.forEach((f, i) => { s.poses[f] = payload.joints[i]; });
          showFrame();
        } else if (event === 'done') {
          finished = true;
          state.events.push({ event: 'done', frames: payload.frames, at: performance.now() });
          showResponse(payload, body);
          const t = payload.timings;
          setStatus('done', `done: all ${result ? result.stages : t.stage_ms.length} stages received, ${payload.frames} frames, seed ${payload.seed}, ${Math.round(t.total_ms)} ms`, { received });
        } else if (event === 'error') {
          finished = true;
          throw new Error(`${payload.type}${payload.field ? ` (field ${payload.field})` : ''}: ${payload.error}`);
        }
      }
    }
    if (!finished) throw new Error('the stream ended before its done event');
  } catch (e) {
    if (abort.signal.aborted) setStatus('idle', 'stopped');
    else setStatus('error', String(e.message || e));
  } finally {
    state.streaming = null;
    $('generate').disabled = false;
    $('stop').disabled = true;
  }
}

/** Shows a complete response (the done event, or a loaded JSON file). */
function showResponse(response, request) {
  const stages = Math.max(1, ...response.samples.map((s) => s.stages.length));
  const result = newResult(response.frames, response.samples.length, stages);
  result.response = response;
  response.samples.forEach((s, i) => {
    const out = result.samples[i];
    if (!s.joints) return;
    s.joints.forEach((pose, f) => (out.poses[f] = pose));
    for (const st of s.stages) for (const f of st.frames) out.stageOf[f] = st.stage;
  });
  state.result = result;
  state.lastRequest = request;
  $('seed').placeholder = `random (last ${response.seed})`;
  setSampleChoices(response.samples.length);
  setLegend(stages);
  $('dl-json').disabled = false;
  for (const id of ['dl-bvh', 'dl-glb', 'dl-glb_bones']) $(id).disabled = !request;
  renderKeyframes();
  updateTrail();
  showFrame();
}

/** BVH / GLB: the same request (same seed) again, asking the server for that file format. */
async function downloadFormat(format) {
  const { response, request } = { response: state.result?.response, request: state.lastRequest };
  if (!response || !request) return;
  // the request that made the shown motion (its seed included), asking for the file too
  const body = { ...request, formats: ['joints', format] };
  const button = $(`dl-${format}`);
  button.disabled = true;
  showFileMessage(`asking the server for ${format.toUpperCase()}…`, true);
  try {
    const r = await fetch('v1/generate', {
      method: 'POST',
      headers: { 'Content-Type': 'application/json', Accept: 'application/json', ...authHeaders() },
      body: requestJson(body),
    });
    if (!r.ok) throw new Error(await errorText(r));
    const out = await r.json();
    const field = out.samples?.[state.sample]?.[format];
    if (typeof field !== 'string') throw new Error(`the response has no "${format}" field`);
    if (format === 'bvh') download('pmg-motion.bvh', field, 'text/plain');
    else download(format === 'glb' ? 'pmg-motion.glb' : 'pmg-motion-bones.glb', new Blob([base64Bytes(field)], { type: 'model/gltf-binary' }));
    showFileMessage(`saved pmg-motion ${format.toUpperCase()} (sample ${state.sample + 1})`, true);
  } catch (e) {
    showFileMessage(`${format.toUpperCase()}: ${e.message || e}`);
  } finally {
    button.disabled = false;
  }
}

// --- model info, poses -------------------------------------------------------------

async function connect() {
  localStorage.setItem('pmg.apiKey', apiKey());
  $('model-info').textContent = 'connecting…';
  try {
    const r = await fetch('v1/model', { headers: authHeaders() });
    if (!r.ok) throw new Error(await errorText(r));
    const m = await r.json();
    state.model = m;
    const lim = m.limits.frames;
    $('frames').min = String(lim.min);
    $('frames').max = String(lim.max);
    $('frames').value = String(clamp(frameCount(), lim.min, lim.max));
    $('stages').placeholder = `default ${m.defaults.stages}`;
    $('steps').placeholder = `default ${m.defaults.steps}`;
    $('guidance').placeholder = `default ${m.defaults.guidance}`;
    $('samples').max = String(m.limits.samples.max);
    $('model-info').textContent = `${m.model_id} · ${m.motion.fps} fps · ${lim.min}..${lim.max} frames${m.limits.api_key_required ? ' · key required' : ''}`;
    showKeyMessage(m.limits.api_key_required ? 'connected with the API key' : '', true);
    frameCountChanged();
  } catch (e) {
    $('model-info').textContent = `not connected: ${e.message || e}`;
  }
}

async function loadPoses() {
  try {
    const r = await fetch('studio/poses.json');
    if (!r.ok) throw new Error(`${r.status}`);
    state.poses = await r.json();
  } catch (e) {
    state.poses = [];
    showFileMessage(`training poses not loaded: ${e.message || e}`);
  }
  const select = $('pose-source');
  select.replaceChildren(
    ...state.poses.map((p, i) => {
      const o = new Option(`pose: ${p.name}`, String(i));
      o.title = p.source || '';
      return o;
    }),
    new Option('the result, at this frame', 'result'),
  );
  renderKeyframes();
}

// --- playback ----------------------------------------------------------------------

function togglePlay(on = !state.playing) {
  state.playing = on;
  $('play').textContent = on ? '❚❚' : '▶';
  last = performance.now();
  acc = 0;
}

let last = performance.now();
let acc = 0;
function tick(now) {
  requestAnimationFrame(tick);
  if (state.playing) {
    const fps = state.result?.response?.fps ?? state.model?.motion?.fps ?? 20;
    acc += (now - last) / 1000;
    const n = frameCount();
    let step = 0;
    while (acc >= 1 / fps) {
      acc -= 1 / fps;
      step++;
    }
    if (step) {
      let f = state.frame + step;
      if (f >= n) {
        if ($('loop').checked) f %= n;
        else {
          f = n - 1;
          togglePlay(false);
        }
      }
      state.frame = f;
      showFrame();
    }
  }
  last = now;
  if (state.dirty) {
    state.dirty = false;
    renderer.render(scene, camera);
  }
}

// --- wiring ------------------------------------------------------------------------

function bind() {
  $('apikey').value = localStorage.getItem('pmg.apiKey') || '';
  $('connect').addEventListener('click', connect);
  $('apikey').addEventListener('keydown', (e) => e.key === 'Enter' && connect());
  $('frames').addEventListener('input', frameCountChanged);
  $('add-keyframe').addEventListener('click', addKeyframe);
  $('generate').addEventListener('click', generate);
  $('stop').addEventListener('click', () => state.streaming && state.streaming.abort());
  $('play').addEventListener('click', () => togglePlay());
  $('prev').addEventListener('click', () => seek(state.frame - 1));
  $('next').addEventListener('click', () => seek(state.frame + 1));
  $('scrub').addEventListener('input', () => seek(Number($('scrub').value)));
  $('trail').addEventListener('change', updateTrail);
  $('follow').addEventListener('change', showFrame);
  $('sample').addEventListener('change', () => {
    state.sample = Number($('sample').value);
    updateTrail();
    showFrame();
  });
  $('dl-json').addEventListener('click', () => {
    const r = state.result?.response;
    if (r) download('pmg-motion.json', JSON.stringify(r), 'application/json');
  });
  for (const format of ['bvh', 'glb', 'glb_bones']) $(`dl-${format}`).addEventListener('click', () => downloadFormat(format));
  $('save-request').addEventListener('click', () => {
    download('pmg-request.json', `${requestJson(buildRequest(), 1)}\n`, 'application/json');
  });
  $('load-request').addEventListener('click', () => $('load-file').click());
  $('load-file').addEventListener('change', async () => {
    const file = $('load-file').files[0];
    $('load-file').value = '';
    if (!file) return;
    try {
      const json = parseKeepingSeed(await file.text());
      if (Array.isArray(json.samples)) {
        // a response saved with the JSON button: show it
        $('frames').value = String(json.frames);
        frameCountChanged();
        showResponse(json, null);
        showFileMessage(`loaded the motion ${file.name}`, true);
      } else {
        applyRequest(json);
        showFileMessage(`loaded the request ${file.name}`, true);
      }
    } catch (e) {
      showFileMessage(`${file.name}: ${e.message || e}`);
    }
  });
  window.addEventListener('keydown', (e) => {
    if (e.target instanceof HTMLInputElement || e.target instanceof HTMLTextAreaElement || e.target instanceof HTMLSelectElement || e.target instanceof HTMLButtonElement) return;
    if (e.key === ' ') {
      e.preventDefault();
      togglePlay();
    } else if (e.key === 'ArrowLeft') seek(state.frame - 1);
    else if (e.key === 'ArrowRight') seek(state.frame + 1);
    else if (e.key === 'Escape') selectKeyframe(null);
  });
  bindKeyframeEditor();
}

/** For tests and the console: the state, and the figure's box on the canvas (CSS pixels). */
window.studio = {
  state,
  buildRequest,
  seek,
  pause: () => togglePlay(false),
  /** Puts the camera at `position` looking at `target` ([x, y, z] each). */
  view(position, target) {
    camera.position.fromArray(position);
    orbit.target.fromArray(target);
    orbit.update();
    state.dirty = true;
  },
  /** Where a world point [x, y, z] is on the canvas, in CSS pixels from its top left. */
  screenOf(point) {
    const v = new THREE.Vector3().fromArray(point).project(camera);
    return { x: ((v.x + 1) / 2) * canvas.clientWidth, y: ((1 - v.y) / 2) * canvas.clientHeight };
  },
  /** The world position of the edited keyframe's gizmo, or null. */
  gizmoAt: () => (gizmo.enabled ? proxy.position.toArray() : null),
  /** The box around the shown result figure's joints on the canvas (CSS pixels). */
  figureBox() {
    const r = resultPose(state.frame);
    if (!r) return null;
    let [x0, y0, x1, y1] = [Infinity, Infinity, -Infinity, -Infinity];
    for (const p of r.pose) {
      const { x, y } = window.studio.screenOf(p);
      [x0, y0, x1, y1] = [Math.min(x0, x), Math.min(y0, y), Math.max(x1, x), Math.max(y1, y)];
    }
    return { x: x0, y: y0, width: x1 - x0, height: y1 - y0 };
  },
};

bind();
setLegend(0);
resize();
frameCountChanged();
requestAnimationFrame(tick);
loadPoses();
connect();
