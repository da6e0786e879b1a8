// neuralpuppet: what both pages share (the posing page, app.js, and the start screen, studio.js):
// requests with a progress note after half a second and errors in one banner, images, names.
// Plain JavaScript, no build step; loaded before each page's own script.
"use strict";

const $ = (id) => document.getElementById(id);

// ---- requests: progress after 0.5 s, errors as one clear message ---------------------------
let busy = 0, busyTimer = null;
function startBusy(label) {
  busy += 1;
  $("progress-label").textContent = label || "working…";
  if (!busyTimer) busyTimer = setTimeout(() => { if (busy > 0) $("progress").hidden = false; }, 500);
}
function endBusy() {
  busy = Math.max(0, busy - 1);
  if (busy === 0) { clearTimeout(busyTimer); busyTimer = null; $("progress").hidden = true; }
}
// the banner floats over the page (it moves nothing under the pointer) and holds one line; it
// goes when the user's next request starts, so that it always speaks of the last action
function showError(msg) { $("error-text").textContent = String(msg).replace(/\s*\n\s*/g, " "); $("error").hidden = false; }
function clearError() { $("error").hidden = true; }
$("error-close").onclick = clearError;

async function errorOf(res) {
  try { const j = await res.json(); return j.error || JSON.stringify(j); }
  catch (e) { return `${res.status} ${res.statusText}`; }
}

// fetch JSON (or a blob with {blob: true}); throws Error(message) after showing it
async function api(method, url, body, opts = {}) {
  if (!opts.quiet) clearError();
  startBusy(opts.label);
  try {
    const init = {method, headers: {}};
    if (opts.raw !== undefined) { init.body = opts.raw; Object.assign(init.headers, opts.headers || {}); }
    else if (body !== undefined) { init.body = JSON.stringify(body); init.headers["Content-Type"] = "application/json"; }
    let res;
    try { res = await fetch(url, init); }
    catch (e) { throw new Error(`the server did not answer (${e.message}): is neuralpuppet serve still running?`); }
    if (!res.ok) throw new Error(await errorOf(res));
    return opts.blob ? res : await res.json();
  } catch (e) {
    if (!opts.quiet) { showError(e.message); e.shown = true; }
    throw e;
  } finally { endBusy(); }
}

// ---- buttons: one press at a time --------------------------------------------------------
// pressed(button, fn): fn runs on a press, the button disabled until fn's promise settles, so a
// double click starts one request, not two. setDisabled(button, v) says whether the button is
// usable once no press is pending (a pending press keeps it disabled).
function setDisabled(button, v) { button.dataset.want = v ? "1" : ""; button.disabled = v || !!button.dataset.pending; }
function pressed(button, fn) {
  return async (...args) => {
    if (button.dataset.pending) return undefined;
    if (button.dataset.want === undefined) button.dataset.want = button.disabled ? "1" : "";
    button.dataset.pending = "1"; button.disabled = true;
    try { return await fn(...args); } catch (e) {
      if (!e.shown) showError(e.message);  // a request's error is shown already; anything else now
      return undefined;
    } finally {
      delete button.dataset.pending; button.disabled = button.dataset.want === "1";
    }
  };
}
function onPress(id, fn) { const b = $(id); b.onclick = pressed(b, fn); }

function loadImage(src) {
  return new Promise((resolve, reject) => {
    const im = new Image();
    im.onload = () => resolve(im);
    im.onerror = () => reject(new Error("could not load an image from the server"));
    im.src = src;
  });
}

// a display name for an upload: letters and digits of any script (the u flag), ._-() and spaces;
// the server cleans the name again
function safeName(name) { return name.replace(/[^\p{L}\p{N} ._()-]/gu, "_"); }

// "undertrained: N of M steps" (a run that trained fewer steps than train's default), or null
function undertrainedBadge(u) {
  if (!u) return null;
  const b = document.createElement("span"); b.className = "badge undertrained";
  b.textContent = `undertrained: ${u.step} of ${u.of} steps`;
  b.title = "this run trained fewer steps than train's default: its poses may be rough; resume or train again for more";
  return b;
}
