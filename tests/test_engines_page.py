"""The posing page's engine exports in a real browser (issue 30): the current pose as a glTF and
the in-between as a Spine and a Godot export, downloaded by clicking as a user does, then
read back and checked against the poses the page shows.

Headless Chromium through Selenium, as ``test_browser.py``; screenshots go to
``test-artifacts/engines/``.
"""

from __future__ import annotations

import io
import socket
import threading
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from test_browser import ARTIFACTS, _need_browser, by_id, wait
from test_engines_gltf import key_vertices, read_glb, validate


@pytest.fixture(scope="module")
def page(tiny_run, tmp_path_factory):
    import uvicorn

    from neuralpuppet.serve.app import create_app
    from neuralpuppet.serve.headless import launch

    _need_browser()
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(create_app(tiny_run["dir"]), log_level="error"))
    t = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    t.start()
    while not server.started:
        time.sleep(0.05)
    downloads = tmp_path_factory.mktemp("downloads")
    d = launch()
    d.execute_cdp_cmd("Page.setDownloadBehavior", {"behavior": "allow", "downloadPath": str(downloads)})
    yield {"driver": d, "url": f"http://127.0.0.1:{port}/", "downloads": downloads}
    d.quit()
    server.should_exit = True
    t.join(15)


def _downloaded(folder: Path, suffix: str, timeout: float = 60.0) -> Path:
    t0 = time.time()
    while time.time() - t0 < timeout:
        done = [p for p in folder.iterdir() if p.suffix == suffix]
        if done and not any(p.suffix == ".crdownload" for p in folder.iterdir()):
            return done[0]
        time.sleep(0.2)
    raise AssertionError(f"no {suffix} file downloaded into {folder}: {sorted(p.name for p in folder.iterdir())}")


def test_pose_and_inbetween_exported_from_the_page(page, tiny_run):
    from neuralpuppet.apps.engines.scene import scene_from_model
    from neuralpuppet.deform.stage import load_deformation_model

    d, downloads = page["driver"], page["downloads"]
    d.get(page["url"])
    wait(d, "typeof state !== 'undefined' && state.pose && state.images.pose", timeout=90, what="the posing page")
    S = d.execute_script("return state.S;")
    pose = np.asarray(d.execute_script("return state.pose.vertices;"), np.float64)  # canvas px, 2 decimals
    model = load_deformation_model(tiny_run["dir"])

    # -- the current pose as glTF: one key, the pose on screen ----------------------------------
    d.execute_script("document.getElementById('engine-format').value = 'gltf';")
    by_id(d, "export-engine").click()
    glb = _downloaded(downloads, ".glb")
    doc, binary = read_glb(glb)
    assert doc["asset"]["generator"].startswith("neuralpuppet")
    want = scene_from_model(model, pose[None] / S, fps=12, interpolation="step", key_names=["pose"])
    report = validate(glb)
    assert report["issues"]["numErrors"] == 0 and report["issues"]["numWarnings"] == 0, report["issues"]
    got = key_vertices(doc, binary, 0)
    for k, part in enumerate(want.parts):
        # the page rounds the pose it shows to 0.01 canvas px: 0.01 / scale frame px
        np.testing.assert_allclose(got[part.name], want.part_vertices(k, 0), atol=0.011 / model.transform.scale + 1e-3)
    glb.unlink()

    # -- an in-between as Spine and as Godot: one key per frame ---------------------------------
    d.find_element("css selector", "#tabs [data-tab=inbetween]").click()
    d.execute_script("document.getElementById('ib-steps').value = '3';")
    by_id(d, "ib-make").click()
    wait(d, "!document.getElementById('ib-export-engine').disabled", timeout=60, what="the in-between")
    frames = d.execute_script("return state.seq.frames.map(f => f.vertices);")
    seq = np.asarray(frames, np.float64) / S  # (T, V, 2)
    assert len(seq) == 5
    ARTIFACTS.joinpath("engines").mkdir(parents=True, exist_ok=True)
    d.save_screenshot(str(ARTIFACTS / "engines" / "page_inbetween_export.png"))
    want = scene_from_model(model, seq, fps=12, interpolation="linear", key_names=[f"k{t}" for t in range(len(seq))])
    for fmt in ("spine", "godot"):
        d.execute_script(f"document.getElementById('ib-engine-format').value = '{fmt}';")
        by_id(d, "ib-export-engine").click()
        archive = _downloaded(downloads, ".zip")
        with zipfile.ZipFile(io.BytesIO(archive.read_bytes())) as zf:
            names = zf.namelist()
            folder = downloads / fmt
            zf.extractall(folder)
        archive.unlink()
        root = folder / Path(names[0]).parts[0]
        tol = 0.011 / model.transform.scale + 1e-3  # the page's poses are rounded to 0.01 canvas px
        if fmt == "spine":
            from test_engines_spine import mismatches

            from neuralpuppet.apps.engines.spine import read_spine

            bad = mismatches(want, read_spine(root), tol=tol)
        else:
            from test_engines_godot import mismatches

            from neuralpuppet.apps.engines.godot import read_godot

            bad = mismatches(want, read_godot(next(root.glob("*.tscn"))), tol=tol)
        assert bad == [], (fmt, bad[:5])
