"""The page in a real browser: headless Chromium (Debian's ``chromium`` and ``chromium-driver``)
driven through Selenium against a real server on 127.0.0.1, clicking and dragging as a user does.

One walk from the start screen to the export views: create a project, load frames, see the
error banner for a non-image, paint two overlapping parts, build, release and remake the
joint, train a tiny run from the page (stopped and resumed), open it in the posing page, drag
a pin, scrub an in-between, annotate two keypoints and read them back from disk.

Screenshots of each step go to ``$NEURALPUPPET_TEST_ARTIFACTS/browser`` (default
``test-artifacts/browser`` in the repository). ``.ci/run`` installs Chromium, and sets
``NEURALPUPPET_REQUIRE_BROWSER=1`` so that a missing browser fails there instead of skipping.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from neuralpuppet.serve.headless import chromium_paths, drag_on, launch

CHROMIUM, DRIVER = chromium_paths()
ARTIFACTS = Path(os.environ.get("NEURALPUPPET_TEST_ARTIFACTS", Path(__file__).resolve().parents[1] / "test-artifacts"))


def _need_browser():
    missing = [n for n, v in (("chromium", CHROMIUM), ("chromedriver", DRIVER)) if v is None]
    try:
        import selenium  # noqa: F401
    except ImportError:
        missing.append("selenium (pip install -e .[test])")
    if missing:
        msg = f"browser tests need {', '.join(missing)} (apt-get install chromium chromium-driver)"
        if os.environ.get("NEURALPUPPET_REQUIRE_BROWSER"):
            pytest.fail(msg)
        pytest.skip(msg)


@pytest.fixture(scope="module")
def driver():
    _need_browser()
    d = launch()
    yield d
    d.quit()


def live_studio(root: Path, frames: int):
    """A real ``serve`` start screen on 127.0.0.1 over a fresh workspace in ``root``, and a
    frames folder of a synth character with ``frames`` frames: a generator for a fixture, which
    yields ``{"url", "frames", "workspace", "root"}`` and stops the server after."""
    import uvicorn

    from neuralpuppet.data.synth import SynthConfig, synthesize, write_character
    from neuralpuppet.serve.studio import create_studio

    _need_browser()
    folder = write_character(synthesize(SynthConfig(frames=frames, size=64, seed=3)), root / "char")
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(create_studio(root / "workspace"), log_level="error"))
    t = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    t.start()
    while not server.started:
        time.sleep(0.05)
    yield {"url": f"http://127.0.0.1:{port}/", "frames": folder / "frames", "workspace": root / "workspace",
           "root": root}
    server.should_exit = True
    t.join(15)


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    """The start screen over a 12-frame character (:func:`live_studio`)."""
    yield from live_studio(tmp_path_factory.mktemp("studio"), 12)


def shot(d, name: str) -> Path:
    out = ARTIFACTS / "browser"
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.png"
    d.save_screenshot(str(path))
    return path


def wait(d, condition, timeout=60.0, what="the page"):
    """Poll ``condition(d)`` (a JS expression string or a callable) until truthy."""
    from selenium.common.exceptions import JavascriptException, StaleElementReferenceException

    t0 = time.time()
    while True:
        try:
            v = d.execute_script(f"return !!({condition});") if isinstance(condition, str) else condition(d)
        except (JavascriptException, StaleElementReferenceException):  # a page still loading
            v = None
        if v:
            return v
        if time.time() - t0 > timeout:
            try:
                banner = d.execute_script("return document.getElementById('error').hidden ? '' : "
                                          "document.getElementById('error-text').textContent;")
            except Exception:  # noqa: BLE001 (no banner on this page)
                banner = None
            path = shot(d, "failure")
            raise AssertionError(f"timed out waiting for {what} ({condition!r}) at {d.current_url}; error banner: "
                                 f"{banner!r}; screenshot {path}")
        time.sleep(0.2)


def by_id(d, i):
    from selenium.webdriver.common.by import By

    return d.find_element(By.ID, i)


def click_at(d, element, point, size):
    drag_on(d, element, [point], size)


def test_studio_from_frames_to_pose_in_a_real_browser(driver, studio, tmp_path):
    from neuralpuppet.data.truth import load_truth

    d, url = driver, studio["url"]
    d.get(url)
    wait(d, "document.getElementById('workspace-note').textContent.includes('workspace')", what="the start screen")
    shot(d, "00_start")

    # -- a project, frames from a local folder ----------------------------------------------
    by_id(d, "new-name").send_keys("tiny")
    d.execute_script("document.getElementById('new-size').value = '32';")
    by_id(d, "new-create").click()
    wait(d, "!document.getElementById('project').hidden", what="the project")
    by_id(d, "frames-path").send_keys(str(studio["frames"]))
    by_id(d, "frames-load").click()
    wait(d, "document.getElementById('contact-sheet').naturalWidth > 0", what="the contact sheet")
    summary = by_id(d, "frames-summary").text
    assert summary.startswith("12 frames:") and "train" in summary and "test" in summary, summary
    shot(d, "01_frames")

    # -- a non-image upload: the error banner, one line from the server ----------------------
    bad = tmp_path / "notes.txt"
    bad.write_text("not an image")
    by_id(d, "frames-upload").send_keys(str(bad))
    wait(d, "!document.getElementById('error').hidden", what="the error banner")
    assert "not a readable image" in by_id(d, "error-text").text
    shot(d, "02_error_banner")
    by_id(d, "error-close").click()
    # names in any script survive the page's cleaning (the old `\w` without the u flag did not)
    assert d.execute_script("return safeName('främe 字-1.png');") == "främe 字-1.png"

    # -- the reference frame, two parts painted over each other ------------------------------
    d.execute_script("document.getElementById('reference-select').value = '0';")
    by_id(d, "reference-set").click()
    wait(d, "state.ref && !document.getElementById('step-template').hidden", what="the template step")
    W, H = d.execute_script("return [state.W, state.H];")
    canvas = by_id(d, "paint-canvas")
    for name in ("body", "arm"):
        by_id(d, "part-name").send_keys(name)
        by_id(d, "part-add").click()
        if name == "body":  # a horizontal band
            drag_on(d, canvas, [(12, H / 2), (W / 2, H / 2), (W - 12, H / 2)], (W, H))
        else:  # a vertical band over it: an overlap, so a joint
            drag_on(d, canvas, [(W / 2, 10), (W / 2, H / 2), (W / 2, H - 10)], (W, H))
    n_strokes = d.execute_script("return window.studioStats.strokeMs.length;")
    assert n_strokes >= 6
    # the lasso adds a closed loop to the selected part (the arm)
    by_id(d, "tools").find_element("css selector", "[data-tool=lasso]").click()
    before = d.execute_script("return state.parts[1].ctx.getImageData(0,0,state.W,state.H).data.filter((v,i)=>i%4==3&&v>0).length;")
    drag_on(d, canvas, [(8, 8), (20, 8), (20, 20), (8, 20)], (W, H))
    after = d.execute_script("return state.parts[1].ctx.getImageData(0,0,state.W,state.H).data.filter((v,i)=>i%4==3&&v>0).length;")
    assert after > before + 50, (before, after)
    shot(d, "03_paint")
    # a scratch part: the fill takes the flat background around (2, 2), the eraser takes some back;
    # the order arrows move it; deleted before the build
    count = ("return state.parts[state.parts.length - 1].ctx.getImageData(0,0,state.W,state.H).data"
             ".filter((v,i)=>i%4==3&&v>0).length;")
    by_id(d, "part-name").send_keys("scratch")
    by_id(d, "part-add").click()
    by_id(d, "tools").find_element("css selector", "[data-tool=fill]").click()
    click_at(d, canvas, (2, 2), (W, H))
    filled = d.execute_script(count)
    assert filled > W * H // 4, filled  # the background region, not a speck
    by_id(d, "tools").find_element("css selector", "[data-tool=eraser]").click()
    drag_on(d, canvas, [(2, 2), (2, H - 2)], (W, H))
    assert d.execute_script(count) < filled
    rows = by_id(d, "part-list").find_elements("css selector", "li")
    rows[2].find_elements("css selector", "button")[0].click()  # scratch one step back
    assert d.execute_script("return state.parts.map(p => p.name);") == ["body", "scratch", "arm"]
    by_id(d, "part-list").find_elements("css selector", "li")[1].find_elements("css selector", "button")[2].click()
    assert d.execute_script("return state.parts.map(p => p.name);") == ["body", "arm"]
    by_id(d, "tools").find_element("css selector", "[data-tool=brush]").click()

    # -- build: mesh, one joint; release it by clicking, make it again -----------------------
    by_id(d, "build").click()
    wait(d, "document.getElementById('puppet-info').textContent.includes('2 parts')", what="the built puppet")
    info = d.execute_script("return state.puppet.info;")
    assert info["parts"] == ["body", "arm"] and len(info["joints"]) == 1
    assert (studio["workspace"] / "tiny" / "template" / "masks" / "01_arm.png").is_file()
    assert "puppet build" in (studio["workspace"] / "tiny" / "template" / "BUILD.txt").read_text()
    shot(d, "04_puppet")
    _, _, jx, jy = info["joints"][0]
    click_at(d, canvas, (jx, jy), (W, H))
    wait(d, "state.puppet && state.puppet.info.joints.length === 0", what="the released joint")
    joints_file = studio["workspace"] / "tiny" / "template" / "joints.json"
    assert '"remove": true' in joints_file.read_text()
    click_at(d, canvas, (jx, jy), (W, H))
    wait(d, "state.puppet && state.puppet.info.joints.length === 1", what="the joint made again")
    assert not joints_file.exists()

    # -- train from the page: progress, live preview, stop, resume, done ---------------------
    d.find_element("css selector", "#steps [data-step=train]").click()
    for i, v in (("train-steps", "400"), ("train-batch", "4"), ("train-augment", "0")):
        d.execute_script(f"document.getElementById('{i}').value = '{v}';")
    by_id(d, "train-search").click()  # off: no limb search in a tiny run
    by_id(d, "train-start").click()
    wait(d, "document.getElementById('train-text').textContent.startsWith('running: step') && "
            "document.getElementById('train-progress').value > 0", what="training progress")
    wait(d, "document.getElementById('train-preview').naturalWidth > 0", what="a live preview")
    shot(d, "05_training")
    by_id(d, "train-stop").click()
    wait(d, "document.getElementById('train-text').textContent.startsWith('stopped')", what="the stopped job")
    stopped_at = d.execute_script("return document.getElementById('train-progress').value;")
    assert 0 < stopped_at < 400
    by_id(d, "train-resume").click()
    wait(d, "document.getElementById('train-text').textContent.startsWith('done')", timeout=180, what="the finished run")
    assert d.execute_script("return document.getElementById('train-progress').value;") == 400
    assert "resum" in (studio["workspace"] / "tiny" / "train.log").read_text()
    shot(d, "06_trained")

    # -- the posing page of the new run: drag a pin ------------------------------------------
    link = by_id(d, "pose-link")
    assert "disabled" not in link.get_attribute("class")
    link.click()
    wait(d, "location.pathname.includes('/runs/') && typeof state !== 'undefined' && state.pose && state.images.pose", timeout=90, what="the posing page")
    assert "/runs/tiny/" in d.current_url
    S = d.execute_script("return state.S;")
    pose = by_id(d, "pose-canvas")
    before = d.execute_script("return arguments[0].toDataURL();", pose)
    # a point on the mesh: the centroid of a triangle of the front part
    p = d.execute_script("""const f = state.info.faces.find(f => state.info.vertex_part[f[0]] === 1);
        const v = state.pose.vertices; return [0, 1].map(k => (v[f[0]][k] + v[f[1]][k] + v[f[2]][k]) / 3);""")
    drag_px = 6.0  # canvas pixels of the run
    drag_on(d, pose, [(p[0], p[1]), (p[0] + drag_px / 2, p[1]), (p[0] + drag_px, p[1])], (S, S))
    wait(d, "document.getElementById('pose-stats').textContent.includes('px off') && !state.inFlight",
         what="the solved drag")
    time.sleep(0.5)
    wait(d, "!state.inFlight && !state.settleAfter", what="the settled pose")
    off = float(by_id(d, "pose-stats").text.split(",")[-1].split("px")[0])
    assert off < drag_px, by_id(d, "pose-stats").text  # the solve moved the pin toward its target
    after = d.execute_script("return arguments[0].toDataURL();", pose)
    assert after != before  # the rendering changed
    shot(d, "07_pose_drag")
    # with one pin, the vertex-space comparison says why it can only shift the whole character
    by_id(d, "compare").click()
    wait(d, "document.getElementById('vertex-stats').textContent.includes('px off') && !state.inFlight",
         what="the vertex-space solve")
    assert "one pin" in by_id(d, "vertex-stats").text
    # another frame: the previous solve's figures are gone from the captions
    d.execute_script("document.getElementById('frame-select').value = 'f:1';")
    by_id(d, "open-frame").click()
    wait(d, "state.pose && state.pose.frame === 1", what="frame 1")
    assert by_id(d, "pose-stats").text == "" and by_id(d, "vertex-stats").text == ""

    # -- an in-between of two frames, scrubbed with the slider --------------------------------
    d.find_element("css selector", "#tabs [data-tab=inbetween]").click()
    by_id(d, "ib-make").click()
    wait(d, "!document.getElementById('ib-slider').disabled", timeout=60, what="the in-between")
    from selenium.webdriver.common.keys import Keys

    slider = by_id(d, "ib-slider")
    slider.click()
    label0 = by_id(d, "ib-label").text
    slider.send_keys(Keys.ARROW_RIGHT)
    wait(d, lambda d: by_id(d, "ib-label").text != label0, what="the slider's frame")
    assert by_id(d, "ib-label").text.startswith("frame ")
    shot(d, "08_inbetween")

    # -- keypoints on a frame, saved, read back by the evaluation's reader -------------------
    d.get(url + "?project=tiny")
    wait(d, "state.project && !document.getElementById('project').hidden", what="the project")
    d.find_element("css selector", "#steps [data-step=keypoints]").click()
    wait(d, "state.kp.image", what="the keypoint frame")
    d.execute_script("document.getElementById('kp-frame').value = '2'; document.getElementById('kp-frame').onchange();")
    wait(d, "state.kp.frame === 2 && state.kp.image", what="frame 2")
    for n in ("head", "tail"):
        by_id(d, "kp-name").send_keys(n)
        by_id(d, "kp-add").click()
    fw, fh = d.execute_script("return [state.kp.image.naturalWidth, state.kp.image.naturalHeight];")
    kc = by_id(d, "kp-canvas")
    d.execute_script("state.kp.selected = 0; renderKeypoints();")
    click_at(d, kc, (20, 16), (fw, fh))
    click_at(d, kc, (44, 40), (fw, fh))  # the next point is selected after a click
    by_id(d, "kp-list").find_elements("css selector", "input[type=checkbox]")[1].click()  # tail: hidden
    by_id(d, "kp-save").click()
    wait(d, "document.getElementById('kp-saved').textContent.startsWith('saved 2 points')", what="saved keypoints")
    shot(d, "09_keypoints")
    truth = load_truth(studio["workspace"] / "tiny" / "keypoints.json")
    tracks = truth.tracks if hasattr(truth, "tracks") else truth
    xy, vis = tracks.for_frames(["frame_0002.png"])
    assert list(tracks.names) == ["head", "tail"]
    np.testing.assert_allclose(xy[0], [[20, 16], [44, 40]], atol=1.0)
    assert vis[0].tolist() == [True, False]
    # the page reads them back
    d.refresh()
    wait(d, "state.project", what="the project")
    d.find_element("css selector", "#steps [data-step=keypoints]").click()
    wait(d, "state.kp.points.length === 2 && state.kp.frames['frame_0002.png']", what="keypoints read back")
