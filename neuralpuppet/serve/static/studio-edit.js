// neuralpuppet studio: editing the template — undo / redo, keyboard shortcuts, and the warning
// before unsaved edits are lost. Plain JavaScript, loaded after studio.js (it uses its `state`,
// renderParts, redrawPaint, selectTool and templateChanged).
"use strict";

// ---- undo / redo ------------------------------------------------------------------------------
// Each edit is recorded just before it is made: "pixels" (a stroke, fill or lasso on one part:
// its layer's pixels) or "layers" (add, delete, reorder, rename, show/hide, lock, import: the
// list of parts and their names and flags; the parts' canvases are kept by reference).
const templateEdits = {undo: [], redo: [], limit: 60};

function layersSnapshot() {
  return {parts: state.parts.slice(), names: state.parts.map((p) => p.name),
          flags: state.parts.map((p) => [!!p.hidden, !!p.locked]), active: state.active};
}
function restoreLayers(s) {
  state.parts = s.parts.slice();
  s.parts.forEach((p, i) => { p.name = s.names[i]; [p.hidden, p.locked] = s.flags[i]; });
  state.active = s.active;
}
function layerPixels(part) { return part.ctx.getImageData(0, 0, state.W, state.H); }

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
    edit.part.ctx.putImageData(edit[which], 0, 0);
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
