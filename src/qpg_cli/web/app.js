// qpg serve's page: send a recording (and its transcript) to POST /v1/match, then play the
// gestures in step with the speech. The server computes the joint positions per frame (its own
// forward kinematics, ?view=1), so this file only projects points and draws lines on a canvas
// (the stick figure). The motion is also fetched as VRM Animation (POST /v1/retarget), which
// avatar.js plays on a VRM avatar (the other view), and, when a character BVH is chosen, as a
// BVH on that character. window.qpg exposes the player's state (frame drawn, a checksum of the
// drawn pose, the view shown) for tests.
"use strict";

(function () {
  const $ = (id) => document.getElementById(id);
  const state = {
    status: "idle", // idle | matching | ready | error
    frame: -1, // frame of the motion last drawn
    pose: "", // checksum of the points last drawn (changes when the drawn pose does)
    draws: 0,
    error: "",
    trace: null, // the trace of the motion shown (what "download trace" saves)
    bvh: "", // the BVH of the motion shown (what "download BVH" saves)
    vrma: null, // its VRM Animation (an ArrayBuffer), once fetched; avatar.js plays it
    take: 0, // counts the motions shown: a reply for an older one is dropped
    view: "stick", // stick | avatar
    viewChosen: false, // the user pressed a view button: avatar.js then leaves the view alone
    avatar: null, // avatar.js's state, once it runs
  };
  window.qpg = state;

  let recorded = null; // a File from the microphone, used when no file is chosen
  let motion = null; // {fps, frames, parents, upperBody, sides, pos: Float32Array, words, ...}
  let yaw = 0; // orbit of the left view, radians (0: facing the character)
  let pitch = 0.12;
  let urls = [];
  let scrubbing = false; // the time slider is being dragged: it sets the clock, not the reverse

  // ---------------------------------------------------------------------- errors and status
  function showError(message, { fatal = true } = {}) {
    // fatal: the match failed; otherwise a part of the result (VRMA, the character) did
    if (fatal) state.status = "error";
    state.error = message;
    $("error").textContent = message;
    $("error").hidden = false;
    if (fatal) $("status").textContent = "";
  }

  function clearError() {
    state.error = "";
    $("error").hidden = true;
    $("error").textContent = "";
  }

  async function errorOf(response) {
    // the server's errors are {"error": "error: ..."}: one line, as qpg match prints it
    const text = await response.text();
    try {
      const body = JSON.parse(text);
      if (body && typeof body.error === "string") return body.error;
    } catch (_) {
      // not JSON: a proxy's page, say; show its status
    }
    return `error: the server answered ${response.status} ${response.statusText}`;
  }

  // ---------------------------------------------------------------------- database line
  fetch("/v1/info")
    .then((r) => (r.ok ? r.json() : null))
    .then((info) => {
      if (!info) return;
      const train = info.splits && info.splits.train;
      const hours = train ? `${train.hours.toFixed(2)} h of training motion` : "";
      $("db").textContent = `database ${info.database} (${info.preset} preset, ${hours})`;
      // the speakers whose takes can be searched alone (qpg match --speaker)
      for (const s of info.speakers || []) {
        const option = document.createElement("option");
        option.value = String(s.speaker);
        option.textContent = `speaker ${s.speaker} (${s.hours.toFixed(2)} h)`;
        $("speaker").appendChild(option);
      }
    })
    .catch(() => {});

  // ---------------------------------------------------------------------- microphone
  // Recorded as raw samples and written as 16-bit PCM WAV, which every server reads (a
  // browser's MediaRecorder gives WebM, which libsndfile does not).
  let recorder = null;

  async function startRecording() {
    if (!navigator.mediaDevices || !navigator.mediaDevices.getUserMedia) {
      showError("error: this browser gives the page no microphone (use a file instead)");
      return;
    }
    let stream;
    try {
      stream = await navigator.mediaDevices.getUserMedia({ audio: true });
    } catch (exc) {
      showError(`error: the microphone cannot be opened (${exc.message || exc.name})`);
      return;
    }
    const context = new AudioContext();
    const source = context.createMediaStreamSource(stream);
    const node = context.createScriptProcessor(4096, 1, 1);
    const chunks = [];
    node.onaudioprocess = (event) => {
      chunks.push(new Float32Array(event.inputBuffer.getChannelData(0)));
    };
    source.connect(node);
    node.connect(context.destination);
    recorder = { stream, context, node, source, chunks, started: performance.now() };
    $("record").textContent = "Stop";
    $("record").classList.add("recording");
    $("recorded").textContent = "recording…";
  }

  function stopRecording() {
    const { stream, context, node, source, chunks } = recorder;
    recorder = null;
    source.disconnect();
    node.disconnect();
    stream.getTracks().forEach((t) => t.stop());
    const rate = context.sampleRate;
    context.close();
    const samples = chunks.reduce((n, c) => n + c.length, 0);
    recorded = new File([wavBytes(chunks, samples, rate)], "recording.wav", { type: "audio/wav" });
    $("speech").value = "";
    $("record").textContent = "Record";
    $("record").classList.remove("recording");
    $("recorded").textContent = `recording.wav, ${(samples / rate).toFixed(1)} s`;
  }

  function wavBytes(chunks, samples, rate) {
    const buffer = new ArrayBuffer(44 + 2 * samples);
    const v = new DataView(buffer);
    const text = (at, s) => [...s].forEach((ch, i) => v.setUint8(at + i, ch.charCodeAt(0)));
    text(0, "RIFF");
    v.setUint32(4, 36 + 2 * samples, true);
    text(8, "WAVE");
    text(12, "fmt ");
    v.setUint32(16, 16, true);
    v.setUint16(20, 1, true); // PCM
    v.setUint16(22, 1, true); // mono
    v.setUint32(24, rate, true);
    v.setUint32(28, 2 * rate, true);
    v.setUint16(32, 2, true);
    v.setUint16(34, 16, true);
    text(36, "data");
    v.setUint32(40, 2 * samples, true);
    let at = 44;
    for (const chunk of chunks) {
      for (const x of chunk) {
        const s = Math.max(-1, Math.min(1, x));
        v.setInt16(at, Math.round(s < 0 ? s * 32768 : s * 32767), true);
        at += 2;
      }
    }
    return buffer;
  }

  $("record").addEventListener("click", () => (recorder ? stopRecording() : startRecording()));
  $("speech").addEventListener("change", () => {
    if ($("speech").files.length) {
      recorded = null;
      $("recorded").textContent = "";
    }
  });

  // ---------------------------------------------------------------------- generate
  $("form").addEventListener("submit", async (event) => {
    event.preventDefault();
    clearError();
    const speech = $("speech").files[0] || recorded;
    const character = $("character").files[0] || null;
    if (!speech) {
      showError("error: no speech recording (choose a file or record one)");
      return;
    }
    const form = new FormData();
    form.append("speech", speech, speech.name);
    const transcriptFile = $("transcript-file").files[0];
    if (transcriptFile) form.append("transcript", transcriptFile, transcriptFile.name);
    else if ($("transcript-text").value.trim()) {
      form.append("transcript", $("transcript-text").value);
    }
    form.append("seed", $("seed").value || "0");
    form.append("fps", $("fps").value || "60");
    if ($("speaker").value) form.append("speaker", $("speaker").value);
    for (const flag of ["no_audio", "no_text", "no_phase"]) {
      if ($(flag).checked) form.append(flag, "1");
    }
    state.status = "matching";
    $("generate").disabled = true;
    $("status").textContent = "matching…";
    const started = performance.now();
    try {
      const response = await fetch("/v1/match?trace=1&view=1", { method: "POST", body: form });
      if (!response.ok) {
        showError(await errorOf(response));
        return;
      }
      const result = await response.json();
      load(result, speech, character);
      const seconds = ((performance.now() - started) / 1000).toFixed(1);
      $("status").textContent = `${motion.frames} frames at ${motion.fps} fps in ${seconds} s`;
      state.status = "ready";
    } catch (exc) {
      showError(`error: the server cannot be reached (${exc.message || exc})`);
    } finally {
      $("generate").disabled = false;
    }
  });

  // ---------------------------------------------------------------------- the motion
  function load(result, speech, character) {
    const view = result.view;
    const raw = atob(view.positions);
    const bytes = new DataView(new ArrayBuffer(raw.length));
    for (let i = 0; i < raw.length; i++) bytes.setUint8(i, raw.charCodeAt(i));
    const pos = new Float32Array(raw.length / 2);
    for (let i = 0; i < pos.length; i++) pos[i] = bytes.getInt16(2 * i, true) / 10; // mm -> cm
    const joints = view.joints.length;
    const upper = new Set(view.upper_body);
    const side = (name) => (name.startsWith("Right") ? -1 : name.startsWith("Left") ? 1 : 0);
    const sides = view.joints.map(side);
    // Centre and scale from the whole take, so the figure does not jump around the canvas.
    const lo = [Infinity, Infinity, Infinity];
    const hi = [-Infinity, -Infinity, -Infinity];
    for (let i = 0; i < pos.length; i += 3) {
      for (let k = 0; k < 3; k++) {
        lo[k] = Math.min(lo[k], pos[i + k]);
        hi[k] = Math.max(hi[k], pos[i + k]);
      }
    }
    const centre = [0, 1, 2].map((k) => (lo[k] + hi[k]) / 2);
    const extent = Math.max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2], 1);
    motion = {
      fps: view.fps,
      frames: view.frames,
      joints,
      parents: view.parents,
      upper,
      sides,
      head: view.joints.indexOf("Head"),
      pos,
      centre,
      extent,
      words: view.words,
      duration: view.frames / view.fps,
    };
    urls.forEach((u) => URL.revokeObjectURL(u));
    const stem = speech.name.replace(/\.[^.]*$/, "") || "speech";
    state.take += 1;
    state.bvh = result.bvh;
    state.vrma = null;
    document.dispatchEvent(new CustomEvent("qpg:vrma")); // the avatar at rest until it comes
    const bvhUrl = URL.createObjectURL(new Blob([result.bvh], { type: "text/plain" }));
    const traceText = JSON.stringify(result.trace, null, 1) + "\n";
    const traceUrl = URL.createObjectURL(new Blob([traceText], { type: "application/json" }));
    const audioUrl = URL.createObjectURL(speech);
    urls = [bvhUrl, traceUrl, audioUrl];
    state.trace = result.trace;
    $("download-bvh").href = bvhUrl;
    $("download-bvh").download = `${stem}.bvh`;
    $("download-trace").href = traceUrl;
    $("download-trace").download = `${stem}.json`;
    $("audio").src = audioUrl;
    $("player").hidden = false;
    state.frame = -1;
    draw(true);
    fetchVrma(state.take, stem);
    fetchCharacter(state.take, stem, character);
  }

  // ---------------------------------------------------------------------- VRMA, the character
  async function retarget(fields) {
    // POST /v1/retarget: qpg retarget on the server; the file, or the error's line
    const form = new FormData();
    for (const [name, value] of Object.entries(fields)) {
      if (value instanceof Blob) form.append(name, value, value.name || `${name}.bvh`);
      else form.append(name, value);
    }
    const response = await fetch("/v1/retarget", { method: "POST", body: form });
    if (!response.ok) throw new Error(await errorOf(response));
    return response.arrayBuffer();
  }

  function motionFile(stem) {
    return new File([state.bvh], `${stem}.bvh`, { type: "text/plain" });
  }

  async function fetchVrma(take, stem) {
    const link = $("download-vrma");
    link.hidden = true;
    let bytes;
    try {
      bytes = await retarget({ motion: motionFile(stem), format: "vrma" });
    } catch (exc) {
      if (take !== state.take) return;
      showError(exc.message || String(exc), { fatal: false });
      document.dispatchEvent(new CustomEvent("qpg:vrma"));
      return;
    }
    if (take !== state.take) return; // a newer motion is shown
    state.vrma = bytes;
    const url = URL.createObjectURL(new Blob([bytes], { type: "model/gltf-binary" }));
    urls.push(url);
    link.href = url;
    link.download = `${stem}.vrma`;
    link.hidden = false;
    document.dispatchEvent(new CustomEvent("qpg:vrma"));
  }

  async function fetchCharacter(take, stem, character) {
    const link = $("download-character");
    link.hidden = true;
    if (!character) return;
    let bytes;
    try {
      bytes = await retarget({ motion: motionFile(stem), target: character, format: "bvh" });
    } catch (exc) {
      if (take === state.take) showError(exc.message || String(exc), { fatal: false });
      return;
    }
    if (take !== state.take) return;
    const url = URL.createObjectURL(new Blob([bytes], { type: "text/plain" }));
    urls.push(url);
    const name = character.name.replace(/\.[^.]*$/, "") || "character";
    link.href = url;
    link.download = `${stem}-on-${name}.bvh`;
    link.textContent = `download BVH on ${character.name}`;
    link.hidden = false;
  }

  // ---------------------------------------------------------------------- the two views
  function showView(view) {
    state.view = view;
    const avatar = view === "avatar";
    $("avatar-panel").hidden = !avatar;
    $("view").hidden = avatar;
    $("help-avatar").hidden = !avatar;
    $("help-stick").hidden = avatar;
    $("show-avatar").setAttribute("aria-pressed", String(avatar));
    $("show-stick").setAttribute("aria-pressed", String(!avatar));
    if (!avatar) draw(true);
  }

  $("show-avatar").addEventListener("click", () => {
    state.viewChosen = true;
    showView("avatar");
  });
  $("show-stick").addEventListener("click", () => {
    state.viewChosen = true;
    showView("stick");
  });
  // avatar.js (a module, run before the load event) did not run: a browser without import maps
  window.addEventListener("load", () => {
    if (!state.avatar) {
      $("avatar-status").textContent =
        "this browser cannot run the avatar view (its modules did not load)";
    }
  });
  // avatar.js says when its avatar is ready (shown by default), or that it cannot draw one
  document.addEventListener("qpg:avatar", (event) => {
    const ok = event.detail && event.detail.ok;
    $("show-avatar").disabled = !ok;
    if (ok && !state.viewChosen) showView("avatar");
    if (!ok && state.view === "avatar") showView("stick");
  });

  // ---------------------------------------------------------------------- drawing
  const canvas = $("view");
  const ctx = canvas.getContext("2d");
  const COLOURS = { "-1": "#c0392b", 0: "#34495e", 1: "#2471a3" };
  const THIN = { "-1": "#e2a9a2", 0: "#aab4bd", 1: "#a4c3dd" };

  function project(m, frame, angle, tilt, box) {
    // Orthographic view about the vertical axis (angle) and a small tilt; y up, screen y down.
    const [cx, cy, cz] = m.centre;
    const scale = (0.9 * box.h) / m.extent;
    const cosA = Math.cos(angle);
    const sinA = Math.sin(angle);
    const cosT = Math.cos(tilt);
    const sinT = Math.sin(tilt);
    const out = new Float32Array(2 * m.joints);
    const base = 3 * m.joints * frame;
    for (let j = 0; j < m.joints; j++) {
      const x = m.pos[base + 3 * j] - cx;
      const y = m.pos[base + 3 * j + 1] - cy;
      const z = m.pos[base + 3 * j + 2] - cz;
      const u = x * cosA + z * sinA; // the character faces +z: angle 0 looks at its face
      const d = -x * sinA + z * cosA;
      const w = y * cosT - d * sinT;
      out[2 * j] = box.x + box.w / 2 + scale * u;
      out[2 * j + 1] = box.y + box.h / 2 - scale * w;
    }
    return out;
  }

  function drawFigure(m, pts) {
    for (const strong of [false, true]) {
      for (let j = 0; j < m.joints; j++) {
        const p = m.parents[j];
        if (p < 0) continue;
        const isStrong = m.upper.has(j) && (m.upper.has(p) || m.parents[p] < 0);
        if (isStrong !== strong) continue;
        ctx.strokeStyle = (strong ? COLOURS : THIN)[m.sides[j]];
        ctx.lineWidth = strong ? 4 : 1.5;
        ctx.beginPath();
        ctx.moveTo(pts[2 * p], pts[2 * p + 1]);
        ctx.lineTo(pts[2 * j], pts[2 * j + 1]);
        ctx.stroke();
      }
    }
    if (m.head >= 0) {
      ctx.fillStyle = COLOURS[0];
      ctx.beginPath();
      ctx.arc(pts[2 * m.head], pts[2 * m.head + 1], 7, 0, 2 * Math.PI);
      ctx.fill();
    }
  }

  function checksum(points) {
    let h = 0;
    for (let i = 0; i < points.length; i++) h = (h * 31 + Math.round(points[i] * 10)) | 0;
    return (h >>> 0).toString(16);
  }

  function draw(force) {
    if (!motion) return;
    const t = $("audio").currentTime || 0;
    const frame = Math.min(motion.frames - 1, Math.max(0, Math.floor(t * motion.fps)));
    updateClock(t);
    if (!force && frame === state.frame) return;
    const half = canvas.width / 2;
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    ctx.fillStyle = "#5b6670";
    ctx.font = "13px system-ui, sans-serif";
    ctx.fillText("orbit", 10, 18);
    ctx.fillText("side", half + 10, 18);
    ctx.strokeStyle = "#e4e8eb";
    ctx.beginPath();
    ctx.moveTo(half, 0);
    ctx.lineTo(half, canvas.height);
    ctx.stroke();
    const h = canvas.height;
    const left = project(motion, frame, yaw, pitch, { x: 0, y: 0, w: half, h });
    const right = project(motion, frame, Math.PI / 2, 0, { x: half, y: 0, w: half, h });
    drawFigure(motion, left);
    drawFigure(motion, right);
    state.frame = frame;
    state.pose = checksum(left);
    state.draws += 1;
    canvas.dataset.frame = String(frame);
  }

  function updateClock(t) {
    $("clock").textContent = `${t.toFixed(2)} s`;
    if (!scrubbing && motion) $("scrub").value = String(Math.round((1000 * t) / motion.duration));
    const word = motion ? motion.words.find((w) => w[0] <= t && t < w[1]) : null;
    const text = word ? word[2] : "\u00a0";
    if ($("word").textContent !== text) $("word").textContent = text;
  }

  function tick() {
    draw(false);
    requestAnimationFrame(tick);
  }
  requestAnimationFrame(tick);

  // ---------------------------------------------------------------------- controls
  const audio = $("audio");
  $("play").addEventListener("click", () => {
    if (audio.paused) {
      audio.play().catch((exc) => showError(`error: the speech cannot be played (${exc.message})`));
    } else {
      audio.pause();
    }
  });
  audio.addEventListener("play", () => ($("play").textContent = "Pause"));
  audio.addEventListener("pause", () => ($("play").textContent = "Play"));
  audio.addEventListener("ended", () => ($("play").textContent = "Play"));
  $("replay").addEventListener("click", () => {
    audio.currentTime = 0;
    audio.play().catch((exc) => showError(`error: the speech cannot be played (${exc.message})`));
  });
  $("scrub").addEventListener("input", () => {
    if (!motion) return;
    scrubbing = true;
    audio.currentTime = (Number($("scrub").value) / 1000) * motion.duration;
  });
  $("scrub").addEventListener("change", () => (scrubbing = false));

  let drag = null;
  canvas.addEventListener("pointerdown", (e) => {
    drag = { x: e.clientX, y: e.clientY, yaw, pitch };
    canvas.setPointerCapture(e.pointerId);
  });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    yaw = drag.yaw + (e.clientX - drag.x) * 0.01;
    pitch = Math.max(-1.4, Math.min(1.4, drag.pitch + (e.clientY - drag.y) * 0.01));
    draw(true);
  });
  canvas.addEventListener("pointerup", () => (drag = null));
  canvas.addEventListener("dblclick", () => {
    yaw = 0;
    pitch = 0.12;
    draw(true);
  });
})();
