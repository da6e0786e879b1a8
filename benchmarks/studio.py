"""Start-screen speed (issue 19), in headless Chromium against a real server:

1. **Painting**: on a 512 x 512 reference with the demo character's 11 parts imported as
   layers and a 12th to paint, ``--strokes`` brush segments (and fills, lassos) dragged with the mouse; the page
   records, per pointer event, the milliseconds until its canvas is repainted and until the
   next frame the browser shows. Target: 50 ms.
2. **Live preview**: a training job of the demo character at 128 px started from the page
   (all defaults but the steps); the times between the preview images the page shows, over
   ``--train-seconds``. Target: at least every 5 s.

Each figure is printed beside its target as a ratio (measured / target; below 1 is within).

    .venv/bin/python benchmarks/studio.py [--strokes 200] [--train-seconds 60] [--json]
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

PAINT_TARGET_MS = 50.0
PREVIEW_TARGET_S = 5.0


def upscaled_demo(out: Path, factor: int = 4) -> tuple[Path, Path, str]:
    """The demo character's frames and part masks at ``factor`` times their 128 px."""
    from PIL import Image

    from neuralpuppet.data.assets import demo_character_dir

    char = demo_character_dir()
    for sub in ("frames", "parts"):
        (out / sub).mkdir(parents=True, exist_ok=True)
        for f in sorted((char / sub).glob("*.png")):
            im = Image.open(f)
            im.resize((im.width * factor, im.height * factor), Image.NEAREST).save(out / sub / f.name)
    return out / "frames", out / "parts", (char / "order.txt").read_text()


def start_server(workspace: Path):
    import uvicorn

    from neuralpuppet.serve.studio import create_studio

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(create_studio(workspace), log_level="error"))
    t = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    t.start()
    while not server.started:
        time.sleep(0.05)
    return server, t, f"http://127.0.0.1:{sock.getsockname()[1]}/"


def js_wait(d, expr: str, timeout: float = 120.0) -> None:
    t0 = time.time()
    while not d.execute_script(f"return !!({expr});"):
        if time.time() - t0 > timeout:
            raise RuntimeError(f"timed out waiting for {expr}")
        time.sleep(0.1)


def summary(ms) -> dict:
    a = np.asarray(ms, float)
    return {"n": int(len(a)), "median": round(float(np.median(a)), 2), "p95": round(float(np.percentile(a, 95)), 2),
            "max": round(float(a.max()), 2)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--strokes", type=int, default=200, help="brush segments to drag (default 200)")
    ap.add_argument("--train-seconds", type=float, default=60.0, help="how long to watch the live preview (default 60)")
    ap.add_argument("--screenshots", type=Path, default=None, help="save the page at each step into this folder")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    from neuralpuppet.serve.headless import drag_on, launch

    work = Path(tempfile.mkdtemp(prefix="bench-studio-"))
    frames, parts, order = upscaled_demo(work / "demo512")
    server, thread, url = start_server(work / "workspace")
    d = launch()
    out = {}

    def shot(name):
        if args.screenshots is not None:
            args.screenshots.mkdir(parents=True, exist_ok=True)
            d.save_screenshot(str(args.screenshots / f"{name}.png"))

    try:
        d.get(url)
        js_wait(d, "state.studio")
        d.execute_script("document.getElementById('new-name').value = 'demo';"
                         "document.getElementById('new-size').value = '128';")
        d.find_element("id", "new-create").click()
        js_wait(d, "state.project")
        d.find_element("id", "frames-path").send_keys(str(frames))
        d.find_element("id", "frames-load").click()
        js_wait(d, "document.getElementById('contact-sheet').naturalWidth > 0")
        d.find_element("id", "reference-set").click()
        js_wait(d, "state.ref && state.W === 512")
        d.find_element("id", "import-path").send_keys(str(parts))
        d.find_element("id", "import-order").send_keys(",".join(order.split()))
        d.find_element("id", "import-load").click()
        js_wait(d, "state.parts.length === 11")
        # the strokes go to a scratch part on top of the 11 (deleted before the build)
        d.find_element("id", "part-name").send_keys("scratch")
        d.find_element("id", "part-add").click()
        canvas = d.find_element("id", "paint-canvas")
        W = H = 512
        # flush: read one pixel after each repaint, so that the canvas is rasterised inside the
        # timed span (a canvas may otherwise defer its drawing to the next frame)
        d.execute_script("window.studioStats.strokeMs = []; window.studioStats.frameMs = []; window.studioStats.flush = true;")
        # brush: zig-zag strokes of 20 segments over the character
        rng = np.random.default_rng(0)
        done = 0
        while done < args.strokes:
            n = min(20, args.strokes - done)
            pts = [(float(x), float(y)) for x, y in zip(rng.uniform(140, 380, n + 1), rng.uniform(100, 420, n + 1))]
            drag_on(d, canvas, pts, (W, H), step_ms=20)
            done += n
        time.sleep(0.3)
        brush = d.execute_script("return [window.studioStats.strokeMs, window.studioStats.frameMs];")
        # fill (flood fill of a flat region of the 512 px reference) and lasso (the polygon fill on release)
        d.find_element("css selector", "#tools [data-tool=fill]").click()
        d.execute_script("window.studioStats.strokeMs = [];")
        for x, y in ((20, 20), (256, 256), (500, 500), (256, 60), (60, 400), (10, 500), (500, 10), (300, 300)):
            drag_on(d, canvas, [(x, y)], (W, H))
        fill = d.execute_script("return window.studioStats.strokeMs;")
        out["paint"] = {"reference_px": [W, H], "parts": 12, "brush_repaint_ms": summary(brush[0]),
                        "brush_to_frame_ms": summary(brush[1]), "fill_ms": summary(fill)}

        # live preview while a job trains: the 11 parts of the demo, as imported
        d.execute_script("state.parts.pop(); state.active = state.parts.length - 1; renderParts(); redrawPaint();")
        d.find_element("id", "build").click()
        js_wait(d, "state.puppet")
        shot("template")
        d.find_element("css selector", "#steps [data-step=train]").click()
        d.execute_script("document.getElementById('train-steps').value = '3000';")
        d.find_element("id", "train-start").click()
        js_wait(d, "window.studioStats.previews.length > 0", timeout=180)
        t0 = time.time()
        while time.time() - t0 < args.train_seconds:
            time.sleep(1.0)
        previews = d.execute_script("return window.studioStats.previews;")
        shot("training")
        d.find_element("id", "train-stop").click()
        js_wait(d, "document.getElementById('train-text').textContent.startsWith('stopped')", timeout=120)
        if args.screenshots is not None:  # the stopped run in the posing page, a hand dragged
            d.find_element("id", "pose-link").click()
            js_wait(d, "location.pathname.includes('/runs/') && typeof state !== 'undefined' && state.pose && "
                       "state.images.pose", timeout=120)
            d.execute_script("document.getElementById('wireframe').click();")
            hand = d.execute_script("""const k = state.info.vertex_part.reduce((a, b) => Math.max(a, b));
                const f = state.info.faces.find(f => state.info.vertex_part[f[0]] === k);
                const v = state.pose.vertices; return [0, 1].map(i => (v[f[0]][i] + v[f[1]][i] + v[f[2]][i]) / 3);""")
            S = d.execute_script("return state.S;")
            pose = d.find_element("id", "pose-canvas")
            drag_on(d, pose, [(hand[0], hand[1]), (hand[0] + 8, hand[1] - 6), (hand[0] + 16, hand[1] - 12)], (S, S))
            js_wait(d, "document.getElementById('pose-stats').textContent.includes('px off') && !state.inFlight "
                       "&& !state.settleAfter", timeout=60)
            time.sleep(0.5)
            shot("pose")
        at = np.asarray([p["at"] for p in previews]) / 1000.0
        steps = [p["step"] for p in previews]
        gaps = np.diff(at)
        out["live_preview"] = {"previews": len(previews), "watched_s": args.train_seconds,
                               "steps_seen": [steps[0], steps[-1]], "gap_s": summary(gaps) if len(gaps) else None}
    finally:
        d.quit()
        server.should_exit = True
        thread.join(15)

    p = out["paint"]
    print(f"painting on a {W} x {H} reference, 12 layers (target {PAINT_TARGET_MS:g} ms from the pointer event):")
    for key, label in (("brush_repaint_ms", "brush, to the repainted canvas"), ("brush_to_frame_ms", "brush, to the next frame"),
                       ("fill_ms", "fill region")):
        s = p[key]
        print(f"  {label:32s} median {s['median']:7.2f} ms  p95 {s['p95']:7.2f} ms  max {s['max']:7.2f} ms  "
              f"(n {s['n']})  p95 / target = {s['p95'] / PAINT_TARGET_MS:.2f}")
    g = out["live_preview"]["gap_s"]
    if g:
        print(f"live preview while training (target: at least every {PREVIEW_TARGET_S:g} s): {out['live_preview']['previews']} "
              f"previews in {args.train_seconds:g} s, gap median {g['median']:.2f} s, max {g['max']:.2f} s, "
              f"max / target = {g['max'] / PREVIEW_TARGET_S:.2f}")
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
