// neuralpuppet serve: the page. Plain JavaScript, no build step. Coordinates from the server
// are canvas pixels of the run (0..S, x right, y down); canvases show them scaled by D / S.
"use strict";

const state = {
  info: null, S: 128,
  frameSessions: new Map(),   // frame index -> session id
  uploads: [],                // [{id, name}]
  pose: null,                 // session doc shown on the Pose tab
  images: {},                 // cached Image objects: pose, vertex, input
  dragPin: null, pending: null, inFlight: false, settleAfter: false,
  seq: null, seqIndex: 0, playing: null,
  cor: {a: null, b: null, pointsA: [], pointsB: []},
};

async function download(url, fallbackName, label) {
  const res = await api("GET", url, undefined, {blob: true, label});
  const cd = res.headers.get("Content-Disposition") || "";
  const m = /filename="([^"]+)"/.exec(cd);
  const blob = await res.blob();
  const a = document.createElement("a");
  a.href = URL.createObjectURL(blob);
  a.download = m ? m[1] : fallbackName;
  document.body.appendChild(a); a.click(); a.remove();
  setTimeout(() => URL.revokeObjectURL(a.href), 10000);
}

// ---- drawing --------------------------------------------------------------------------------
function drawScene(canvas, image, vertices, opts = {}) {
  const ctx = canvas.getContext("2d");
  const D = canvas.width, k = D / state.S;
  ctx.clearRect(0, 0, D, D);
  if (image) { ctx.imageSmoothingEnabled = true; ctx.drawImage(image, 0, 0, D, D); }
  if (opts.wireframe && vertices) drawWireframe(ctx, vertices, k);
  if (opts.pins) drawPins(ctx, opts.pins, k);
  if (opts.points) drawPoints(ctx, opts.points, k);
}

function drawWireframe(ctx, v, k) {
  const {faces, vertex_part: vp, part_colours: cols} = state.info;
  const nParts = cols.length;
  ctx.lineWidth = 1;
  for (let p = 0; p < nParts; p++) {  // back to front
    const [r, g, b] = cols[p];
    ctx.strokeStyle = `rgb(${r},${g},${b})`;
    ctx.fillStyle = `rgba(${r},${g},${b},0.15)`;
    ctx.beginPath();
    for (const [a, b2, c] of faces) {
      if (vp[a] !== p) continue;
      ctx.moveTo(v[a][0] * k, v[a][1] * k); ctx.lineTo(v[b2][0] * k, v[b2][1] * k); ctx.lineTo(v[c][0] * k, v[c][1] * k);
      ctx.closePath();
    }
    ctx.fill(); ctx.stroke();
  }
}

function drawPins(ctx, pins, k) {
  for (const p of pins) {
    const [ax, ay] = p.at, [tx, ty] = p.target;
    ctx.strokeStyle = "rgba(200,30,30,0.9)"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(ax * k, ay * k); ctx.lineTo(tx * k, ty * k); ctx.stroke();
    ctx.fillStyle = "#fff"; ctx.beginPath(); ctx.arc(ax * k, ay * k, 5, 0, 2 * Math.PI); ctx.fill();
    ctx.fillStyle = "#c81e1e"; ctx.beginPath(); ctx.arc(ax * k, ay * k, 3.5, 0, 2 * Math.PI); ctx.fill();
    ctx.beginPath(); ctx.arc(tx * k, ty * k, 7, 0, 2 * Math.PI); ctx.stroke();
    ctx.fillStyle = "#000"; ctx.font = "12px system-ui"; ctx.fillText(p.id, tx * k + 8, ty * k - 8);
  }
}

const POINT_COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"];
function drawPoints(ctx, points, k) {
  points.forEach((p, i) => {
    const c = POINT_COLOURS[i % POINT_COLOURS.length];
    if (!p) return;
    ctx.fillStyle = c; ctx.strokeStyle = "#fff"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.arc(p[0] * k, p[1] * k, 5, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
    ctx.fillStyle = "#000"; ctx.font = "12px system-ui"; ctx.fillText(String(i + 1), p[0] * k + 7, p[1] * k - 7);
  });
}

function canvasPoint(canvas, ev) {
  const r = canvas.getBoundingClientRect();
  return [(ev.clientX - r.left) / r.width * state.S, (ev.clientY - r.top) / r.height * state.S];
}

// ---- frames and sessions --------------------------------------------------------------------
function frameOptions(select, withPose) {
  const keep = select.value;
  select.innerHTML = "";
  if (withPose) select.add(new Option("pose tab (as posed)", "pose"));
  for (const u of state.uploads) select.add(new Option(`upload: ${u.name}`, `s:${u.id}`));
  for (const f of state.info.frames) select.add(new Option(`${f.index}: ${f.name} (${f.split})`, `f:${f.index}`));
  if ([...select.options].some((o) => o.value === keep)) select.value = keep;
}
function refreshSelects() {
  frameOptions($("frame-select"), false);
  for (const id of ["key-a", "key-b"]) frameOptions($(id), true);
  for (const id of ["cor-a", "cor-b"]) frameOptions($(id), false);
}

async function sessionFor(value) {
  if (value === "pose") {
    if (!state.pose) throw new Error("open a frame on the Pose tab first");
    return state.pose.id;
  }
  if (value.startsWith("s:")) return value.slice(2);
  const i = Number(value.slice(2));
  if (!state.frameSessions.has(i)) {
    const doc = await api("POST", "api/sessions", {frame: i}, {label: `fitting frame ${i}…`});
    state.frameSessions.set(i, doc.id);
  }
  return state.frameSessions.get(i);
}

async function showPose(doc) {
  state.pose = doc;
  state.images.input = await loadImage(doc.input);
  state.images.pose = await loadImage(doc.rendered);
  state.images.vertex = null;
  state.pose.vertex_space = null;
  state.pose.vertexAt = null;
  $("pose-stats").textContent = ""; $("vertex-stats").textContent = "";  // figures of the previous session
  showExplained(doc.explained);
  if ($("view").value === "generated") await loadGenerated();
  redrawPose();
}

// How well the fit explains the image (deform/explained.py): a warning when it cannot.
function showExplained(ex) {
  const note = $("pose-explained");
  note.classList.toggle("unexplained", Boolean(ex && ex.flagged));
  if (!ex) { note.textContent = ""; return; }
  const pct = Math.round(100 * ex.unexplained);
  note.textContent = ex.flagged
    ? `The puppet cannot explain this image: ${pct} % of the figure is left unexplained (more than this run's ` +
      `${Math.round(100 * ex.flag_limit)} %). It may show a view, a turn or a drawing the puppet does not have; ` +
      "the pose is a guess."
    : `The fit explains the image but for ${pct} % of the figure.`;
}

async function openValue(value) {
  let doc;
  if (value.startsWith("f:")) {
    doc = await api("POST", "api/sessions", {frame: Number(value.slice(2))}, {label: "fitting the frame…"});
  } else {
    doc = await api("GET", `api/sessions/${encodeURIComponent(value.slice(2))}`, undefined, {label: "loading…"});
  }
  await showPose(doc);
}

$("open-frame").onclick = () => { const v = $("frame-select").value; if (v) openValue(v).catch(() => {}); };

$("upload").onchange = async (ev) => {
  const file = ev.target.files[0];
  ev.target.value = "";
  if (!file) return;
  const limit = state.info.max_upload_bytes;
  if (file.size > limit) { showError(`${file.name} is ${(file.size / 1048576).toFixed(1)} MiB: the limit is ${limit / 1048576} MiB`); return; }
  try {
    const doc = await api("POST", "api/sessions/upload", undefined, {
      raw: file, label: "uploading and fitting…",
      headers: {"Content-Type": file.type || "application/octet-stream", "X-Filename": encodeURIComponent(safeName(file.name))}});
    state.uploads.unshift({id: doc.id, name: doc.name});
    refreshSelects();
    $("frame-select").value = `s:${doc.id}`;
    await showPose(doc);
    if (!doc.same_footage) showError(`note: ${doc.name} is not the size of the training frames, so it was fitted into the canvas on its own`);
  } catch (e) { /* shown */ }
};


// ---- pose tab: pins and dragging ------------------------------------------------------------
function redrawPose() {
  const d = state.pose;
  if (!d) return;
  const view = $("view").value, wf = $("wireframe").checked;
  const img = view === "input" ? state.images.input : (view === "generated" && state.images.generated ? state.images.generated : state.images.pose);
  drawScene($("pose-canvas"), img, d.vertices, {wireframe: wf, pins: d.pins});
  const cmp = $("compare").checked;
  $("vertex-figure").hidden = !cmp;
  if (cmp) {
    drawScene($("vertex-canvas"), state.images.vertex || state.images.input, d.vertex_space || d.fit_vertices,
              {wireframe: wf, pins: d.pins.map((p, i) => ({...p, at: (d.vertexAt && d.vertexAt[i]) || p.target}))});
  }
  const ul = $("pins");
  ul.innerHTML = "";
  for (const p of d.pins) {
    const li = document.createElement("li");
    li.textContent = `pin ${p.id} → (${p.target[0].toFixed(1)}, ${p.target[1].toFixed(1)})`;
    const b = document.createElement("button"); b.textContent = "×"; b.title = "remove this pin";
    b.onclick = () => removePin(p.id);
    li.appendChild(b); ul.appendChild(li);
  }
}

function nearestPin(pt) {
  if (!state.pose) return null;
  const tol = 10 * state.S / $("pose-canvas").getBoundingClientRect().width;
  let best = null, bd = tol;
  for (const p of state.pose.pins) {
    const d = Math.hypot(p.target[0] - pt[0], p.target[1] - pt[1]);
    if (d < bd) { bd = d; best = p; }
  }
  return best;
}

async function applyDrag(res) {
  const d = state.pose;
  d.vertices = res.vertices;
  d.pins = res.pins;
  if (res.rendered) state.images.pose = await loadImage(res.rendered);
  state.images.generated = null;
  $("pose-stats").textContent = res.distance_px ? `— ${res.iterations} it, ${res.solve_ms.toFixed(0)} ms, ` +
    `${(res.distance_px.reduce((a, b) => a + b, 0) / res.distance_px.length).toFixed(1)} px off` : "";
  if (res.vertex_space) {
    d.vertex_space = res.vertex_space.vertices;
    d.vertexAt = res.vertex_space.at;
    if (res.vertex_space.rendered) state.images.vertex = await loadImage(res.vertex_space.rendered);
    const vs = res.vertex_space;
    $("vertex-stats").textContent = `— ${vs.iterations} it, ${vs.solve_ms.toFixed(0)} ms, ` +
      `${(vs.distance_px.reduce((a, b) => a + b, 0) / vs.distance_px.length).toFixed(1)} px off` +
      (d.pins.length === 1 ? " — one pin: as-rigid-as-possible with one point is a rigid move, so the vertex " +
       "space can only shift the whole character; pin a second point to bend it" : "");
  }
  redrawPose();
}

// one drag request in flight at a time; the latest target wins; release settles with more steps
async function pumpDrag() {
  if (state.inFlight || !state.pose) return;
  const settle = state.settleAfter && !state.pending;
  if (!state.pending && !settle) return;
  const targets = state.pending || {};
  state.pending = null;
  if (settle) state.settleAfter = false;
  state.inFlight = true;
  const def = state.info.defaults;
  try {
    const res = await api("POST", `api/sessions/${state.pose.id}/drag`, {
      targets, steps: settle ? def.settle_steps : def.drag_steps,
      vertex_space: $("compare").checked, vertex_steps: settle ? 200 : def.vertex_steps, image: "rendered",
    }, {label: settle ? "settling the pose…" : "solving…"});
    await applyDrag(res);
    if (settle && $("view").value === "generated") await loadGenerated();
  } catch (e) { state.dragPin = null; }
  finally { state.inFlight = false; }
  if (state.pending || state.settleAfter) pumpDrag();
}

async function loadGenerated() {
  if (!state.pose || !state.info.has_generator) return;
  const res = await api("GET", `api/sessions/${state.pose.id}/image.png?which=current&kind=generated`, undefined,
                        {blob: true, label: "generating…"});
  state.images.generated = await loadImage(URL.createObjectURL(await res.blob()));
  redrawPose();
}

async function removePin(pid) {
  try {
    const r = await api("DELETE", `api/sessions/${state.pose.id}/pins/${encodeURIComponent(pid)}`);
    state.pose.pins = r.pins;
    state.settleAfter = true;
    pumpDrag();
  } catch (e) { /* shown */ }
}

const poseCanvas = $("pose-canvas");
poseCanvas.addEventListener("contextmenu", (ev) => {
  ev.preventDefault();
  const p = nearestPin(canvasPoint(poseCanvas, ev));
  if (p) removePin(p.id);
});
poseCanvas.addEventListener("pointerdown", async (ev) => {
  if (ev.button !== 0 || !state.pose) return;
  const pt = canvasPoint(poseCanvas, ev);
  poseCanvas.setPointerCapture(ev.pointerId);
  state.down = true;
  const near = nearestPin(pt);
  if (near) { state.dragPin = near.id; return; }
  try {
    const r = await api("POST", `api/sessions/${state.pose.id}/pins`, {x: pt[0], y: pt[1]}, {label: "pinning…"});
    state.pose.pins = r.pins;
    if (state.down) state.dragPin = r.id;  // still held: drag the new pin
    redrawPose();
  } catch (e) { /* e.g. outside the character: shown */ }
});
poseCanvas.addEventListener("pointermove", (ev) => {
  if (!state.dragPin || !state.down) return;
  const pt = canvasPoint(poseCanvas, ev).map((v) => Math.min(state.S, Math.max(0, v)));
  state.pending = {[state.dragPin]: pt};
  const p = state.pose.pins.find((q) => q.id === state.dragPin);
  if (p) { p.target = pt; redrawPose(); }
  pumpDrag();
});
const endDrag = () => { state.down = false; if (state.dragPin) { state.dragPin = null; state.settleAfter = true; pumpDrag(); } };
poseCanvas.addEventListener("pointerup", endDrag);
poseCanvas.addEventListener("pointercancel", endDrag);

$("view").onchange = () => {
  if ($("view").value === "generated" && !state.images.generated) loadGenerated().catch(() => {});
  redrawPose();
};
$("wireframe").onchange = redrawPose;
$("compare").onchange = () => { if ($("compare").checked && state.pose && state.pose.pins.length) { state.settleAfter = true; pumpDrag(); } redrawPose(); };
$("reset").onclick = async () => {
  if (!state.pose) return;
  try {
    const d = await api("POST", `api/sessions/${state.pose.id}/reset`);
    Object.assign(state.pose, d, {vertexAt: null});
    $("pose-stats").textContent = ""; $("vertex-stats").textContent = "";  // the solve they spoke of is gone
    state.images.pose = await loadImage(d.rendered);
    state.images.vertex = null; state.images.generated = null;
    if ($("view").value === "generated") await loadGenerated();
    redrawPose();
  } catch (e) { /* shown */ }
};
$("export-png").onclick = () => {
  if (!state.pose) { showError("open a frame first"); return; }
  const kind = $("view").value === "generated" ? "generated" : "rendered";
  const size = Number($("export-size").value) || 0;
  download(`api/sessions/${state.pose.id}/export.png?which=current&kind=${kind}&size=${size}`, "pose.png", "exporting…").catch(() => {});
};

const ENGINE_FILE = {gltf: "glb", spine: "zip", godot: "zip"};
$("export-engine").onclick = () => {
  if (!state.pose) { showError("open a frame first"); return; }
  const fmt = $("engine-format").value;
  download(`api/sessions/${state.pose.id}/engine?format=${fmt}&which=current`, `pose.${ENGINE_FILE[fmt]}`, "exporting…").catch(() => {});
};
$("export-pose").onclick = () => {
  if (!state.pose) { showError("open a frame first"); return; }
  download(`api/sessions/${state.pose.id}/pose.json?which=current`, "pose.json", "saving…").catch(() => {});
};

// ---- in-betweens ----------------------------------------------------------------------------
$("ib-make").onclick = async () => {
  try {
    const va = $("key-a").value, vb = $("key-b").value;
    const keys = [await sessionFor(va), await sessionFor(vb)];
    const pose = va === "pose" || vb === "pose" ? "current" : "fit";
    const seq = await api("POST", "api/inbetween", {keys, steps: Number($("ib-steps").value), pose}, {label: "in-betweening…"});
    seq.images = await Promise.all(seq.frames.map(async (f) => ({
      rendered: await loadImage(f.rendered), generated: f.generated ? await loadImage(f.generated) : null})));
    state.seq = seq;
    const s = $("ib-slider");
    s.max = String(seq.count - 1); s.value = "0"; s.disabled = false;
    for (const id of ["ib-play", "ib-export", "ib-export-frame", "ib-export-engine"]) $(id).disabled = false;
    showSeqFrame(0);
  } catch (e) { /* shown */ }
};

function showSeqFrame(t) {
  const seq = state.seq;
  if (!seq) return;
  state.seqIndex = t;
  const f = seq.frames[t], im = seq.images[t];
  const img = $("ib-view").value === "generated" && im.generated ? im.generated : im.rendered;
  drawScene($("ib-canvas"), img, f.vertices, {wireframe: $("ib-wireframe").checked});
  $("ib-label").textContent = `frame ${t + 1} / ${seq.count}` + (f.keyframe !== null ? ` (keyframe ${f.keyframe === 0 ? "A" : "B"})` : "");
  if (f.nearest) {
    $("ib-nearest").src = `api/frames/${f.nearest.index}.png`;
    $("ib-nearest-label").textContent = `nearest training frame: ${f.nearest.index} ${f.nearest.name} (distance ${f.nearest.distance.toFixed(1)})`;
  } else {
    $("ib-nearest").removeAttribute("src");
    $("ib-nearest-label").textContent = "nearest training frame: not available (the run's frames are not loaded)";
  }
}
$("ib-slider").oninput = () => showSeqFrame(Number($("ib-slider").value));
$("ib-view").onchange = () => showSeqFrame(state.seqIndex);
$("ib-wireframe").onchange = () => showSeqFrame(state.seqIndex);
$("ib-play").onclick = () => {
  if (state.playing) { clearInterval(state.playing); state.playing = null; $("ib-play").textContent = "Play"; return; }
  $("ib-play").textContent = "Stop";
  let dir = 1;
  state.playing = setInterval(() => {
    const n = state.seq.count;
    let t = state.seqIndex + dir;
    if (t >= n || t < 0) { dir = -dir; t = state.seqIndex + dir; }
    t = Math.max(0, Math.min(n - 1, t));
    $("ib-slider").value = String(t); showSeqFrame(t);
  }, 1000 / Math.max(1, Number($("ib-fps").value) || 12));
};
function seqParams() {
  const frames = $("ib-view").value === "generated" && state.info.has_generator ? "generated" : "rendered";
  return `fps=${Number($("ib-fps").value) || 12}&loop=${$("ib-loop").value}&size=${Number($("ib-size").value) || 0}&frames=${frames}`;
}
$("ib-export").onclick = () => {
  const fmt = $("ib-format").value;
  if (fmt === "mp4" && !state.info.ffmpeg) { showError("MP4 needs ffmpeg on the server: pip install imageio-ffmpeg"); return; }
  download(`api/inbetween/${state.seq.id}/export?format=${fmt}&${seqParams()}`, `inbetween.${fmt === "sheet" ? "zip" : fmt}`, "exporting…").catch(() => {});
};
$("ib-export-frame").onclick = () => {
  download(`api/inbetween/${state.seq.id}/export?format=png&index=${state.seqIndex}&${seqParams()}`, "inbetween.png", "exporting…").catch(() => {});
};

$("ib-export-engine").onclick = () => {
  const fmt = $("ib-engine-format").value;
  download(`api/inbetween/${state.seq.id}/engine?format=${fmt}&fps=${Number($("ib-fps").value) || 12}`,
           `inbetween.${ENGINE_FILE[fmt]}`, "exporting…").catch(() => {});
};

// ---- correspondences ------------------------------------------------------------------------
async function loadCorrespond() {
  try {
    const a = await sessionFor($("cor-a").value), b = await sessionFor($("cor-b").value);
    const [da, db] = await Promise.all([api("GET", `api/sessions/${a}`), api("GET", `api/sessions/${b}`)]);
    state.cor = {a, b, imgA: await loadImage(da.input), imgB: await loadImage(db.input), pointsA: [], pointsB: []};
    drawCorrespond();
  } catch (e) { /* shown */ }
}
function drawCorrespond() {
  const c = state.cor;
  drawScene($("cor-a-canvas"), c.imgA, null, {points: c.pointsA});
  drawScene($("cor-b-canvas"), c.imgB, null, {points: c.pointsB});
}
$("cor-a").onchange = loadCorrespond;
$("cor-b").onchange = loadCorrespond;
$("cor-clear").onclick = () => { state.cor.pointsA = []; state.cor.pointsB = []; drawCorrespond(); };
$("cor-a-canvas").addEventListener("click", async (ev) => {
  const c = state.cor;
  if (!c.a) return;
  const pts = [...c.pointsA, canvasPoint($("cor-a-canvas"), ev)];
  try {
    const r = await api("POST", "api/correspond", {a: c.a, b: c.b, points: pts}, {label: "corresponding…"});
    const i = pts.length - 1;
    if (!r.inside[i]) { showError(`point ${i + 1} is outside the character in A: click on the drawing`); return; }
    c.pointsA = pts; c.pointsB = r.points;
    drawCorrespond();
  } catch (e) { /* shown */ }
});

// ---- tabs and start-up ----------------------------------------------------------------------
for (const b of document.querySelectorAll("#tabs button")) {
  b.onclick = () => {
    for (const o of document.querySelectorAll("#tabs button")) o.classList.toggle("active", o === b);
    for (const t of document.querySelectorAll(".tab")) t.hidden = t.id !== `tab-${b.dataset.tab}`;
    if (b.dataset.tab === "correspond" && !state.cor.a) loadCorrespond();
  };
}

(async function start() {
  // mounted under /runs/NAME/ of the start screen: a way back to it
  $("studio-link").hidden = !/\/runs\/[^/]+\/$/.test(location.pathname);
  try {
    const info = await api("GET", "api/info", undefined, {label: "loading the run…"});
    state.info = info; state.S = info.canvas_size;
    $("run-name").textContent = `— ${info.run} (${info.canvas_size} px, ${info.num_vertices} vertices) `;
    const badge = undertrainedBadge(info.undertrained);
    if (badge) $("run-name").append(badge);
    $("upload-hint").textContent = `${info.upload_formats.join(", ")}, up to ${info.max_upload_bytes / 1048576} MiB`;
    if (!info.has_generator) {
      for (const sel of [$("view"), $("ib-view")]) { const o = sel.querySelector('option[value="generated"]'); o.disabled = true; o.textContent += " — not trained"; }
    }
    if (!info.ffmpeg) $("ib-format").querySelector('option[value="mp4"]').disabled = true;
    if (info.frames_error) $("frames-note").textContent = `run frames not available: ${info.frames_error}`;
    if (info.own_size) {  // pictures out at the character's own size (the size of its frames)
      $("export-size").value = String(info.own_size); $("ib-size").value = String(Math.min(1024, info.own_size));
      for (const id of ["export-size", "ib-size"]) $(id).title = `the character's own size is ${info.own_size} px (its frames)`;
    }
    refreshSelects();
    if (info.frames.length) {
      $("key-b").value = `f:${info.frames[Math.min(info.frames.length - 1, 1)].index}`;
      $("key-a").value = `f:${info.frames[0].index}`;
      $("cor-a").value = `f:${info.frames[0].index}`;
      $("cor-b").value = `f:${info.frames[Math.min(info.frames.length - 1, 1)].index}`;
      await openValue(`f:${info.frames[0].index}`);
    }
  } catch (e) { /* shown */ }
})();
