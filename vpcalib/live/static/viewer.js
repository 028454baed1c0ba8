// vpcalib viewer: the hand (21 landmarks, neck frame, mm) over the fretboard, from the live
// WebSocket feed (/ws) or a frames file (/frames.json); which one is in /config.json.
import * as THREE from 'three';

const EDGES = [[0, 1], [1, 2], [2, 3], [3, 4], [0, 5], [5, 6], [6, 7], [7, 8], [5, 9], [9, 10], [10, 11],
  [11, 12], [9, 13], [13, 14], [14, 15], [15, 16], [13, 17], [0, 17], [17, 18], [18, 19], [19, 20]];
const HISTORY = 1200;  // live frames kept for scrubbing

const state = { frames: [], fps: 60, playing: true, index: 0, live: false, received: 0, rendered: 0,
                chord: null, connected: false, t0: null };
window.vpcalibViewer = state;  // read by the browser test

const el = (id) => document.getElementById(id);
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(1);
el('view').appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x1d1f24);
// neck frame: x along the neck, y across the strings, z out of the board
const camera = new THREE.PerspectiveCamera(40, 1, 1, 5000);
camera.up.set(0, 1, 0);
scene.add(new THREE.AmbientLight(0xffffff, 0.6));
const sun = new THREE.DirectionalLight(0xffffff, 1.6);
sun.position.set(-200, -300, 600);
scene.add(sun);

function resize() {
  const w = window.innerWidth, h = window.innerHeight;
  renderer.setSize(w, h);
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
}
window.addEventListener('resize', resize);
resize();

function buildNeck(neck) {
  const L = neck.scale_length_mm, n = neck.n_frets;
  const fx = (k) => L * (1 - Math.pow(2, -k / 12));
  const xEnd = fx(n);
  const hw = (x) => 0.5 * (neck.width_nut_mm + (x / xEnd) * (neck.width_body_mm - neck.width_nut_mm));
  const shape = new THREE.Shape();
  shape.moveTo(0, -hw(0)); shape.lineTo(xEnd, -hw(xEnd)); shape.lineTo(xEnd, hw(xEnd)); shape.lineTo(0, hw(0));
  const board = new THREE.Mesh(new THREE.ShapeGeometry(shape),
    new THREE.MeshStandardMaterial({ color: 0x5a3a22, side: THREE.DoubleSide }));
  board.position.z = -1;
  scene.add(board);
  const fretMat = new THREE.LineBasicMaterial({ color: 0xd8d8d8 });
  for (let k = 0; k <= n; k++) {
    const x = fx(k);
    const g = new THREE.BufferGeometry().setFromPoints([new THREE.Vector3(x, -hw(x), 0), new THREE.Vector3(x, hw(x), 0)]);
    scene.add(new THREE.Line(g, fretMat));
  }
  const strMat = new THREE.LineBasicMaterial({ color: 0xf0e0a0 });
  for (let s = 0; s < 6; s++) {
    const y = (x) => (s / 5 - 0.5) * (neck.nut_spacing_mm + (x / L) * (neck.saddle_spacing_mm - neck.nut_spacing_mm));
    const g = new THREE.BufferGeometry().setFromPoints([new THREE.Vector3(0, y(0), 0.5), new THREE.Vector3(xEnd, y(xEnd), 0.5)]);
    scene.add(new THREE.Line(g, strMat));
  }
}

const joints = [], bones = [];
const jointGeo = new THREE.SphereGeometry(4.5, 16, 12);
const boneGeo = new THREE.CylinderGeometry(3.2, 3.2, 1, 12);
const jointMat = new THREE.MeshStandardMaterial({ color: 0xffc9a0 });
const boneMat = new THREE.MeshStandardMaterial({ color: 0xe8a57c });
for (let i = 0; i < 21; i++) { const m = new THREE.Mesh(jointGeo, jointMat); joints.push(m); scene.add(m); }
for (let e = 0; e < EDGES.length; e++) { const m = new THREE.Mesh(boneGeo, boneMat); bones.push(m); scene.add(m); }
const Y = new THREE.Vector3(0, 1, 0);
let framed = false;

function showFrame(f) {
  const p = f.landmarks_mm.map((q) => new THREE.Vector3(q[0], q[1], q[2]));
  p.forEach((v, i) => joints[i].position.copy(v));
  EDGES.forEach(([i, j], k) => {
    const d = new THREE.Vector3().subVectors(p[j], p[i]);
    const len = d.length();
    bones[k].position.copy(p[i]).addScaledVector(d, 0.5);
    bones[k].scale.set(1, Math.max(len, 1e-3), 1);
    bones[k].quaternion.setFromUnitVectors(Y, d.normalize());
  });
  if (!framed) {  // look at the hand from above the board, once
    const c = new THREE.Vector3();
    p.forEach((v) => c.add(v));
    c.multiplyScalar(1 / p.length);
    camera.position.set(c.x - 40, c.y - 190, c.z + 250);
    camera.lookAt(c);
    framed = true;
  }
  el('chord').textContent = f.chord;
  state.chord = f.chord;
  el('time').textContent = (f.t - (state.t0 ?? 0)).toFixed(2) + ' s';
}

function render() {
  renderer.render(scene, camera);
  state.rendered += 1;
}

function loop(now) {
  if (state.frames.length) {
    if (state.playing) {
      if (state.live) {
        state.index = state.frames.length - 1;
      } else {
        if (state.start === undefined) state.start = now - state.index * 1000 / state.fps;
        state.index = Math.floor((now - state.start) * state.fps / 1000) % state.frames.length;
      }
      el('scrub').max = String(state.frames.length - 1);
      el('scrub').value = String(state.index);
    }
    showFrame(state.frames[Math.min(state.index, state.frames.length - 1)]);
  }
  render();
  requestAnimationFrame(loop);
}

el('play').addEventListener('click', () => {
  state.playing = !state.playing;
  state.start = undefined;
  el('play').textContent = state.playing ? 'pause' : 'play';
});
el('scrub').addEventListener('input', (e) => {
  state.playing = false;
  el('play').textContent = 'play';
  state.index = Number(e.target.value);
});

async function main() {
  const cfg = await (await fetch('/config.json')).json();
  if (cfg.neck) buildNeck(cfg.neck);
  if (cfg.frames) {
    const doc = await (await fetch(cfg.frames)).json();
    state.fps = doc.fps;
    state.frames = doc.frames;
    state.t0 = 0;
    state.received = doc.frames.length;
    el('status').textContent = `${doc.frames.length} frames, ${doc.fps} fps`;
  } else if (cfg.ws) {
    state.live = true;
    const ws = new WebSocket(cfg.ws.startsWith('ws') ? cfg.ws : `ws://${location.host}${cfg.ws}`);
    ws.onopen = () => { state.connected = true; el('status').textContent = 'live: connected'; };
    ws.onclose = () => { state.connected = false; el('status').textContent = 'live: disconnected'; };
    ws.onmessage = (ev) => {
      const m = JSON.parse(ev.data);
      if (m.type === 'hello') { state.fps = m.fps; if (!cfg.neck && m.neck) buildNeck(m.neck); return; }
      if (m.type !== 'frame') return;
      if (state.t0 === null) state.t0 = m.t;
      state.received += 1;
      state.frames.push(m);
      if (state.frames.length > HISTORY) state.frames.shift();
    };
  }
  requestAnimationFrame(loop);
}
main();
