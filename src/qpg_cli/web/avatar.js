// qpg serve's page, the avatar view: the motion as VRM Animation (app.js fetches it from
// POST /v1/retarget) played with three.js, @pixiv/three-vrm and @pixiv/three-vrm-animation
// (vendored in the package, /static/vendor) on a VRM avatar: the default one qpg generates
// (GET /v1/avatar.vrm) or one the user drops in. The avatar follows the speech's clock, as
// the stick figure does. window.qpg.avatar exposes its state and its bones for tests.
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { VRMLoaderPlugin, VRMUtils } from "@pixiv/three-vrm";
import { VRMAnimationLoaderPlugin, createVRMAnimationClip } from "@pixiv/three-vrm-animation";

const $ = (id) => document.getElementById(id);
const page = window.qpg; // app.js, a classic script, has run before this module
const state = {
  status: "loading", // loading | ready | error: the avatar
  name: "", // the avatar shown: "default" or the dropped file's name
  animation: "none", // none | ready | error: the motion on it
  time: -1, // the speech time of the pose last drawn, s
  renders: 0,
  error: "",
  pose: () => pose(),
  pixels: () => pixels(),
};
page.avatar = state;

const canvas = $("avatar-view");
const audio = $("audio");
const vrmLoader = new GLTFLoader();
vrmLoader.register((parser) => new VRMLoaderPlugin(parser));
const vrmaLoader = new GLTFLoader();
vrmaLoader.register((parser) => new VRMAnimationLoaderPlugin(parser));

let renderer = null;
const scene = new THREE.Scene();
scene.background = new THREE.Color(0xffffff);
const camera = new THREE.PerspectiveCamera(28, canvas.width / canvas.height, 0.05, 100);
const target = new THREE.Vector3(0, 1, 0);
let distance = 4;
let yaw = 0; // orbit about the avatar, radians (0: facing it)
let pitch = 0.08;
let vrm = null;
let vrmAnimation = null;
let mixer = null;
let clip = null;
let dirty = true; // the camera or the avatar changed: draw even if the time did not

function status(text) {
  $("avatar-status").textContent = text;
}

function shown() {
  return state.name === "default" ? "the default avatar (made by qpg)" : state.name;
}

function fail(message) {
  state.error = message;
  status(message);
}

function setup() {
  try {
    renderer = new THREE.WebGLRenderer({ canvas, antialias: true });
  } catch (exc) {
    state.status = "error";
    fail(`the avatar cannot be drawn: this browser gives the page no WebGL (${exc.message})`);
    document.dispatchEvent(new CustomEvent("qpg:avatar", { detail: { ok: false } }));
    return false;
  }
  renderer.setPixelRatio(1);
  renderer.setSize(canvas.width, canvas.height, false);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x8a8f96, 1.6));
  const key = new THREE.DirectionalLight(0xffffff, 2.2);
  key.position.set(1.2, 2.5, 2.0);
  scene.add(key);
  const floor = new THREE.Mesh(
    new THREE.CircleGeometry(0.9, 48),
    new THREE.MeshStandardMaterial({ color: 0xe4e8eb, roughness: 1 }),
  );
  floor.rotation.x = -Math.PI / 2;
  scene.add(floor);
  return true;
}

// ------------------------------------------------------------------------ the avatar
async function loadAvatar(buffer, name) {
  const gltf = await vrmLoader.parseAsync(buffer, "");
  const loaded = gltf.userData.vrm;
  if (!loaded) throw new Error(`${name}: is not a VRM avatar (no VRMC_vrm or VRM extension)`);
  VRMUtils.rotateVRM0(loaded); // a VRM 0.x avatar faces -Z: turn it to face +Z as 1.0 does
  loaded.scene.traverse((o) => (o.frustumCulled = false));
  if (vrm) {
    scene.remove(vrm.scene);
    VRMUtils.deepDispose(vrm.scene);
  }
  vrm = loaded;
  scene.add(vrm.scene);
  frame();
  state.name = name;
  state.status = "ready";
  state.error = "";
  applyAnimation();
  status(vrmAnimation ? `playing on ${shown()}` : `${shown()}: waiting for a motion`);
  document.dispatchEvent(new CustomEvent("qpg:avatar", { detail: { ok: true } }));
}

function frame() {
  // the camera's target and distance from the avatar's size at rest
  vrm.scene.updateMatrixWorld(true);
  const box = new THREE.Box3();
  vrm.scene.traverse((o) => {
    if (o.isMesh) {
      o.geometry.computeBoundingBox();
      box.union(o.geometry.boundingBox.clone().applyMatrix4(o.matrixWorld));
    }
  });
  if (box.isEmpty()) box.set(new THREE.Vector3(-0.9, 0, -0.2), new THREE.Vector3(0.9, 1.7, 0.2));
  const size = box.getSize(new THREE.Vector3());
  box.getCenter(target);
  // room above the head for a raised hand
  const bottom = box.min.y - 0.03 * size.y;
  const top = box.max.y + 0.25 * size.y;
  target.y = (bottom + top) / 2;
  const fov = THREE.MathUtils.degToRad(camera.fov);
  const fit = Math.max(top - bottom, size.x / camera.aspect);
  distance = fit / 2 / Math.tan(fov / 2) + size.z / 2;
  dirty = true;
}

// ------------------------------------------------------------------------ the motion
let loading = 0; // counts the motions given: a parse finished late for an older one is dropped

async function loadAnimation() {
  const mine = ++loading;
  vrmAnimation = null;
  applyAnimation(); // the avatar at rest until the new motion is ready
  if (!page.vrma) return;
  let parsed;
  try {
    const gltf = await vrmaLoader.parseAsync(page.vrma.slice(0), "");
    parsed = (gltf.userData.vrmAnimations || [])[0];
    if (!parsed) throw new Error("the VRMA file holds no VRM animation");
  } catch (exc) {
    if (mine !== loading) return;
    state.animation = "error";
    fail(`the motion cannot be played on the avatar (${exc.message || exc})`);
    return;
  }
  if (mine !== loading) return;
  vrmAnimation = parsed;
  applyAnimation();
}

function applyAnimation() {
  if (mixer) mixer.stopAllAction();
  mixer = null;
  clip = null;
  state.animation = "none";
  dirty = true;
  if (vrm) vrm.humanoid.resetNormalizedPose();
  if (!vrm || !vrmAnimation) return;
  clip = createVRMAnimationClip(vrmAnimation, vrm);
  mixer = new THREE.AnimationMixer(vrm.scene);
  mixer.clipAction(clip).play();
  state.animation = "ready";
  status(`playing on ${shown()}`);
  dirty = true;
}

document.addEventListener("qpg:vrma", () => loadAnimation());

// ------------------------------------------------------------------------ drawing
function tick() {
  requestAnimationFrame(tick);
  render();
}

function render() {
  if (!renderer || !vrm) return;
  const t = audio.currentTime || 0;
  if (!dirty && t === state.time) return;
  if (mixer) {
    // the pose at the speech's time; held at the last key after the motion's end
    mixer.setTime(Math.min(Math.max(t, 0), Math.max(clip.duration - 1e-6, 0)));
  }
  vrm.update(0); // the normalized bones onto the avatar's own
  camera.position.set(
    target.x + distance * Math.sin(yaw) * Math.cos(pitch),
    target.y + distance * Math.sin(pitch),
    target.z + distance * Math.cos(yaw) * Math.cos(pitch),
  );
  camera.lookAt(target);
  renderer.render(scene, camera);
  state.time = t;
  state.renders += 1;
  dirty = false;
}

function pixels() {
  // the avatar view drawn now: the share of its pixels that are not background, and a checksum
  if (!renderer || !vrm) return null;
  dirty = true;
  render();
  const gl = renderer.getContext();
  const w = gl.drawingBufferWidth;
  const h = gl.drawingBufferHeight;
  const data = new Uint8Array(4 * w * h);
  gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, data);
  let drawn = 0;
  let sum = 0;
  for (let i = 0; i < data.length; i += 4) {
    if (data[i] < 250 || data[i + 1] < 250 || data[i + 2] < 250) drawn += 1;
    sum = (sum * 31 + data[i] + 7 * data[i + 1] + 13 * data[i + 2]) | 0;
  }
  return { drawn: drawn / (w * h), checksum: (sum >>> 0).toString(16) };
}

function pose() {
  // the normalized bones' local rotations (what a VRM animation sets) and the avatar's own
  const out = { time: state.time, normalized: {}, raw: {} };
  if (!vrm) return out;
  for (const name of Object.keys(vrm.humanoid.humanBones)) {
    const normalized = vrm.humanoid.getNormalizedBoneNode(name);
    const raw = vrm.humanoid.getRawBoneNode(name);
    if (normalized) out.normalized[name] = normalized.quaternion.toArray();
    if (raw) out.raw[name] = raw.quaternion.toArray();
  }
  return out;
}

// ------------------------------------------------------------------------ the user's avatar
async function useFile(file) {
  if (!/\.vrm$/i.test(file.name)) {
    fail(`${file.name}: is not a VRM file (.vrm): drop a VRM avatar here`);
    return;
  }
  status(`loading ${file.name}…`);
  try {
    await loadAvatar(await file.arrayBuffer(), file.name);
  } catch (exc) {
    fail(`${file.name}: cannot be loaded as a VRM avatar (${exc.message || exc})`);
  }
}

$("avatar-file").addEventListener("change", () => {
  const file = $("avatar-file").files[0];
  if (file) useFile(file);
});
const panel = $("avatar-panel");
panel.addEventListener("dragover", (e) => {
  e.preventDefault();
  panel.classList.add("dropping");
});
panel.addEventListener("dragleave", () => panel.classList.remove("dropping"));
panel.addEventListener("drop", (e) => {
  e.preventDefault();
  panel.classList.remove("dropping");
  const file = e.dataTransfer.files[0];
  if (file) useFile(file);
});

let drag = null;
canvas.addEventListener("pointerdown", (e) => {
  drag = { x: e.clientX, y: e.clientY, yaw, pitch };
  canvas.setPointerCapture(e.pointerId);
});
canvas.addEventListener("pointermove", (e) => {
  if (!drag) return;
  yaw = drag.yaw - (e.clientX - drag.x) * 0.01;
  pitch = Math.max(-1.2, Math.min(1.2, drag.pitch + (e.clientY - drag.y) * 0.01));
  dirty = true;
});
canvas.addEventListener("pointerup", () => (drag = null));
canvas.addEventListener("dblclick", () => {
  yaw = 0;
  pitch = 0.08;
  dirty = true;
});

// ------------------------------------------------------------------------ start
if (setup()) {
  status("loading the avatar…");
  requestAnimationFrame(tick);
  fetch("/v1/avatar.vrm")
    .then(async (response) => {
      if (!response.ok) {
        const body = await response.json().catch(() => null);
        throw new Error(body && body.error ? body.error : `the server answered ${response.status}`);
      }
      const buffer = await response.arrayBuffer();
      if (state.status === "ready") return; // the user's avatar came first: keep it
      return loadAvatar(buffer, "default");
    })
    .catch((exc) => {
      if (state.status === "ready") return; // the user's avatar came first
      state.status = "error";
      fail(`the default avatar cannot be loaded: ${exc.message || exc}`);
      document.dispatchEvent(new CustomEvent("qpg:avatar", { detail: { ok: false } }));
    });
  if (page.vrma) loadAnimation(); // a motion fetched before this module ran
}
