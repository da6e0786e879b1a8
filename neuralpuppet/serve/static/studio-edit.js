// neuralpuppet studio: editing the template — undo / redo, zoom and pan, keyboard shortcuts, and
// the warning before unsaved edits are lost. Plain JavaScript, loaded after studio.js (it uses its `state`,
// renderParts, redrawPaint, selectTool and templateChanged).
"use strict";

// ---- undo / redo ------------------------------------------------------------------------------
// Each edit is recorded just before it is made: "pixels" (a stroke, fill or lasso on one part:
// its layer's pixels) or "layers" (add, delete, reorder, rename, import: the list of parts and
// their names; the parts' canvases are kept by reference).
const templateEdits = {undo: [], redo: [], limit: 60};

function layersSnapshot() {
  return {parts: state.parts.slice(), names: state.parts.map((p) => p.name), active: state.active};
}
function restoreLayers(s) {  // a part's hidden and locked flags are the view's, not undone
  state.parts = s.parts.slice();
  s.parts.forEach((p, i) => { p.name = s.names[i]; });
  state.active = s.active;
}
// a layer's pixels as a canvas copy (a copy keeps them as they are, premultiplied: faster than
// getImageData at the start of each stroke, and exact)
function layerPixels(part) {
  const c = document.createElement("canvas"); c.width = state.W; c.height = state.H;
  c.getContext("2d").drawImage(part.canvas, 0, 0);
  return c;
}
function putLayerPixels(part, copy) {
  const ctx = part.ctx;
  ctx.save(); ctx.globalCompositeOperation = "copy"; ctx.drawImage(copy, 0, 0); ctx.restore();
}

function pushEdit(edit) {
  templateEdits.undo.push(edit);
  if (templateEdits.undo.length > templateEdits.limit) templateEdits.undo.shift();
  templateEdits.redo = [];
  templateChanged();
}
function recordPixels(part) { pushEdit({kind: "pixels", part, before: layerPixels(part), after: null}); }
function recordLayers() { pushEdit({kind: "layers", before: layersSnapshot(), after: null}); }
function clearHistory() { templateEdits.undo = []; templateEdits.redo = []; }

function applyEdit(edit, which) {
  if (edit.kind === "pixels") {
    if (which === "before") edit.after = layerPixels(edit.part);
    putLayerPixels(edit.part, edit[which]);
  } else {
    if (which === "before") edit.after = layersSnapshot();
    restoreLayers(edit[which]);
  }
  templateChanged();
  renderParts(); redrawPaint();
}
function undo() {
  const edit = templateEdits.undo.pop();
  if (!edit) return false;
  applyEdit(edit, "before"); templateEdits.redo.push(edit);
  return true;
}
function redo() {
  const edit = templateEdits.redo.pop();
  if (!edit) return false;
  applyEdit(edit, "after"); templateEdits.undo.push(edit);
  return true;
}

// ---- zoom and pan of the template canvas ---------------------------------------------------------
// The wheel zooms about the pointer (1x to 16x); space-drag or the middle button pans; 0 fits.
const MAX_ZOOM = 16;
function clampView() {
  const v = state.view, span = (n) => n - n / v.zoom;
  v.zoom = Math.min(MAX_ZOOM, Math.max(1, v.zoom));
  v.x = Math.min(span(state.W), Math.max(0, v.x)); v.y = Math.min(span(state.H), Math.max(0, v.y));
  $("zoom-note").textContent = `${Math.round(v.zoom * 100)} %`;
}
function resetView() { state.view = {zoom: 1, x: 0, y: 0}; clampView(); }
function zoomAt(ev, factor) {
  const before = refPoint(ev);
  state.view.zoom *= factor; clampView();
  const after = refPoint(ev);  // the reference pixel under the pointer stays under it
  state.view.x += before[0] - after[0]; state.view.y += before[1] - after[1]; clampView();
  redrawPaint();
}
$("paint-canvas").addEventListener("wheel", (ev) => {
  if (!state.ref) return;
  ev.preventDefault();
  zoomAt(ev, Math.exp(-ev.deltaY * 0.002));
}, {passive: false});
$("zoom-fit").onclick = () => { resetView(); redrawPaint(); };

let spaceDown = false, pan = null;
function startPan(ev) {
  if (!(spaceDown || ev.button === 1) || !state.ref) return false;
  ev.preventDefault();
  pan = {cx: ev.clientX, cy: ev.clientY, x: state.view.x, y: state.view.y};
  $("paint-canvas").setPointerCapture(ev.pointerId);
  return true;
}
function movePan(ev) {
  if (!pan) return false;
  const r = $("paint-canvas").getBoundingClientRect(), k = viewScale() * r.width / $("paint-canvas").width;  // CSS px per ref px
  state.view.x = pan.x - (ev.clientX - pan.cx) / k; state.view.y = pan.y - (ev.clientY - pan.cy) / k;
  clampView(); redrawPaint();
  return true;
}
function endPan() { pan = null; }
window.addEventListener("keyup", (ev) => {
  if (ev.key === " ") { spaceDown = false; $("paint-canvas").style.cursor = ""; }
});

// ---- keyboard shortcuts ------------------------------------------------------------------------
// On the template step: B brush, E eraser, F fill, L lasso; Ctrl+Z undo, Ctrl+Shift+Z (or
// Ctrl+Y) redo. A text field keeps its own keys (and its own undo); in the number and range
// fields of the tools, Ctrl+Z is the page's undo (the field's own would empty it).
const TOOL_KEYS = {b: "brush", e: "eraser", f: "fill", l: "lasso"};
function typingIn(el) {
  if (!el) return false;
  if (el.isContentEditable || el.tagName === "TEXTAREA" || el.tagName === "SELECT") return true;
  return el.tagName === "INPUT" && !["checkbox", "radio", "range", "button", "submit", "file"].includes(el.type);
}
document.addEventListener("keydown", (ev) => {
  if ($("step-template").hidden || $("project").hidden) return;
  const el = document.activeElement, mod = ev.ctrlKey || ev.metaKey, key = ev.key.toLowerCase();
  if (mod && (key === "z" || key === "y")) {
    if (typingIn(el) && el.type !== "number") return;  // a text field's own undo
    ev.preventDefault();
    if (key === "y" || ev.shiftKey) redo(); else undo();
    return;
  }
  if (mod || ev.altKey || typingIn(el)) return;
  if (TOOL_KEYS[key]) { ev.preventDefault(); selectTool(TOOL_KEYS[key]); }
  if (key === "0") { ev.preventDefault(); resetView(); redrawPaint(); }
  if (key === " ") { ev.preventDefault(); spaceDown = true; $("paint-canvas").style.cursor = "grab"; }
});

// ---- unsaved edits -----------------------------------------------------------------------------
// The template is saved by Build puppet (or Save template); until then a reload, closing the tab
// or leaving the project asks first.
function unsavedEdits() { return !!(state.project && state.dirty); }
window.addEventListener("beforeunload", (ev) => {
  if (!unsavedEdits()) return;
  ev.preventDefault(); ev.returnValue = "";
});
function mayLeave() {
  return !unsavedEdits() || confirm("The template has edits that are not saved (Build puppet saves them). Leave and lose them?");
}
