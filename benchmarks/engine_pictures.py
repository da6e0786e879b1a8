"""The README's picture of an engine export: a run's frames exported as glTF by ``neuralpuppet
export`` and drawn by three.js (GLTFLoader, the exported orthographic camera, headless
Chromium) beside the project's own renderer at the same keys, with the mean absolute difference
of each pair and the export's time.

    python benchmarks/engine_pictures.py RUN --select run_000,run_006,run_012,run_018 \
        --out docs/images/gbot_gltf_threejs.png

Needs what ``make test`` installs: Chromium and chromedriver, and three.js in tests/js
(``make js``). Each column: three.js | project | |difference| x 8, at 256 px over white.
"""

from __future__ import annotations

import argparse
import base64
import functools
import json
import subprocess
import sys
import tempfile
import threading
import time
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
JS_DIR = ROOT / "tests" / "js"
SIZE = 256


def three_js_renders(glb: Path, times: list[float]) -> list[np.ndarray]:
    """(SIZE, SIZE, 4) uint8 premultiplied RGBA of the animation at each time, drawn by three.js."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.support.ui import WebDriverWait

    from neuralpuppet.serve.headless import CHROMIUM_FLAGS, chromium_paths

    class Handler(SimpleHTTPRequestHandler):
        def translate_path(self, path):
            return str(glb) if path.startswith("/model/") else super().translate_path(path)

        def log_message(self, *args):
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Handler, directory=str(JS_DIR)))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    exe, driver = chromium_paths()
    opts = webdriver.ChromeOptions()
    opts.binary_location = exe
    for a in CHROMIUM_FLAGS + ("--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--window-size=400,400"):
        opts.add_argument(a)
    d = webdriver.Chrome(service=Service(driver), options=opts)
    try:
        d.set_script_timeout(120)
        d.get(f"http://127.0.0.1:{server.server_address[1]}/render_gltf.html")
        WebDriverWait(d, 30).until(lambda drv: drv.execute_script("return !!window.pageReady"))
        r = d.execute_async_script(
            "const done = arguments[arguments.length - 1];"
            "window.renderGltf(arguments[0], arguments[1], arguments[2])"
            ".then(done, (e) => done({error: String(e && e.stack || e)}));",
            f"/model/{glb.name}", SIZE, [{"time": t} for t in times])
        if "error" in r:
            raise RuntimeError(r["error"])
        return [np.frombuffer(base64.b64decode(p["pixels"]), np.uint8).reshape(SIZE, SIZE, 4) for p in r["poses"]]
    finally:
        d.quit()
        server.shutdown()


def main(argv=None) -> int:
    from neuralpuppet.apps.engines.scene import part_meshes, skeleton
    from neuralpuppet.deform.stage import load_deformation_model
    from neuralpuppet.utils.images import contact_sheet
    from neuralpuppet.utils.io import write_image

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--select", required=True, help="the run's frames to export and draw")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)

    work = Path(tempfile.mkdtemp(prefix="engine-pictures-"))
    glb = work / "export.glb"
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "neuralpuppet", "export", str(args.run), "--format", "gltf", "--out", str(glb),
           "--select", args.select, "--fps", "12", "--json"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        print(res.stderr, file=sys.stderr)
        return 1
    seconds = time.perf_counter() - t0
    names = [n.strip() for n in args.select.split(",")]
    K = len(names)
    times = [k / 12.0 for k in range(K)]
    three = three_js_renders(glb, times)

    # the project's renderer at the exported keys, read back from the file by the test suite's
    # glTF reader, drawn part by part back to front as a layered player draws them
    sys.path.insert(0, str(ROOT / "tests"))
    from test_engines_gltf import RENDER_SIZE, key_vertices, project_renders, read_glb

    assert RENDER_SIZE == SIZE
    doc, buf = read_glb(glb)
    model = load_deformation_model(args.run)
    S = model.canvas_size
    tiles, labels, mads = [], [], []
    _, bone_of_part = skeleton(model.puppet, model.kinematic_tree(), np.zeros((model.puppet.num_vertices, 2)))
    parts = part_meshes(model.puppet, bone_of_part)  # the export's vertex order of each part
    for k, name in enumerate(names):
        v = np.zeros((model.puppet.num_vertices, 2))
        got = key_vertices(doc, buf, k)
        for part in parts:
            v[part.vertex_index] = got[part.name]
        vt = torch.as_tensor(model.transform.to_canvas(v)[None] / S, dtype=torch.float32)
        ours = project_renders(model, vt)[1]
        theirs = three[k].astype(np.float64) / 255.0
        white = lambda a: a[..., :3] + (1 - a[..., 3:])  # noqa: E731
        a, b = white(theirs), white(ours)
        cover = (theirs[..., 3] > 0) | (ours[..., 3] > 0)
        ys, xs = np.nonzero(cover)
        box = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
        mad = np.abs(a[box] - b[box]).mean(axis=(0, 1)) * 255
        mads.append(mad)
        diff = np.clip(np.abs(a - b) * 8, 0, 1)
        for img, label in ((a, f"three.js {name}"), (b, "neuralpuppet"), (1 - diff, f"|diff| x8: {mad.max():.2f}/255")):
            tiles.append((img * 255 + 0.5).astype(np.uint8))
            labels.append(label)
    write_image(args.out, contact_sheet(tiles, columns=3, labels=labels))
    print(json.dumps({"run": str(args.run), "keys": K, "export_seconds": round(seconds, 2),
                      "mad_per_channel_255": [np.round(m, 3).tolist() for m in mads],
                      "export": json.loads(res.stdout.strip().splitlines()[-1]), "picture": str(args.out)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
