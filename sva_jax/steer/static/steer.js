// The steering page: pick a scene, draw a trace on its first frame, run it, watch the rollout.
// Plain JavaScript, no external resources. Trace points are image pixels (x = column, y = row,
// top-left pixel centre at (0, 0)) of the policy's image, as in the evaluator's --traces files.
"use strict";

const VIEW = 384;  // CSS pixels of every panel
const $ = (id) => document.getElementById(id);
const ui = {
  task: $("task"), seed: $("seed"), maxSteps: $("max-steps"), run: $("run"), undo: $("undo"), clear: $("clear"),
  download: $("download"), load: $("load"), draw: $("draw"), predicted: $("predicted"), video: $("video"),
  play: $("play"), scrub: $("scrub"), frameLabel: $("frame-label"), status: $("status"),
  progress: $("progress"), bar: $("progress-bar"), metrics: $("metrics"),
};
const state = {
  info: null, hw: [128, 128], scale: 3, frame: null, ee: null, strokes: [], drawing: null,
  busy: false, video: [], predicted: [], fps: 20, t: 0, playing: false, timer: null, predTimer: null,
};

async function api(path, options) {
  const res = await fetch(path, options);
  let body = null;
  try { body = await res.json(); } catch (e) { /* not JSON */ }
  if (!res.ok) throw new Error((body && body.error) || `${res.status} ${res.statusText}`);
  return body;
}

function setStatus(text, kind) {
  ui.status.textContent = text;
  ui.status.className = kind || "";
}

function setProgress(fraction, busy) {
  ui.bar.style.width = `${Math.round(100 * Math.max(0, Math.min(1, fraction)))}%`;
  ui.progress.classList.toggle("busy", !!busy);
}

function loadImage(src) {
  return new Promise((resolve, reject) => {
    const img = new Image();
    img.onload = () => resolve(img);
    img.onerror = () => reject(new Error("cannot decode an image"));
    img.src = src;
  });
}

function sizeCanvas(canvas, h, w) {
  const s = VIEW / Math.max(h, w);
  canvas.style.width = `${Math.round(w * s)}px`;
  canvas.style.height = `${Math.round(h * s)}px`;
}

// ------------------------------------------------------------------ scene + drawing
async function init() {
  try {
    state.info = await api("/api/info");
  } catch (err) {
    setStatus(`Cannot reach the server: ${err.message}`, "error");
    return;
  }
  const info = state.info;
  state.hw = info.image_size;
  state.scale = Math.max(1, Math.floor(VIEW / Math.max(...state.hw)));
  for (const c of [ui.draw]) {
    c.width = state.hw[1] * state.scale;
    c.height = state.hw[0] * state.scale;
    sizeCanvas(c, ...state.hw);
  }
  const badge = $("policy");
  badge.textContent = `${info.policy}${info.checkpoint_step != null ? ` @ step ${info.checkpoint_step}` : ""} · ${info.suite} · ${state.hw[1]}×${state.hw[0]}`;
  badge.classList.toggle("ignores", !info.uses_trace);
  $("note").textContent = info.note;
  $("predicted-hint").textContent = info.has_video
    ? "What the video model expects the first chunk to look like."
    : (info.model === "expert" ? "The scripted expert has no video model: no predicted frames."
                               : `${info.policy} has no video head: no predicted frames.`);
  if (info.max_steps) ui.maxSteps.placeholder = `≤ ${info.max_steps}`;
  for (const t of info.tasks) {
    const opt = document.createElement("option");
    opt.value = t.name;
    opt.textContent = t.name.replace(/_/g, " ");
    ui.task.appendChild(opt);
  }
  clearPanel(ui.predicted, info.has_video ? "run to see predictions" : "no predicted frames");
  clearPanel(ui.video, "run to see the rollout");
  await loadScene();
}

async function loadScene() {
  const task = ui.task.value;
  const seed = Math.max(0, parseInt(ui.seed.value || "0", 10) || 0);
  const t = state.info.tasks.find((x) => x.name === task);
  $("lang").textContent = t ? `“${t.language}”` : "";
  setStatus(`Rendering ${task} (seed ${seed})…`);
  try {
    const f = await api(`/api/frame?task=${encodeURIComponent(task)}&seed=${seed}`);
    if (ui.task.value !== task) return;  // the user picked another scene meanwhile
    state.frame = await loadImage(f.image);
    state.ee = f.ee;
    setStatus("Draw a trace, then press Run.");
  } catch (err) {
    setStatus(err.message, "error");
  }
  redraw();
}

function tracePoints() {
  return state.strokes.flat();
}

function toImage(ev) {
  const r = ui.draw.getBoundingClientRect();
  const [h, w] = state.hw;
  const x = ((ev.clientX - r.left) / r.width) * w - 0.5;
  const y = ((ev.clientY - r.top) / r.height) * h - 0.5;
  const clamp = (v, n) => Math.max(-0.5, Math.min(n - 0.5, v));
  return [Math.round(clamp(x, w) * 100) / 100, Math.round(clamp(y, h) * 100) / 100];
}

function toCanvas([x, y]) {
  return [(x + 0.5) * state.scale, (y + 0.5) * state.scale];
}

function drawPolyline(ctx, pts, fade) {
  // Red falling from full to half brightness along the trace, as the model's trace image.
  for (let i = 1; i < pts.length; i++) {
    const s = fade ? i / (pts.length - 1) : 0;
    ctx.strokeStyle = `rgb(${Math.round(255 * (1 - 0.5 * s))}, 24, 24)`;
    ctx.beginPath();
    ctx.moveTo(...toCanvas(pts[i - 1]));
    ctx.lineTo(...toCanvas(pts[i]));
    ctx.stroke();
  }
}

function redraw() {
  const ctx = ui.draw.getContext("2d");
  ctx.imageSmoothingEnabled = false;
  ctx.fillStyle = "#20242c";
  ctx.fillRect(0, 0, ui.draw.width, ui.draw.height);
  if (state.frame) ctx.drawImage(state.frame, 0, 0, ui.draw.width, ui.draw.height);
  const lw = Math.max(3, state.scale * 0.9);
  if (state.ee) {
    const [cx, cy] = toCanvas(state.ee);
    ctx.strokeStyle = "#00e5e5";
    ctx.lineWidth = 2.5;
    ctx.beginPath();
    ctx.arc(cx, cy, lw * 2.2, 0, 2 * Math.PI);
    ctx.stroke();
  }
  const pts = tracePoints();
  ctx.lineWidth = lw;
  ctx.lineCap = "round";
  ctx.lineJoin = "round";
  drawPolyline(ctx, pts, true);
  if (pts.length) {
    ctx.fillStyle = "#ff2020";
    const [sx, sy] = toCanvas(pts[0]);
    ctx.beginPath();
    ctx.arc(sx, sy, lw * 1.1, 0, 2 * Math.PI);
    ctx.fill();
  }
  ui.undo.disabled = !state.strokes.length;
  ui.clear.disabled = !state.strokes.length;
  ui.download.disabled = pts.length < 2;
  ui.run.disabled = state.busy || pts.length < 2 || !state.frame;
}

function onPointerDown(ev) {
  if (ev.button !== undefined && ev.button > 0) return;
  ev.preventDefault();
  ui.draw.setPointerCapture(ev.pointerId);
  state.drawing = ev.pointerId;
  state.strokes.push([toImage(ev)]);
  redraw();
}

function onPointerMove(ev) {
  if (state.drawing !== ev.pointerId) return;
  ev.preventDefault();
  const stroke = state.strokes[state.strokes.length - 1];
  const events = ev.getCoalescedEvents ? ev.getCoalescedEvents() : [ev];
  for (const e of (events.length ? events : [ev])) {
    const p = toImage(e);
    const q = stroke[stroke.length - 1];
    if (Math.hypot(p[0] - q[0], p[1] - q[1]) >= 0.5) stroke.push(p);
  }
  redraw();
}

function onPointerUp(ev) {
  if (state.drawing !== ev.pointerId) return;
  state.drawing = null;
  const last = state.strokes[state.strokes.length - 1];
  if (last && last.length < 2 && state.strokes.length === 1) state.strokes.pop();  // a lone click is no trace
  redraw();
}

// ------------------------------------------------------------------ trace files
function traceDocument() {
  return {
    image_size: state.hw,
    traces: [{ task: ui.task.value, seed: Math.max(0, parseInt(ui.seed.value || "0", 10) || 0), points: tracePoints() }],
  };
}

function downloadTrace() {
  const doc = traceDocument();
  const blob = new Blob([JSON.stringify(doc, null, 1)], { type: "application/json" });
  const a = document.createElement("a");
  a.href = URL.createObjectURL(blob);
  a.download = `${doc.traces[0].task}_seed${doc.traces[0].seed}.json`;
  document.body.appendChild(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(a.href), 1000);
}

async function loadTraceFile(file) {
  try {
    const doc = JSON.parse(await file.text());
    const size = doc.image_size;
    const entry = Array.isArray(doc.traces) ? doc.traces[0] : null;
    if (!Array.isArray(size) || size.length !== 2 || !entry || !Array.isArray(entry.points)) {
      throw new Error('expected {"image_size": [H, W], "traces": [{"task", "seed", "points"}]}');
    }
    if (!state.info.tasks.some((t) => t.name === entry.task)) throw new Error(`unknown task ${entry.task}`);
    const bad = entry.points.findIndex((p) => !Array.isArray(p) || p.length !== 2 || !p.every(Number.isFinite)
      || p[0] < -0.5 || p[0] > size[1] - 0.5 || p[1] < -0.5 || p[1] > size[0] - 0.5);
    if (bad >= 0) throw new Error(`traces[0].points[${bad}] is not an [x, y] inside the ${size[1]}x${size[0]} image`);
    const [h, w] = state.hw;
    // Same rule as the evaluator: pixel centres scale with the image (camera.rescale_pixels).
    const pts = entry.points.map(([x, y]) => [(x + 0.5) * w / size[1] - 0.5, (y + 0.5) * h / size[0] - 0.5]);
    ui.task.value = entry.task;
    ui.seed.value = Number.isInteger(entry.seed) ? entry.seed : 0;
    state.strokes = [pts];
    await loadScene();
    const more = doc.traces.length > 1 ? ` (the first of ${doc.traces.length} traces)` : "";
    setStatus(`Loaded ${file.name}${more}.`);
  } catch (err) {
    setStatus(`${file.name}: ${err.message}`, "error");
  }
}

// ------------------------------------------------------------------ run + playback
function clearPanel(canvas, text) {
  canvas.width = VIEW;
  canvas.height = VIEW;
  sizeCanvas(canvas, VIEW, VIEW);
  const ctx = canvas.getContext("2d");
  ctx.fillStyle = "#20242c";
  ctx.fillRect(0, 0, VIEW, VIEW);
  ctx.fillStyle = "#8b93a5";
  ctx.font = "15px system-ui, sans-serif";
  ctx.textAlign = "center";
  ctx.fillText(text, VIEW / 2, VIEW / 2);
}

function showFrame(canvas, img) {
  if (canvas.width !== img.width || canvas.height !== img.height) {
    canvas.width = img.width;
    canvas.height = img.height;
    sizeCanvas(canvas, img.height, img.width);
  }
  const ctx = canvas.getContext("2d");
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(img, 0, 0);
}

function stopPlayback() {
  clearInterval(state.timer);
  clearInterval(state.predTimer);
  state.timer = state.predTimer = null;
  state.playing = false;
}

function seek(t) {
  if (!state.video.length) return;
  state.t = Math.max(0, Math.min(state.video.length - 1, t));
  showFrame(ui.video, state.video[state.t]);
  ui.scrub.value = state.t;
  ui.frameLabel.textContent = `step ${state.t} / ${state.video.length - 1}`;
}

function play(on) {
  clearInterval(state.timer);
  state.playing = on;
  ui.play.textContent = on ? "❚❚" : "▶";
  if (!on) return;
  if (state.t >= state.video.length - 1) seek(0);
  state.timer = setInterval(() => {
    if (state.t >= state.video.length - 1) { play(false); return; }
    seek(state.t + 1);
  }, 1000 / state.fps);
}

async function run() {
  const doc = traceDocument();
  const cap = parseInt(ui.maxSteps.value, 10);
  if (cap > 0) doc.max_steps = cap;
  stopPlayback();
  state.busy = true;
  redraw();
  ui.metrics.hidden = true;
  setProgress(0, true);
  setStatus("Submitting…");
  try {
    let job = await api("/api/run", {
      method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(doc),
    });
    while (job.state === "queued" || job.state === "running") {
      describeJob(job);
      await new Promise((r) => setTimeout(r, 500));
      job = await api(`/api/job/${job.job}`);
    }
    if (job.state === "error") throw new Error(job.error);
    setStatus("Decoding frames…");
    await showResult(job.result);
  } catch (err) {
    setProgress(0, false);
    setStatus(`Run failed: ${err.message}`, "error");
  } finally {
    state.busy = false;
    redraw();
  }
}

function describeJob(job) {
  if (job.state === "queued") {
    setProgress(0, true);
    setStatus(job.position > 0 ? `Queued: ${job.position} rollout(s) ahead of yours…` : "Starting…");
    return;
  }
  const elapsed = job.elapsed_s || 0;
  const est = job.estimate_s;
  const phase = { rollout: "Rolling out in MJX", predicting: "Predicting frames", encoding: "Encoding video" }[job.phase] || job.phase;
  if (est) {
    setProgress(Math.min(0.95, elapsed / est), false);
    setStatus(`${phase}… ${elapsed.toFixed(0)} s of about ${est.toFixed(0)} s`);
  } else {
    setProgress(0.5, true);
    setStatus(`${phase}… ${elapsed.toFixed(0)} s (the first run of a scene compiles it, later runs are faster)`);
  }
}

async function showResult(r) {
  state.video = await Promise.all(r.frames.map(loadImage));
  state.predicted = r.predicted ? await Promise.all(r.predicted.map(loadImage)) : [];
  state.fps = Math.min(30, r.fps || 20);
  ui.scrub.max = state.video.length - 1;
  ui.scrub.disabled = ui.play.disabled = false;
  seek(0);
  play(true);
  if (state.predicted.length) {
    let k = 0;
    showFrame(ui.predicted, state.predicted[0]);
    state.predTimer = setInterval(() => {
      k = (k + 1) % state.predicted.length;
      showFrame(ui.predicted, state.predicted[k]);
    }, 400);
  }
  const ok = $("m-success");
  ok.textContent = r.success ? "✓ success" : "✗ failure";
  ok.className = `v ${r.success ? "ok" : "fail"}`;
  $("m-error").textContent = r.trace_error == null ? "–" : `${r.trace_error.toFixed(2)} px`;
  $("m-error").title = r.uses_trace ? "" : "this policy ignores the trace";
  $("m-steps").textContent = `${r.steps} / ${r.max_steps}`;
  $("m-time").textContent = r.timing ? `${(r.timing.run_s + r.timing.compile_s).toFixed(1)} s` : "–";
  ui.metrics.hidden = false;
  setProgress(1, false);
  const note = r.uses_trace ? "" : ` ${r.policy} ignores the drawn trace.`;
  setStatus(`Done: ${r.success ? "success" : "failure"} after ${r.steps} steps.${note}`);
  document.body.dataset.result = r.success ? "success" : "failure";
}

// ------------------------------------------------------------------ wiring
ui.draw.addEventListener("pointerdown", onPointerDown);
ui.draw.addEventListener("pointermove", onPointerMove);
ui.draw.addEventListener("pointerup", onPointerUp);
ui.draw.addEventListener("pointercancel", onPointerUp);
ui.undo.addEventListener("click", () => { state.strokes.pop(); redraw(); });
ui.clear.addEventListener("click", () => { state.strokes = []; redraw(); });
ui.download.addEventListener("click", downloadTrace);
ui.load.addEventListener("change", () => { if (ui.load.files[0]) loadTraceFile(ui.load.files[0]); ui.load.value = ""; });
ui.task.addEventListener("change", () => { state.strokes = []; loadScene(); });
ui.seed.addEventListener("change", loadScene);
ui.run.addEventListener("click", run);
ui.play.addEventListener("click", () => play(!state.playing));
ui.scrub.addEventListener("input", () => { play(false); seek(parseInt(ui.scrub.value, 10)); });
init();
