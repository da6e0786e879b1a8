// neuralpuppet studio: frames in, paint the template, build, train with live previews, keypoints.
// Plain JavaScript, no build step. Painting is done here (one canvas per part at the reference
// frame's resolution, so parts may overlap); the server gets finished masks as PNGs.
"use strict";

const PART_COLOURS = [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
  [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]];
const state = {
  studio: null, project: null, frames: null,
  ref: null, refData: null, W: 0, H: 0,          // the reference image, its pixels, its size
  parts: [], active: -1, tool: "brush",           // parts: [{name, colour, canvas}], back to front
  stroke: null, lasso: null, puppet: null, jointEdits: [], released: [],
  poll: null, lastPreviewStep: -1,
  kp: {points: [], frames: {}, selected: 0, frame: 0, image: null, drag: null},
};
// what the browser tests read: milliseconds from a pointer event to the repainted view
window.studioStats = {strokeMs: [], frameMs: [], previews: []};

const enc = encodeURIComponent;
const P = (path) => `api/projects/${enc(state.project.name)}${path}`;
// ---- start screen ---------------------------------------------------------------------------
async function showStart() {
  stopPolling();
  state.project = null;
  $("project").hidden = true; $("start").hidden = false; $("project-title").textContent = "";
  const s = state.studio = await api("GET", "api/studio", undefined, {label: "loading…"});
  fillTrainDefaults(s.train_defaults);
  $("workspace-note").textContent = `workspace: ${s.workspace}` + (s.local_paths ? "" : " — files come in as uploads only (not bound to loopback)");
  const pl = $("project-list"); pl.innerHTML = "";
  for (const p of s.projects) {
    const li = document.createElement("li");
    const b = document.createElement("button"); b.textContent = p.name; b.className = "link";
    b.onclick = () => openProject(p.name);
    const steps = [p.has_frames && "frames", p.reference && "reference", p.has_puppet && "puppet", p.has_run && "run"].filter(Boolean);
    const del = document.createElement("button"); del.textContent = "delete"; del.className = "link project-delete";
    del.title = "delete this project's folder";
    del.onclick = pressed(del, () => deleteProject(p.name));
    li.append(b, ` ${steps.length ? steps.join(" · ") : "empty"} `, del);
    pl.appendChild(li);
  }
  if (!s.projects.length) pl.innerHTML = "<li class='hint'>none yet: create one below</li>";
  const rl = $("run-list"); rl.innerHTML = "";
  const runs = [...s.runs, ...s.projects.filter((p) => p.has_run)];
  for (const r of runs) {
    const li = document.createElement("li"); const a = document.createElement("a");
    a.href = `runs/${enc(r.name)}/`; a.textContent = r.name; li.append(a, " ");
    const badge = undertrainedBadge(r.undertrained);
    if (badge) li.append(badge);
    rl.appendChild(li);
  }
  if (!runs.length) rl.innerHTML = "<li class='hint'>none yet</li>";
}
async function deleteProject(name) {
  if (!confirm(`Delete the project ${name} and its folder (uploaded frames, template, puppet, trained run)? ` +
               "Frames loaded from elsewhere on this machine stay. This cannot be undone.")) return;
  await api("DELETE", `api/projects/${enc(name)}`, undefined, {label: "deleting…"});
  await showStart();
}
$("new-project").onsubmit = async (ev) => {
  ev.preventDefault();
  try {
    const r = await api("POST", "api/projects", {name: $("new-name").value, canvas_size: Number($("new-size").value)});
    await openProject(r.name);
  } catch (e) { /* shown */ }
};
$("home").onclick = (ev) => {
  ev.preventDefault();
  if (!mayLeave()) return;
  state.dirty = false; history.pushState(null, "", "./"); showStart().catch(() => {});
};

// ---- one project ----------------------------------------------------------------------------
// opening a project is one wait (the progress note stays up until its layers and puppet are shown)
async function openProject(name) {
  startBusy("opening the project…");
  try { await showProject(name); } finally { endBusy(); }
}
async function showProject(name) {
  const doc = await api("GET", `api/projects/${enc(name)}`, undefined, {label: "opening…"});
  state.project = doc;
  history.replaceState(null, "", `?project=${enc(name)}`);
  $("start").hidden = true; $("project").hidden = false;
  $("project-title").textContent = `— ${doc.name} (${doc.canvas_size} px canvas)`;
  $("frames-local").hidden = !(state.studio && state.studio.local_paths);
  $("import-local").hidden = !(state.studio && state.studio.local_paths);
  state.parts = []; state.active = -1; state.puppet = null; state.ref = null; state.dirty = false;
  showFrames(doc.frames);
  if (doc.reference) await loadReference(doc.template ? doc.template.parts : []);
  $("puppet-info").textContent = ""; $("puppet-warnings").innerHTML = ""; $("joint-list").innerHTML = ""; $("build-command").hidden = true;
  if (doc.has_puppet && state.ref) showBuilt(await api("GET", P("/puppet"), undefined, {label: "loading the puppet…"}));
  updatePoseLink(doc.has_run && doc.train.state !== "running");
  showTrainSettings(doc.train_settings || (state.studio && state.studio.train_defaults));
  showTrain(doc.train);
  if (doc.train.state === "running") startPolling();
  showStep(doc.reference ? (doc.has_puppet ? "train" : "template") : "frames");
}
function showStep(step) {
  for (const b of document.querySelectorAll("#steps button")) b.classList.toggle("active", b.dataset.step === step);
  for (const s of document.querySelectorAll(".step")) s.hidden = s.id !== `step-${step}`;
  if (step === "keypoints") openKeypoints().catch(() => {});
  if (step === "template") redrawPaint();
}
for (const b of document.querySelectorAll("#steps button")) b.onclick = () => showStep(b.dataset.step);
function updatePoseLink(ok) {
  const a = $("pose-link");
  a.classList.toggle("disabled", !ok);
  a.href = ok ? `runs/${enc(state.project.name)}/` : "#";
  a.title = ok ? "open the trained run in the posing page" : "train the puppet first";
}

// ---- 1 frames -------------------------------------------------------------------------------
function showFrames(fr) {
  state.frames = fr;
  const sel = $("reference-select"); sel.innerHTML = "";
  if (!fr) { $("frames-summary").textContent = "no frames yet"; $("contact-sheet").removeAttribute("src"); return; }
  for (const f of fr.frames) sel.add(new Option(`${f.index}: ${f.name} (${f.split}, ${f.size[0]}×${f.size[1]})`, String(f.index)));
  const refIdx = fr.frames.findIndex((f) => f.name === fr.reference);
  if (refIdx >= 0) sel.value = String(refIdx);
  const nTrain = fr.frames.filter((f) => f.split === "train").length;
  $("frames-summary").textContent = `${fr.count} frames: ${nTrain} train, ${fr.count - nTrain} test` +
    (fr.reference ? ` · reference ${fr.reference}` : " · choose the reference frame to paint");
  $("contact-sheet").src = P(`/frames/sheet.png?t=${Date.now()}`);
}
$("frames-load").onclick = async () => {
  try {
    const fr = await api("POST", P("/frames/path"), {path: $("frames-path").value, sheet_grid: $("frames-grid").value || null},
      {label: "loading the frames…"});
    state.project.reference = null; showFrames(fr);
  } catch (e) { /* shown */ }
};
$("frames-upload").onchange = async (ev) => {
  const files = [...ev.target.files]; ev.target.value = "";
  const kind = $("upload-kind").value;
  const limit = state.studio.limits.upload_bytes;
  let fr = null;
  const refused = [];  // "name: why", for each file that was not added; the others still go in
  if (files.length) clearError();
  for (const [i, file] of files.entries()) {
    if (file.size > limit) { refused.push(`${file.name}: ${(file.size / 1048576).toFixed(1)} MiB, the limit is ${limit / 1048576} MiB`); continue; }
    const q = kind === "sheet" ? `&sheet_grid=${enc($("frames-grid").value)}` : "";
    try {
      fr = await api("POST", P(`/frames/upload?kind=${kind}${q}&if_new=1`), undefined, {raw: file, quiet: true,
        label: `uploading ${i + 1} of ${files.length}…`,
        headers: {"Content-Type": "application/octet-stream", "X-Filename": enc(safeName(file.name))}});
    } catch (e) { refused.push(e.message.startsWith(safeName(file.name)) ? e.message : `${file.name}: ${e.message}`); }
  }
  const added = files.length - refused.length;
  $("upload-note").textContent = files.length ? `added ${added} of ${files.length} files` : "";
  if (refused.length) showError(`${refused.length} of ${files.length} files not added — ${refused.join("; ")}`);
  if (fr) showFrames(fr);
};
onPress("frames-remove", async () => {
  const f = state.frames && state.frames.frames[Number($("reference-select").value)];
  if (!f || !confirm(`Remove ${f.name} from the project's frames?`)) return;
  showFrames(await api("DELETE", P(`/frames/${f.index}`), undefined, {label: "removing the frame…"}));
});
$("reference-set").onclick = async () => {
  try {
    const fr = await api("POST", P("/reference"), {frame: Number($("reference-select").value)}, {label: "setting the reference…"});
    state.project.reference = fr.reference; showFrames(fr);
    state.parts = []; state.active = -1; state.puppet = null;
    await loadReference([]);
    showStep("template");
  } catch (e) { /* shown */ }
};

// ---- 2 template: painting -------------------------------------------------------------------
async function loadReference(savedParts) {
  const idx = state.frames.frames.findIndex((f) => f.name === state.frames.reference);
  state.ref = await loadImage(P(`/frames/${idx}.png?t=${Date.now()}`));
  state.W = state.ref.naturalWidth; state.H = state.ref.naturalHeight;
  const c = document.createElement("canvas"); c.width = state.W; c.height = state.H;
  const ctx = c.getContext("2d"); ctx.drawImage(state.ref, 0, 0);
  state.refData = ctx.getImageData(0, 0, state.W, state.H);
  const pc = $("paint-canvas");
  const scale = Math.min(640 / state.W, 640 / state.H, 4);
  pc.width = Math.round(state.W * scale); pc.height = Math.round(state.H * scale);
  resetView();
  state.parts = [];
  for (const [k, name] of savedParts.entries()) {  // the saved masks come back as layers to edit
    const part = newPart(name);
    try {
      const m = await loadImage(P(`/template/masks/${k}.png?t=${Date.now()}`));
      tintInto(part, m);
    } catch (e) { /* no saved mask */ }
  }
  state.active = state.parts.length - 1;
  clearHistory(); state.dirty = false;  // the layers as saved
  renderParts(); redrawPaint();
  setTimeout(primeFill, 0);
}
function newPart(name) {
  const c = document.createElement("canvas"); c.width = state.W; c.height = state.H;
  const used = new Set(state.parts.map((p) => p.colour.join()));
  const colour = PART_COLOURS.find((col) => !used.has(col.join())) || PART_COLOURS[state.parts.length % PART_COLOURS.length];
  const part = {name, colour, canvas: c, ctx: c.getContext("2d", {willReadFrequently: true})};
  state.parts.push(part);
  return part;
}
// a white-on-transparent mask image -> the part's colour on its layer
function tintInto(part, maskImage) {
  const ctx = part.ctx;
  ctx.clearRect(0, 0, state.W, state.H);
  ctx.drawImage(maskImage, 0, 0, state.W, state.H);
  ctx.globalCompositeOperation = "source-in";
  ctx.fillStyle = `rgb(${part.colour.join(",")})`; ctx.fillRect(0, 0, state.W, state.H);
  ctx.globalCompositeOperation = "source-over";
}
function renderParts() {
  invalidateLayers();
  const ol = $("part-list"); ol.innerHTML = "";
  state.parts.forEach((p, i) => {
    const li = document.createElement("li");
    li.draggable = true; li.dataset.index = String(i);
    li.className = i === state.active ? "active" : "";
    const sw = document.createElement("span"); sw.className = "swatch"; sw.style.background = `rgb(${p.colour.join(",")})`;
    const name = document.createElement("input"); name.value = p.name; name.size = 10; name.className = "part-name";
    name.onchange = () => { recordLayers(); p.name = name.value.trim(); };
    const up = document.createElement("button"); up.textContent = "↑"; up.title = "one step back (drawn earlier)";
    up.onclick = (e) => { e.stopPropagation(); movePart(i, i - 1); };
    const down = document.createElement("button"); down.textContent = "↓"; down.title = "one step to the front";
    down.onclick = (e) => { e.stopPropagation(); movePart(i, i + 1); };
    const del = document.createElement("button"); del.textContent = "×"; del.title = "delete this part";
    del.onclick = (e) => {
      e.stopPropagation(); recordLayers();
      state.parts.splice(i, 1); state.active = Math.min(state.active, state.parts.length - 1); renderParts(); redrawPaint();
    };
    const vis = document.createElement("button"); vis.className = "part-visible";
    vis.textContent = p.hidden ? "◌" : "◉"; vis.title = p.hidden ? "hidden while painting: show it" : "hide it while painting";
    vis.onclick = (e) => { e.stopPropagation(); p.hidden = !p.hidden; renderParts(); redrawPaint(); };
    const lock = document.createElement("button"); lock.className = "part-lock";
    lock.textContent = p.locked ? "locked" : "lock"; lock.title = p.locked ? "locked (not painted): unlock it" : "lock it (no painting on it)";
    lock.onclick = (e) => { e.stopPropagation(); p.locked = !p.locked; renderParts(); };
    li.append(sw, name, up, down, del, vis, lock);
    li.onclick = () => { state.active = i; renderParts(); redrawPaint(); };
    li.ondragstart = (e) => { e.dataTransfer.setData("text/plain", String(i)); };
    li.ondragover = (e) => e.preventDefault();
    li.ondrop = (e) => { e.preventDefault(); movePart(Number(e.dataTransfer.getData("text/plain")), i); };
    ol.appendChild(li);
  });
}
function movePart(from, to) {
  if (to < 0 || to >= state.parts.length || from === to) return;
  recordLayers();
  const activePart = state.parts[state.active];
  const [p] = state.parts.splice(from, 1); state.parts.splice(to, 0, p);
  state.active = state.parts.indexOf(activePart);
  renderParts(); redrawPaint();
}
$("part-add").onclick = () => {
  if (!state.ref) { showError("choose the reference frame first (step 1)"); return; }
  const name = $("part-name").value.trim() || `part${state.parts.length + 1}`;
  if (state.parts.some((p) => p.name === name)) { showError(`there is already a part named ${name}`); return; }
  recordLayers();
  newPart(name); state.active = state.parts.length - 1; $("part-name").value = "";
  renderParts(); redrawPaint();
};
function selectTool(tool) {
  state.tool = tool;
  for (const o of document.querySelectorAll("#tools button")) o.classList.toggle("active", o.dataset.tool === tool);
}
for (const b of document.querySelectorAll("#tools button")) b.onclick = () => selectTool(b.dataset.tool);
// the fill tolerance as a number 0..255; an empty or bad field goes back to its last good value
function fillTolerance() {
  const f = $("fill-tolerance"), v = Number(f.value);
  if (f.value.trim() === "" || !Number.isFinite(v) || v < 0 || v > 255) { f.value = f.dataset.good || "24"; return Number(f.value); }
  f.dataset.good = f.value;
  return v;
}
$("fill-tolerance").onchange = fillTolerance;
// the template was edited: the built puppet no longer matches it, and the edits are not saved yet
function templateChanged() {
  state.dirty = true;
  if (!state.puppet) return;
  state.puppet = null;
  $("puppet-info").textContent = "The template changed since the last build: Build puppet again to see the puppet.";
  $("puppet-warnings").innerHTML = ""; $("joint-list").innerHTML = "";
}
$("show-others").onchange = () => redrawPaint();

// the view of the template canvas: zoom 1 shows the whole reference; (x, y) is the reference
// pixel at the canvas's top-left corner (studio-edit.js zooms and pans it)
state.view = {zoom: 1, x: 0, y: 0};
function viewScale() { return $("paint-canvas").width / state.W * state.view.zoom; }  // canvas px per reference px
function redrawPaint() {
  const pc = $("paint-canvas"), ctx = pc.getContext("2d");
  ctx.setTransform(1, 0, 0, 1, 0, 0);
  ctx.clearRect(0, 0, pc.width, pc.height);
  if (!state.ref) return;
  const k = viewScale(), w = state.W * k, h = state.H * k;
  ctx.setTransform(1, 0, 0, 1, -state.view.x * k, -state.view.y * k);  // reference px * k, panned
  ctx.imageSmoothingEnabled = state.view.zoom < 2;  // zoomed in: the pixels as they are
  ctx.globalAlpha = 1; ctx.drawImage(state.ref, 0, 0, w, h);
  const {below, above} = composedLayers(), active = state.parts[state.active];
  if (below) ctx.drawImage(below, 0, 0, w, h);
  if (active && !active.hidden) { ctx.globalAlpha = 0.6; ctx.drawImage(active.canvas, 0, 0, w, h); ctx.globalAlpha = 1; }
  if (above) ctx.drawImage(above, 0, 0, w, h);
  if (state.lasso && state.lasso.length > 1) {
    ctx.strokeStyle = "#000"; ctx.setLineDash([4, 3]); ctx.beginPath();
    state.lasso.forEach(([x, y], j) => (j ? ctx.lineTo(x * k, y * k) : ctx.moveTo(x * k, y * k)));
    ctx.stroke(); ctx.setLineDash([]);
  }
  if (state.puppet) drawPuppet(ctx, k);
  ctx.setTransform(1, 0, 0, 1, 0, 0);
}
// the parts behind and in front of the selected one, each composed once into a layer of the
// reference's size (source-over is associative: the same picture), so that a stroke repaints
// four images, not one per part; renderParts (any change of the list, the selection, a part's
// visibility, an undo) composes them again. A stroke changes the selected part only.
const layerCache = {key: null, below: null, above: null};
function invalidateLayers() { layerCache.key = null; }
function composedLayers() {
  const key = `${state.active}|${state.parts.length}|${$("show-others").checked}|${state.W}x${state.H}`;
  if (layerCache.key === key) return layerCache;
  const compose = (from, to) => {
    const list = state.parts.slice(from, to).filter((p) => !p.hidden);
    if (!list.length || !$("show-others").checked) return null;
    const c = document.createElement("canvas"); c.width = state.W; c.height = state.H;
    const ctx = c.getContext("2d"); ctx.globalAlpha = 0.35;
    for (const p of list) ctx.drawImage(p.canvas, 0, 0);
    return c;
  };
  const k = Math.max(state.active, -1);
  Object.assign(layerCache, {key, below: compose(0, Math.max(k, 0)), above: compose(k + 1, state.parts.length)});
  return layerCache;
}
$("show-others").addEventListener("change", invalidateLayers);
// a pointer event -> reference pixels, through the zoom and pan
function refPoint(ev) {
  const pc = $("paint-canvas"), r = pc.getBoundingClientRect(), k = viewScale();
  return [(ev.clientX - r.left) / r.width * pc.width / k + state.view.x, (ev.clientY - r.top) / r.height * pc.height / k + state.view.y];
}
function dab(part, a, b, erase) {
  const ctx = part.ctx, size = Number($("brush-size").value) / viewScale();  // the size is in screen pixels
  ctx.globalCompositeOperation = erase ? "destination-out" : "source-over";
  ctx.strokeStyle = ctx.fillStyle = `rgb(${part.colour.join(",")})`;
  ctx.lineWidth = size; ctx.lineCap = ctx.lineJoin = "round";
  ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
  ctx.globalCompositeOperation = "source-over";
}
// the flat-coloured region of the reference under (x, y): a scanline flood fill within the
// tolerance, on typed arrays (a 512 px background region in a few milliseconds)
function fillRegion(part, x0, y0) {
  const {W, H} = state, d = state.refData.data, tol = fillTolerance();
  const s0 = (Math.floor(y0) * W + Math.floor(x0)) * 4;
  const r0 = d[s0], g0 = d[s0 + 1], b0 = d[s0 + 2], a0 = d[s0 + 3];
  const {inside, seen, stack, paint, paint32, scratch} = fillBuffers(W, H);  // 1: within tolerance of the seed colour
  for (let j = 0, i = 0; j < W * H; j++, i += 4) {
    inside[j] = Math.abs(d[i] - r0) <= tol && Math.abs(d[i + 1] - g0) <= tol && Math.abs(d[i + 2] - b0) <= tol &&
      Math.abs(d[i + 3] - a0) <= tol ? 1 : 0;
  }
  seen.fill(0);
  let top = 0, x1 = W, x2 = -1, y1 = H, y2 = -1;  // the region's bounding box
  stack[top++] = Math.floor(y0) * W + Math.floor(x0);
  while (top > 0) {
    const j = stack[--top];
    if (seen[j]) continue;
    const y = (j / W) | 0, row = y * W;
    let l = j - row, r = l;
    while (l > 0 && inside[row + l - 1] && !seen[row + l - 1]) l--;
    while (r < W - 1 && inside[row + r + 1] && !seen[row + r + 1]) r++;
    if (l < x1) x1 = l;
    if (r > x2) x2 = r;
    if (y < y1) y1 = y;
    if (y > y2) y2 = y;
    for (let x = l; x <= r; x++) {
      seen[row + x] = 1;
      if (y > 0 && inside[row - W + x] && !seen[row - W + x] && (x === l || !inside[row - W + x - 1])) stack[top++] = row - W + x;
      if (y < H - 1 && inside[row + W + x] && !seen[row + W + x] && (x === l || !inside[row + W + x - 1])) stack[top++] = row + W + x;
    }
  }
  // the region in the part's colour on a transparent scratch layer, drawn over the part (no read of the part)
  const [cr, cg, cb] = part.colour, rgba = new Uint8Array([cr, cg, cb, 255]), colour = new Uint32Array(rgba.buffer)[0];
  if (x2 < 0) return;
  for (let y = y1; y <= y2; y++) for (let j = y * W + x1, e = y * W + x2; j <= e; j++) paint32[j] = seen[j] ? colour : 0;
  const w = x2 - x1 + 1, h = y2 - y1 + 1;  // only the box is written and drawn
  scratch.getContext("2d").putImageData(paint, 0, 0, x1, y1, w, h);
  part.ctx.drawImage(scratch, x1, y1, w, h, x1, y1, w, h);
}
// a fill on a throwaway layer once the reference is loaded: the first fill of the user then
// runs compiled, with its arrays made (a cold first fill of 512 px took about 75 ms, the next ones 2-15)
function primeFill() {
  if (!state.ref) return;
  const c = document.createElement("canvas"); c.width = state.W; c.height = state.H;
  fillRegion({ctx: c.getContext("2d"), colour: [0, 0, 0]}, 0, 0);
}
// the fill's work arrays, kept between fills of one reference size
let fillCache = null;
function fillBuffers(W, H) {
  if (!fillCache || fillCache.W !== W || fillCache.H !== H) {
    const paint = new ImageData(W, H), scratch = document.createElement("canvas");
    scratch.width = W; scratch.height = H;
    fillCache = {W, H, inside: new Uint8Array(W * H), seen: new Uint8Array(W * H), stack: new Int32Array(W * H + 1),
                 paint, paint32: new Uint32Array(paint.data.buffer), scratch};
  }
  return fillCache;
}
function fillLasso(part, pts) {
  const ctx = part.ctx;
  ctx.fillStyle = `rgb(${part.colour.join(",")})`;
  ctx.beginPath(); pts.forEach(([x, y], j) => (j ? ctx.lineTo(x, y) : ctx.moveTo(x, y))); ctx.closePath(); ctx.fill();
}
// repaint after a stroke; record the time from the pointer event to the repainted canvas, and to
// the next frame the browser shows (what the user sees)
function timed(t0) {
  redrawPaint();
  const st = window.studioStats;
  if (st.flush) $("paint-canvas").getContext("2d").getImageData(0, 0, 1, 1);  // benchmarks: force the raster now
  st.strokeMs.push(performance.now() - t0);
  requestAnimationFrame(() => { st.frameMs = st.frameMs || []; st.frameMs.push(performance.now() - t0); });
  if (st.strokeMs.length > 5000) { st.strokeMs.shift(); st.frameMs.shift(); }
}
const paintCanvas = $("paint-canvas");
paintCanvas.addEventListener("pointerdown", (ev) => {
  if (startPan(ev)) return;  // space-drag or the middle button: the view moves, nothing is painted
  if (ev.button !== 0 || !state.ref) return;
  const t0 = performance.now();
  const pt = refPoint(ev);
  if (ev.shiftKey && state.puppet) { addJointAt(pt); return; }
  const joint = jointUnder(pt);
  if (joint) { state.jointDrag = joint; paintCanvas.setPointerCapture(ev.pointerId); return; }
  if (toggleJointAt(pt)) return;
  const part = state.parts[state.active];
  if (!part) { showError("add a part first (right), then paint it"); return; }
  if (part.locked) { showError(`${part.name} is locked: unlock it in the list of parts to paint it`); return; }
  paintCanvas.setPointerCapture(ev.pointerId);
  if (state.tool === "lasso") { state.lasso = [pt]; timed(t0); return; }
  recordPixels(part);  // undo takes the stroke or the fill back; the built mesh is out of date
  if (state.tool === "fill") { fillRegion(part, pt[0], pt[1]); timed(t0); return; }
  state.stroke = pt; dab(part, pt, pt, state.tool === "eraser"); timed(t0);
});
paintCanvas.addEventListener("pointermove", (ev) => {
  if (movePan(ev)) return;
  if (state.jointDrag) { moveJointDrag(refPoint(ev)); return; }
  if (!state.stroke && !state.lasso) return;
  const t0 = performance.now(), pt = refPoint(ev);
  if (state.lasso) { state.lasso.push(pt); timed(t0); return; }
  dab(state.parts[state.active], state.stroke, pt, state.tool === "eraser"); state.stroke = pt; timed(t0);
});
const endStroke = () => {
  endPan();
  if (state.jointDrag) { endJointDrag(); return; }
  if (state.lasso) {
    const part = state.parts[state.active];
    if (state.lasso.length > 2 && part) { recordPixels(part); fillLasso(part, state.lasso); }
    state.lasso = null; redrawPaint();
  }
  state.stroke = null;
};
paintCanvas.addEventListener("pointerup", endStroke);
paintCanvas.addEventListener("pointercancel", endStroke);

// ---- 2 template: import, save, build, joints ------------------------------------------------
function maskDataURL(part) {  // the part's layer as a white-on-transparent mask
  const c = document.createElement("canvas"); c.width = state.W; c.height = state.H;
  const ctx = c.getContext("2d"); ctx.drawImage(part.canvas, 0, 0);
  ctx.globalCompositeOperation = "source-in"; ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, state.W, state.H);
  return c.toDataURL("image/png");
}
function hasPaint(part) {
  const a = part.ctx.getImageData(0, 0, state.W, state.H).data;
  for (let i = 3; i < a.length; i += 4) if (a[i]) return true;
  return false;
}
// an import replaces the layers: asked first when some are painted (undo brings them back)
function mayReplaceLayers() {
  const painted = state.parts.filter(hasPaint);
  if (!painted.length) return true;
  return confirm(`Importing replaces the ${state.parts.length} parts on the page (${state.parts.map((p) => p.name).join(", ")}). ` +
                 "Replace them? (Undo brings them back.)");
}
async function importParts(doc) {
  recordLayers();  // undo: the layers before the import; the built puppet is out of date
  state.parts = [];
  for (const p of doc.parts) tintInto(newPart(p.name), await loadImage(p.mask));
  state.active = state.parts.length - 1;
  renderParts(); redrawPaint();
}
onPress("import-load", async () => {
  if (!state.ref) { showError("choose the reference frame first (step 1)"); return; }
  if (!mayReplaceLayers()) return;
  await importParts(await api("POST", P("/template/import"), {path: $("import-path").value, order: $("import-order").value || null}, {label: "importing…"}));
});
$("import-upload").onchange = async (ev) => {
  const file = ev.target.files[0]; ev.target.value = "";
  if (!file || !mayReplaceLayers()) return;
  const order = $("import-order").value ? `?order=${enc($("import-order").value)}` : "";
  try {
    await importParts(await api("POST", P(`/template/upload${order}`), undefined, {raw: file, label: "importing…",
      headers: {"Content-Type": "application/octet-stream", "X-Filename": enc(safeName(file.name))}}));
  } catch (e) { /* shown */ }
};
async function saveAndBuild(joints) {
  if (!state.parts.length) { showError("paint at least one part first"); return; }
  if (state.project.has_run && !confirm("This project has a trained run. A new build changes the puppet, but the run and " +
      "its posing page keep the puppet they were trained on until you Start over in step 3. Build anyway?")) return;
  await api("POST", P("/template"), {parts: state.parts.map((p) => ({name: p.name, mask: maskDataURL(p)}))}, {label: "saving the template…"});
  state.dirty = false;
  const tv = Number($("target-vertices").value) || null;
  const r = await api("POST", P("/puppet"), {joints, target_vertices: tv}, {label: "building the puppet…"});
  showBuilt(r);
}
// a built puppet (just built, or the saved one of a reopened project): mesh, joints, counts, warnings
function showBuilt(r) {
  state.puppet = r; state.jointEdits = (r.joints_file && r.joints_file.joints) || [];
  state.project.has_puppet = true;
  if (r.target_vertices) $("target-vertices").value = String(r.target_vertices);
  showPuppetInfo(); redrawPaint();
}
onPress("build", () => saveAndBuild(null));
function showPuppetInfo() {
  const i = state.puppet.info;
  $("puppet-info").innerHTML = "";
  $("puppet-info").append(`${i.parts.length} parts, ${i.vertices} vertices, ${i.triangles} triangles, ${i.joints.length} joints` +
    (i.suggested_joints.length ? `, ${i.suggested_joints.length} suggested (hollow: click to make a joint)` : "") +
    ". Click a joint to release it, drag it to move it, shift-click where two parts overlap to add one" +
    (state.released.length ? ", click a dashed one to make it again." : "."));
  const ul = $("puppet-warnings"); ul.innerHTML = "";
  for (const w of i.warnings) { const li = document.createElement("li"); li.textContent = w; ul.appendChild(li); }
  const jl = $("joint-list"); jl.innerHTML = "";  // each joint by its two parts (drag one on the canvas to move it)
  for (const [a, b, x, y] of i.joints) {
    const li = document.createElement("li"); li.textContent = `${a} – ${b} at (${x.toFixed(0)}, ${y.toFixed(0)})`; jl.appendChild(li);
  }
  const cmd = $("build-command"); cmd.hidden = false;
  cmd.textContent = `saved in the project's folder: ${state.project.folder}/template/ (reference.png, masks/, joints.json, ` +
    "BUILD.txt: the command that rebuilds this puppet)";
}
function drawPuppet(ctx, k) {
  const {vertices: v, faces, vertex_part: vp} = state.puppet.mesh;
  ctx.lineWidth = 0.7;
  for (let p = 0; p < state.puppet.info.parts.length; p++) {
    const col = (state.parts[p] || {colour: [0, 0, 0]}).colour;
    ctx.strokeStyle = `rgba(${col.join(",")},0.9)`; ctx.beginPath();
    for (const [a, b, c] of faces) {
      if (vp[a] !== p) continue;
      ctx.moveTo(v[a][0] * k, v[a][1] * k); ctx.lineTo(v[b][0] * k, v[b][1] * k); ctx.lineTo(v[c][0] * k, v[c][1] * k); ctx.closePath();
    }
    ctx.stroke();
  }
  const drag = state.jointDrag && state.jointDrag.moved ? state.jointDrag : null;
  for (const [a, b, x0, y0] of state.puppet.info.joints) {
    const dragged = drag && drag.parts[0] === a && drag.parts[1] === b;
    const [x, y] = dragged ? drag.at : [x0, y0];
    ctx.fillStyle = dragged ? "#7c7" : "#0a0"; ctx.strokeStyle = "#fff"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.arc(x * k, y * k, 7, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
    label(ctx, `${a}–${b}`, x * k + 10, y * k - 8);
  }
  for (const s of state.puppet.info.suggested_joints) {
    ctx.strokeStyle = "#e67e00"; ctx.lineWidth = 2.5;
    ctx.beginPath(); ctx.arc(s.at[0] * k, s.at[1] * k, 7, 0, 2 * Math.PI); ctx.stroke();
  }
  for (const r of state.released) {  // joints released on this page: click to make them again
    ctx.strokeStyle = "#c81e1e"; ctx.lineWidth = 2; ctx.setLineDash([3, 2]);
    ctx.beginPath(); ctx.arc(r.at[0] * k, r.at[1] * k, 7, 0, 2 * Math.PI); ctx.stroke(); ctx.setLineDash([]);
  }
}
// a joint's name on the canvas, dark on a light halo (read on any drawing)
function label(ctx, text, x, y) {
  ctx.font = "12px system-ui"; ctx.lineWidth = 3; ctx.strokeStyle = "rgba(255,255,255,0.9)"; ctx.strokeText(text, x, y);
  ctx.fillStyle = "#063"; ctx.fillText(text, x, y);
}
// a joint under a press: a drag moves it (an edit "at" the new place), a click releases it
function jointUnder(pt) {
  if (!state.puppet) return null;
  const tol = 10 * state.W / paintCanvas.getBoundingClientRect().width / state.view.zoom;
  const j = state.puppet.info.joints.find(([, , x, y]) => Math.hypot(x - pt[0], y - pt[1]) < tol);
  return j ? {parts: [j[0], j[1]], from: [j[2], j[3]], at: [j[2], j[3]], moved: false, tol} : null;
}
function moveJointDrag(pt) {
  const g = state.jointDrag;
  g.at = pt; g.moved = g.moved || Math.hypot(pt[0] - g.from[0], pt[1] - g.from[1]) > g.tol / 3;
  redrawPaint();
}
function endJointDrag() {
  const g = state.jointDrag; state.jointDrag = null;
  if (!g.moved) { toggleJointAt(g.from); return; }
  const same = (a, b) => (a[0] === b[0] && a[1] === b[1]) || (a[0] === b[1] && a[1] === b[0]);
  const edits = state.jointEdits.filter((e) => !same(e.parts, g.parts));
  edits.push({parts: g.parts, at: [Math.round(g.at[0] * 10) / 10, Math.round(g.at[1] * 10) / 10]});
  saveAndBuild(edits).catch(() => {});
}
// shift-click where two parts overlap: a joint of those two there (the selected part and the
// front-most other one under the point)
function addJointAt(pt) {
  const x = Math.floor(pt[0]), y = Math.floor(pt[1]);
  const under = state.parts.filter((p) => p.ctx.getImageData(x, y, 1, 1).data[3] > 0).reverse();  // front first
  const active = state.parts[state.active];
  const pair = under.includes(active) ? [active, under.find((p) => p !== active)] : under.slice(0, 2);
  if (pair.length < 2 || !pair[1]) { showError("a joint joins two parts: shift-click where two parts overlap"); return; }
  const names = pair.map((p) => p.name), same = (e) => e.parts.includes(names[0]) && e.parts.includes(names[1]);
  const edits = state.jointEdits.filter((e) => !same(e));
  edits.push({parts: names, at: [Math.round(pt[0] * 10) / 10, Math.round(pt[1] * 10) / 10]});
  state.released = state.released.filter((r) => !(r.parts.includes(names[0]) && r.parts.includes(names[1])));
  saveAndBuild(edits).catch(() => {});
}
// clicking a joint releases it, clicking a suggestion makes it: the edits go to template/joints.json.
// Returns true when the press hit a joint (and so paints nothing).
function toggleJointAt(pt) {
  if (!state.puppet) return false;
  const tol = 10 * state.W / paintCanvas.getBoundingClientRect().width / state.view.zoom;
  const same = (a, b) => (a[0] === b[0] && a[1] === b[1]) || (a[0] === b[1] && a[1] === b[0]);
  for (const [a, b, x, y] of state.puppet.info.joints) {
    if (Math.hypot(x - pt[0], y - pt[1]) < tol) {
      const edits = state.jointEdits.filter((e) => !same(e.parts, [a, b]));
      edits.push({parts: [a, b], remove: true});
      state.released.push({parts: [a, b], at: [x, y]});
      saveAndBuild(edits).catch(() => {}); return true;
    }
  }
  for (const r of state.released) {
    if (Math.hypot(r.at[0] - pt[0], r.at[1] - pt[1]) < tol) {
      state.released = state.released.filter((q) => q !== r);
      saveAndBuild(state.jointEdits.filter((e) => !same(e.parts, r.parts))).catch(() => {}); return true;
    }
  }
  for (const sg of state.puppet.info.suggested_joints) {
    if (Math.hypot(sg.at[0] - pt[0], sg.at[1] - pt[1]) < tol) {
      const edits = state.jointEdits.filter((e) => !same(e.parts, sg.parts));
      edits.push({parts: sg.parts, at: sg.at});
      saveAndBuild(edits).catch(() => {}); return true;
    }
  }
  return false;
}

// ---- 3 train --------------------------------------------------------------------------------
// the training fields start at train's own defaults (GET api/studio: train_defaults), once
function fillTrainDefaults(d) {
  if (!d || state.trainDefaultsFilled) return;
  state.trainDefaultsFilled = true;
  $("train-steps").value = d.steps; $("train-batch").value = d.batch_size; $("train-search").checked = d.search;
  $("train-augment").value = d.pose_augment; $("train-refine-steps").value = d.refine_steps;
}
function trainBody(replace) {
  return {steps: Number($("train-steps").value), batch_size: Number($("train-batch").value), search: $("train-search").checked,
          pose_augment: Number($("train-augment").value), stage: $("train-stage").value,
          refine_steps: $("train-stage").value === "all" ? Number($("train-refine-steps").value) || null : null, replace};
}
async function startTraining(replace) {
  const st = await api("POST", P("/train"), trainBody(replace), {label: "starting the training job…"});
  showTrain(st); startPolling();
}
onPress("train-start", () => startTraining(false));
// the time a job would take here: a few steps timed by the server (not guessed)
onPress("train-estimate", async () => {
  $("estimate-note").textContent = "timing a few steps on this machine…";
  try {
    const e = await api("POST", P("/train/estimate"), trainBody(false), {label: "timing a few training steps…"});
    $("estimate-note").textContent = `about ${fmtTime(e.estimate_seconds)} for ${e.steps} steps at ${e.canvas_size} px, ` +
      `batch ${e.batch_size}, on this machine (measured: ${e.measured_steps} steps at ${e.seconds_per_step.toFixed(2)} s each, ` +
      `${fmtTime(e.start_seconds)} to start)` + (e.search ? "; the limb search adds to it" : "") +
      ". Another job on the machine slows it.";
  } catch (err) { $("estimate-note").textContent = ""; throw err; }
});
onPress("train-restart", async () => {
  if (!confirm("Delete this project's run and train from the start (with the settings above)?")) return;
  await startTraining(true);
});
onPress("train-more", async () => {
  const steps = Number($("train-more-steps").value);
  if (!(steps >= 1)) { showError("how many more steps? a whole number of 1 or more"); return; }
  showTrain(await api("POST", P("/train/more"), {steps}, {label: "starting the training job…"})); startPolling();
});
onPress("train-stop", async () => showTrain(await api("POST", P("/train/stop"), undefined, {label: "stopping after this step…"})));
onPress("train-resume", async () => { showTrain(await api("POST", P("/train/resume"), undefined, {label: "resuming…"})); startPolling(); });
// presets: train's defaults, a quick look (a tenth of the steps, no limb search) and the best
// (three times the steps); each says what it is for
const PRESET_HELP = {
  "": "the settings below as they are",
  quick: "a quick look: a tenth of the default steps, no limb search — minutes; the poses are rough (undertrained)",
  default: "train's defaults: what `neuralpuppet train` does",
  best: "the best: three times the default steps, with the limb search — about three times as long",
};
function presetSettings(name) {
  const d = state.studio && state.studio.train_defaults;
  if (!d || !name) return null;
  if (name === "quick") return {...d, steps: Math.max(50, Math.round(d.steps / 10)), search: false};
  if (name === "best") return {...d, steps: d.steps * 3, search: true};
  return {...d};
}
$("train-preset").onchange = () => {
  const name = $("train-preset").value;
  $("preset-help").textContent = PRESET_HELP[name];
  const s = presetSettings(name);
  if (s) showTrainSettings({...s, stage: $("train-stage").value});
};
for (const id of ["train-steps", "train-batch", "train-search", "train-augment"]) {
  $(id).addEventListener("input", () => { $("train-preset").value = ""; $("preset-help").textContent = PRESET_HELP[""]; });
}
// the fields as a job was started (project.json "train"), or train's defaults for a project without one
function showTrainSettings(s) {
  if (!s) return;
  const set = (id, v) => { if (v !== undefined && v !== null) $(id).value = String(v); };
  set("train-steps", s.steps); set("train-batch", s.batch_size); set("train-augment", s.pose_augment);
  set("train-stage", s.stage); set("train-refine-steps", s.refine_steps);
  if (s.search !== undefined) $("train-search").checked = !!s.search;
}
function startPolling() {
  stopPolling();
  state.poll = setInterval(async () => {
    if (!state.project) return stopPolling();
    try { showTrain(await api("GET", P("/train"), undefined, {quiet: true, label: "…"})); } catch (e) { /* transient */ }
  }, 1000);
}
function stopPolling() { if (state.poll) clearInterval(state.poll); state.poll = null; }
function fmtTime(s) { if (s == null) return "?"; s = Math.round(s); return s >= 60 ? `${Math.floor(s / 60)} min ${s % 60} s` : `${s} s`; }
function showTrain(st) {
  const p = st.progress, running = st.state === "running";
  setDisabled($("train-start"), running || (state.project && state.project.has_run) || st.state !== "none");
  setDisabled($("train-stop"), !running);
  setDisabled($("train-resume"), running || !(st.state === "stopped" || (st.state === "failed" && p)));
  setDisabled($("train-restart"), running || st.state === "none");
  $("train-more-box").hidden = st.state !== "done" || !p || p.stage === "refine";
  const bar = $("train-progress");
  if (p) {
    bar.max = p.steps; bar.value = p.step;
    const stage = p.stage === "refine" ? "refinement" : "deformation";
    $("train-text").textContent = `${st.state}: step ${p.step} of ${p.steps} · ${fmtTime(p.seconds)}` +
      (running ? ` · about ${fmtTime(p.eta_seconds)} left` : "") + ` (${stage} stage)`;
    $("preview-caption").textContent = p.stage === "refine"
      ? "latest preview of the refinement stage: input | rendered | generated"
      : "latest preview: input | rendering | wireframe (train, then test frames)";
    drawLosses(p);
    const shown = `${p.stage}:${p.step}`;
    if (shown !== state.lastPreviewStep) {
      state.lastPreviewStep = shown;
      const img = $("train-preview");
      img.onload = () => window.studioStats.previews.push({step: p.step, at: performance.now()});
      img.src = P(`/train/preview.png?stage=${p.stage}&step=${p.step}`);
    }
  } else {
    bar.value = 0; $("train-text").textContent = st.state === "running" ? "starting (loading frames, splitting)…" : st.state === "none" ? "not started" : st.state;
  }
  if (st.state === "failed") showError(`training failed: ${st.error}`);
  $("train-log").textContent = (st.log || []).join("\n");
  if (!running) {
    stopPolling();
    const hasRun = st.state === "done" || st.state === "stopped";
    if (state.project) { state.project.has_run = hasRun || state.project.has_run; updatePoseLink(hasRun); }
  } else updatePoseLink(false);
}
// a note when the total loss rises in the first third of training (by a fifth or more over its start)
function lossRiseNote(p) {
  const L = (p.losses || []).filter((r) => r[1] != null && r[1] > 0);
  if (L.length < 4) return "";
  const start = L[0][1], early = L.filter((r) => r[0] <= p.steps / 3);
  const peak = early.reduce((m, r) => (r[1] > m[1] ? r : m), L[0]);
  if (peak[1] < start * 1.2) return "";
  return `The loss rose early (step ${peak[0]}): that is usual at the start, while the learning rate warms up and ` +
    "the poses of the limbs are searched; judge the run by where the loss goes later, and by the preview.";
}
function drawLosses(p) {
  $("loss-note").textContent = lossRiseNote(p);
  const c = $("loss-canvas"), ctx = c.getContext("2d"), L = p.losses;
  ctx.clearRect(0, 0, c.width, c.height);
  ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, c.width, c.height);
  if (!L.length) return;
  const vals = L.flatMap((r) => r.slice(1)).filter((v) => v != null && v > 0);
  if (!vals.length) return;
  const lo = Math.log10(Math.min(...vals)), hi = Math.log10(Math.max(...vals)) + 1e-9, pad = 30;
  const X = (s) => pad + (s / Math.max(1, p.steps)) * (c.width - pad - 8);
  const Y = (v) => c.height - pad - (Math.log10(v) - lo) / (hi - lo || 1) * (c.height - pad - 8);
  ctx.strokeStyle = "#ccc"; ctx.strokeRect(pad, 8, c.width - pad - 8, c.height - pad - 8);
  ctx.fillStyle = "#666"; ctx.font = "11px system-ui";
  ctx.fillText(`${10 ** hi >= 100 ? (10 ** hi).toFixed(0) : (10 ** hi).toPrecision(2)}`, 2, 16);
  ctx.fillText(`${10 ** lo >= 100 ? (10 ** lo).toFixed(0) : (10 ** lo).toPrecision(2)}`, 2, c.height - pad);
  ctx.fillText(`step ${p.steps}`, c.width - 60, c.height - 10);
  p.keys.forEach((key, j) => {
    ctx.strokeStyle = ["#1f77b4", "#ff7f0e"][j % 2]; ctx.lineWidth = 1.5; ctx.beginPath();
    let first = true;
    for (const r of L) { const v = r[j + 1]; if (v == null || v <= 0) continue; first ? ctx.moveTo(X(r[0]), Y(v)) : ctx.lineTo(X(r[0]), Y(v)); first = false; }
    ctx.stroke(); ctx.fillStyle = ctx.strokeStyle; ctx.fillText(key, pad + 8 + 50 * j, 22);
  });
}

// ---- 4 keypoints ----------------------------------------------------------------------------
async function openKeypoints() {
  if (!state.frames) { showError("load the frames first (step 1)"); return; }
  const doc = await api("GET", P("/keypoints"), undefined, {label: "loading keypoints…"});
  const kp = state.kp;
  kp.points = doc.points.map((p) => (typeof p === "string" ? p : p.name));
  kp.frames = doc.frames || {};
  const sel = $("kp-frame"); sel.innerHTML = "";
  for (const f of state.frames.frames) sel.add(new Option(`${f.index}: ${f.name}${kp.frames[f.name] && Object.keys(kp.frames[f.name]).length ? " ✓" : ""}`, String(f.index)));
  sel.value = String(kp.frame);
  await showKeypointFrame(kp.frame);
}
async function showKeypointFrame(i) {
  const kp = state.kp;
  kp.frame = i; $("kp-frame").value = String(i);
  kp.image = await loadImage(P(`/frames/${i}.png`));
  const c = $("kp-canvas"), s = Math.min(640 / kp.image.naturalWidth, 640 / kp.image.naturalHeight, 4);
  c.width = Math.round(kp.image.naturalWidth * s); c.height = Math.round(kp.image.naturalHeight * s);
  renderKeypoints();
}
function frameName() { return state.frames.frames[state.kp.frame].name; }
function renderKeypoints() {
  const kp = state.kp, c = $("kp-canvas"), ctx = c.getContext("2d");
  if (!kp.image) return;
  const k = c.width / kp.image.naturalWidth, row = kp.frames[frameName()] || {};
  ctx.clearRect(0, 0, c.width, c.height); ctx.drawImage(kp.image, 0, 0, c.width, c.height);
  kp.points.forEach((n, j) => {
    const v = row[n]; if (!v) return;
    const hidden = v.length === 3 && v[2] === 0, colour = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd"][j % 5];
    ctx.beginPath(); ctx.arc(v[0] * k, v[1] * k, 6, 0, 2 * Math.PI);
    if (hidden) {  // hollow and dashed, in the point's colour on a dark ring: seen on white and on dark
      ctx.strokeStyle = "#222"; ctx.lineWidth = 4; ctx.stroke();
      ctx.strokeStyle = colour; ctx.lineWidth = 2; ctx.setLineDash([3, 2]); ctx.stroke(); ctx.setLineDash([]);
      if (j === kp.selected) { ctx.beginPath(); ctx.arc(v[0] * k, v[1] * k, 9, 0, 2 * Math.PI); ctx.strokeStyle = "#000"; ctx.lineWidth = 1.5; ctx.stroke(); }
    } else {
      ctx.fillStyle = colour; ctx.strokeStyle = j === kp.selected ? "#000" : "#fff"; ctx.lineWidth = 2;
      ctx.fill(); ctx.stroke();
    }
    ctx.fillStyle = "#000"; ctx.font = "12px system-ui"; ctx.fillText(n + (hidden ? " (hidden)" : ""), v[0] * k + 8, v[1] * k - 8);
  });
  const ol = $("kp-list"); ol.innerHTML = "";
  kp.points.forEach((n, j) => {
    const li = document.createElement("li"); li.className = j === kp.selected ? "active" : "";
    const v = row[n];
    const hid = document.createElement("input"); hid.type = "checkbox"; hid.title = "hidden in this frame"; hid.disabled = !v;
    hid.checked = !!(v && v.length === 3 && v[2] === 0);
    hid.onchange = (e) => { e.stopPropagation(); row[n] = hid.checked ? [v[0], v[1], 0] : [v[0], v[1]]; kp.frames[frameName()] = row; renderKeypoints(); };
    const lab = document.createElement("label"); lab.append(hid, " hidden");
    lab.onclick = (e) => e.stopPropagation();  // not a click on the row (that re-renders the list)
    const del = document.createElement("button"); del.textContent = "×"; del.title = "remove from this frame";
    del.onclick = (e) => { e.stopPropagation(); delete row[n]; renderKeypoints(); };
    li.append(`${n} ${v ? `(${v[0].toFixed(1)}, ${v[1].toFixed(1)})` : "— click to place"} `, lab, del);
    li.onclick = () => { kp.selected = j; renderKeypoints(); };
    ol.appendChild(li);
  });
}
function kpPoint(ev) {
  const c = $("kp-canvas"), r = c.getBoundingClientRect(), im = state.kp.image;
  return [Math.round((ev.clientX - r.left) / r.width * im.naturalWidth * 10) / 10, Math.round((ev.clientY - r.top) / r.height * im.naturalHeight * 10) / 10];
}
$("kp-canvas").addEventListener("pointerdown", (ev) => {
  const kp = state.kp;
  if (!kp.image) return;
  if (!kp.points.length) { showError("add a point name first (right)"); return; }
  const pt = kpPoint(ev), name = frameName(), row = kp.frames[name] = kp.frames[name] || {};
  const tol = 10 * kp.image.naturalWidth / $("kp-canvas").getBoundingClientRect().width;
  const near = kp.points.findIndex((n) => row[n] && Math.hypot(row[n][0] - pt[0], row[n][1] - pt[1]) < tol);
  if (near >= 0) kp.selected = near;
  const n = kp.points[kp.selected], hidden = row[n] && row[n].length === 3;
  row[n] = hidden ? [pt[0], pt[1], 0] : pt;
  kp.drag = n; $("kp-canvas").setPointerCapture(ev.pointerId);
  $("kp-saved").textContent = "not saved";
  renderKeypoints();
});
$("kp-canvas").addEventListener("pointermove", (ev) => {
  const kp = state.kp; if (!kp.drag) return;
  const pt = kpPoint(ev), row = kp.frames[frameName()], old = row[kp.drag];
  row[kp.drag] = old.length === 3 ? [pt[0], pt[1], 0] : pt; renderKeypoints();
});
$("kp-canvas").addEventListener("pointerup", () => {
  const kp = state.kp;
  if (kp.drag && kp.selected < kp.points.length - 1 && !(kp.frames[frameName()] || {})[kp.points[kp.selected + 1]]) kp.selected += 1;  // next point
  kp.drag = null; renderKeypoints();
});
$("kp-add").onclick = () => {
  const n = $("kp-name").value.trim();
  if (!n) return;
  if (state.kp.points.includes(n)) { showError(`there is already a point named ${n}`); return; }
  state.kp.points.push(n); state.kp.selected = state.kp.points.length - 1; $("kp-name").value = ""; renderKeypoints();
};
$("kp-frame").onchange = () => showKeypointFrame(Number($("kp-frame").value)).catch(() => {});
$("kp-prev").onclick = () => { if (state.kp.frame > 0) showKeypointFrame(state.kp.frame - 1).catch(() => {}); };
$("kp-next").onclick = () => { if (state.kp.frame < state.frames.count - 1) showKeypointFrame(state.kp.frame + 1).catch(() => {}); };
$("kp-copy").onclick = () => {  // the nearest earlier annotated frame's points, to move into place
  const kp = state.kp;
  for (let i = kp.frame - 1; i >= 0; i--) {
    const row = kp.frames[state.frames.frames[i].name];
    if (row && Object.keys(row).length) { kp.frames[frameName()] = JSON.parse(JSON.stringify(row)); renderKeypoints(); return; }
  }
  showError("no earlier frame has points yet");
};
$("kp-save").onclick = async () => {
  const kp = state.kp, frames = {};
  for (const [f, row] of Object.entries(kp.frames)) if (Object.keys(row).length) frames[f] = row;
  try {
    const r = await api("PUT", P("/keypoints"), {points: kp.points, frames}, {label: "saving keypoints…"});
    $("kp-saved").textContent = `saved ${r.points} points on ${r.frames} frames to ${r.saved}`;
  } catch (e) { /* shown */ }
};

// ---- start-up -------------------------------------------------------------------------------
(async function start() {
  try {
    await showStart();
    const name = new URLSearchParams(location.search).get("project");
    if (name) await openProject(name);
  } catch (e) { /* shown */ }
})();
