"""The start screen's page state, in headless Chromium (issue 32): an error banner that goes
when the next action succeeds and moves nothing, buttons that cannot be pressed twice, the
training form and the built puppet as the project left them, shortcuts, undo, questions
before layers or a trained puppet are replaced, uploads that name each bad file, a warning
before unsaved edits are lost.

One server and one browser for the module; projects are built through the API (64 px frames,
a 32 px canvas) so that each test starts where the user would be.
"""

from __future__ import annotations

import io
import json
import time

import numpy as np
import pytest
from PIL import Image
from test_browser import _need_browser, by_id, live_studio, wait

from neuralpuppet.serve.headless import drag_on, launch

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def driver():
    _need_browser()
    d = launch()
    yield d
    d.quit()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """The start screen over a 6-frame character (:func:`test_browser.live_studio`)."""
    yield from live_studio(tmp_path_factory.mktemp("studio_page"), 6)


# ---- helpers ------------------------------------------------------------------------------------
def _bands(H=64, W=64):
    a = np.zeros((H, W), bool)
    a[H // 2 - 8:H // 2 + 8, 10:W - 10] = True
    b = np.zeros((H, W), bool)
    b[8:H - 8, W // 2 - 6:W // 2 + 6] = True
    c = np.zeros((H, W), bool)
    c[4:14, 4:20] = True
    return a, b, c


def _data_url(mask):
    import base64

    rgba = np.zeros(mask.shape + (4,), np.uint8)
    rgba[mask] = 255
    buf = io.BytesIO()
    Image.fromarray(rgba).save(buf, "PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _api(server, method, path, body=None):
    import httpx

    r = httpx.request(method, server["url"] + path, json=body, timeout=120)
    assert r.status_code == 200, (path, r.text)
    return r.json()


def _project(server, name, parts=("body", "arm"), build=True):
    """A project with frames, a reference, the painted parts and (build) its puppet."""
    _api(server, "POST", "api/projects", {"name": name, "canvas_size": 32})
    _api(server, "POST", f"api/projects/{name}/frames/path", {"path": str(server["frames"])})
    _api(server, "POST", f"api/projects/{name}/reference", {"frame": 0})
    masks = dict(zip(("body", "arm", "hat"), _bands()))
    _api(server, "POST", f"api/projects/{name}/template",
         {"parts": [{"name": n, "mask": _data_url(masks[n])} for n in parts]})
    if build:
        return _api(server, "POST", f"api/projects/{name}/puppet", {})


def _train_to_end(server, name, steps=2):
    _api(server, "POST", f"api/projects/{name}/train",
         {"steps": steps, "batch_size": 2, "search": False, "pose_augment": 0})
    t0 = time.time()
    while (s := _api(server, "GET", f"api/projects/{name}/train"))["state"] == "running":
        assert time.time() - t0 < 120, s
        time.sleep(0.3)
    assert s["state"] == "done", s


def _open(d, server, name, step=None):
    d.get(server["url"] + f"?project={name}")
    wait(d, f"state.project && state.project.name === {json.dumps(name)} && busy === 0", what=f"project {name}")
    if step:
        d.find_element("css selector", f"#steps [data-step={step}]").click()


def _banner(d):
    return d.execute_script("return document.getElementById('error').hidden ? null : "
                            "document.getElementById('error-text').textContent;")


def _answer_confirms(d, answer: bool):
    """window.confirm answers ``answer``; the questions asked go to window.asked."""
    d.execute_script(f"window.asked = []; window.confirm = (m) => {{ window.asked.push(m); return {str(answer).lower()}; }};")


def _painted(d, k):
    return d.execute_script(f"return state.parts[{k}].ctx.getImageData(0, 0, state.W, state.H).data"
                            ".filter((v, i) => i % 4 === 3 && v > 0).length;")


# ---- 1, 2: the error banner ---------------------------------------------------------------------
def test_the_banner_goes_when_the_next_action_succeeds(driver, server):
    d = driver
    d.get(server["url"])
    wait(d, "state.studio && busy === 0", what="the start screen")
    by_id(d, "new-name").send_keys("   ")
    by_id(d, "new-create").click()
    wait(d, "!document.getElementById('error').hidden", what="the refused name")
    assert "project name" in _banner(d)
    by_id(d, "new-name").clear()
    by_id(d, "new-name").send_keys("fresh")
    by_id(d, "new-create").click()
    wait(d, "state.project && state.project.name === 'fresh' && busy === 0", what="the new project")
    assert _banner(d) is None


def test_the_banner_moves_nothing_under_the_pointer(driver, server):
    d = driver
    _project(server, "still", build=False)
    _open(d, server, "still", "template")
    wait(d, "state.ref", what="the reference")
    top = d.execute_script("return document.getElementById('paint-canvas').getBoundingClientRect().top;")
    d.execute_script("showError('a long error that the user reads');")
    assert _banner(d)
    assert d.execute_script("return document.getElementById('paint-canvas').getBoundingClientRect().top;") == top


# ---- 3, 4: one training job per press, and the form as the job was started ---------------------
def test_a_double_click_starts_one_job_and_the_form_keeps_its_settings(driver, server):
    d = driver
    _project(server, "twice over")  # a space in every path of the command
    _open(d, server, "twice over", "train")
    for i, v in (("train-steps", "200"), ("train-batch", "4"), ("train-augment", "0")):
        d.execute_script(f"document.getElementById('{i}').value = '{v}';")
    d.execute_script("document.getElementById('train-search').checked = false;")
    d.execute_script("const b = document.getElementById('train-start'); b.click(); b.click();")
    wait(d, "busy === 0 && document.getElementById('train-text').textContent.startsWith('running')", what="the job")
    try:
        _check_one_job_and_its_form(d, server)
    finally:
        _api(server, "POST", "api/projects/twice%20over/train/stop")
        wait(d, "!document.getElementById('train-text').textContent.startsWith('running')", timeout=90, what="the stop")


def _check_one_job_and_its_form(d, server):
    time.sleep(0.5)
    assert _banner(d) is None
    log = (server["workspace"] / "twice over" / "train.log").read_text()
    assert log.count("$ ") == 1, log
    # the command in the log is one a shell reads back (quoted paths); no refinement flag for one stage
    import shlex

    cmd = shlex.split(next(line for line in log.splitlines() if line.startswith("$ "))[2:])
    assert cmd[cmd.index("--out") + 1] == str(server["workspace"] / "twice over" / "run")
    assert "--refine-steps" not in cmd
    # reopened (a reload): the form shows what the job runs with, not the defaults
    _open(d, server, "twice over", "train")
    form = d.execute_script("return [document.getElementById('train-steps').value, "
                            "document.getElementById('train-batch').value, document.getElementById('train-search').checked];")
    assert form == ["200", "4", False]


# ---- 5: a reopened project shows its puppet -----------------------------------------------------
def test_a_reopened_project_shows_its_built_puppet(driver, server):
    d = driver
    built = _project(server, "built")
    _open(d, server, "built", "template")
    wait(d, "state.puppet && state.ref", what="the saved puppet")
    info = by_id(d, "puppet-info").text
    assert "2 parts" in info and f"{built['info']['vertices']} vertices" in info
    assert d.execute_script("return state.puppet.mesh.faces.length;") == built["info"]["triangles"]
    saved = by_id(d, "build-command").text  # where the template is: the project's folder, not "beside the frames"
    assert str(server["workspace"] / "built" / "template") in saved and "beside the frames" not in saved


# ---- 6: shortcuts, undo, and a field's own Ctrl+Z -------------------------------------------------
def test_shortcuts_and_undo(driver, server):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.keys import Keys

    d = driver
    _project(server, "keys", build=False)
    _open(d, server, "keys", "template")
    wait(d, "state.ref && state.parts.length === 2", what="the saved layers")
    d.execute_script("document.activeElement.blur();")
    for key, tool in (("e", "eraser"), ("f", "fill"), ("l", "lasso"), ("b", "brush")):
        ActionChains(d).send_keys(key).perform()
        assert d.execute_script("return state.tool;") == tool
        assert d.find_element("css selector", f"#tools [data-tool={tool}]").get_attribute("class") == "active"
    before = _painted(d, 1)
    canvas = by_id(d, "paint-canvas")
    drag_on(d, canvas, [(5, 50), (30, 50), (60, 50)], (64, 64))
    painted = _painted(d, 1)
    assert painted > before
    ActionChains(d).key_down(Keys.CONTROL).send_keys("z").key_up(Keys.CONTROL).perform()
    assert _painted(d, 1) == before
    ActionChains(d).key_down(Keys.CONTROL).key_down(Keys.SHIFT).send_keys("z").key_up(Keys.SHIFT).key_up(Keys.CONTROL).perform()
    assert _painted(d, 1) == painted
    # Ctrl+Z in the fill tolerance: the field keeps a number, and the fill uses it
    tol = by_id(d, "fill-tolerance")
    tol.click()
    ActionChains(d).key_down(Keys.CONTROL).send_keys("z").key_up(Keys.CONTROL).perform()
    assert d.execute_script("return fillTolerance();") == 24
    assert tol.get_attribute("value") == "24"


# ---- 7: an import asks before it replaces painted layers -----------------------------------------
def test_an_import_asks_before_replacing_painted_layers(driver, server, tmp_path):
    d = driver
    _project(server, "imp")
    _open(d, server, "imp", "template")
    wait(d, "state.puppet && state.parts.length === 2", what="the built project")
    labels = np.zeros((64, 64), np.uint8)
    labels[10:30, 10:30], labels[30:50, 30:50], labels[5:10, 40:60] = 1, 2, 3
    path = tmp_path / "labels.png"
    Image.fromarray(labels).save(path)
    by_id(d, "import-order").send_keys("head,tail,hat")
    _answer_confirms(d, False)
    by_id(d, "import-upload").send_keys(str(path))
    wait(d, "window.asked.length === 1", what="the question")
    time.sleep(0.5)
    assert d.execute_script("return state.parts.map(p => p.name);") == ["body", "arm"]
    _answer_confirms(d, True)
    by_id(d, "import-upload").send_keys(str(path))
    wait(d, "state.parts.length === 3 && busy === 0", what="the imported layers")
    assert "2 parts" not in by_id(d, "puppet-info").text and not by_id(d, "puppet-warnings").text
    assert d.execute_script("return state.puppet;") is None
    d.execute_script("undo();")  # the painted layers come back
    assert d.execute_script("return state.parts.map(p => p.name);") == ["body", "arm"]


# ---- 8: a multi-file upload goes on past a bad file and names it ---------------------------------
def test_an_upload_names_each_bad_file_and_keeps_the_others(driver, server, tmp_path):
    d = driver
    _api(server, "POST", "api/projects", {"name": "many", "canvas_size": 32})
    _open(d, server, "many")
    files = sorted(server["frames"].glob("*.png"))[:4]
    bad = tmp_path / "notes.txt"
    bad.write_text("not an image")
    paths = [files[0], bad, *files[1:]]
    by_id(d, "frames-upload").send_keys("\n".join(str(p) for p in paths))
    wait(d, "busy === 0 && state.frames && state.frames.count === 4", timeout=60, what="the good frames")
    msg = _banner(d)
    assert msg and "notes.txt" in msg and "1 of 5" in msg and "\n" not in msg, msg


# ---- 9: unsaved edits ask before they are lost ---------------------------------------------------
def test_unsaved_template_edits_ask_before_they_are_lost(driver, server):
    d = driver
    _project(server, "edits", build=False)
    _open(d, server, "edits", "template")
    wait(d, "state.ref && state.parts.length === 2", what="the layers")
    leave = ("const e = new Event('beforeunload', {cancelable: true}); window.dispatchEvent(e); "
             "return e.defaultPrevented;")
    assert d.execute_script(leave) is False
    drag_on(d, by_id(d, "paint-canvas"), [(5, 5), (20, 5)], (64, 64))
    assert d.execute_script(leave) is True
    _answer_confirms(d, False)
    by_id(d, "home").click()
    assert d.execute_script("return window.asked.length;") == 1
    assert not by_id(d, "project").get_attribute("hidden")
    by_id(d, "build").click()
    wait(d, "state.puppet && busy === 0", what="the build")
    assert d.execute_script(leave) is False


@pytest.fixture(scope="module")
def trained(server):
    """A project with a run trained to its end (2 steps)."""
    _project(server, "trained")
    _train_to_end(server, "trained")
    return "trained"


# ---- 10: a rebuild after training says what the run keeps ----------------------------------------
def test_a_rebuild_after_training_asks_and_says_the_run_keeps_its_puppet(driver, server, trained):
    d = driver
    _open(d, server, "trained", "template")
    wait(d, "state.ref && state.parts.length === 2", what="the layers")
    d.execute_script("state.parts[0].name = 'hat'; renderParts();")
    _answer_confirms(d, False)
    by_id(d, "build").click()
    assert d.execute_script("return window.asked.length;") == 1
    _answer_confirms(d, True)
    by_id(d, "build").click()
    wait(d, "state.puppet && busy === 0", what="the rebuild")
    warnings = by_id(d, "puppet-warnings").text
    assert "trained run" in warnings and "Start over" in warnings, warnings


# ---- 11: the smaller ones ---------------------------------------------------------------------------
def test_a_wrong_size_label_map_is_named_as_the_users_file(driver, server, tmp_path):
    d = driver
    _project(server, "small", build=False)
    _open(d, server, "small", "template")
    wait(d, "state.ref && state.parts.length === 2", what="the layers")
    path = tmp_path / "my labels.png"
    Image.fromarray(np.ones((32, 32), np.uint8)).save(path)
    _answer_confirms(d, True)
    by_id(d, "import-upload").send_keys(str(path))
    wait(d, "!document.getElementById('error').hidden", what="the refusal")
    msg = _banner(d)
    assert "my labels.png" in msg and "/tmp" not in msg and "parts.png" not in msg, msg


def test_hidden_keypoints_show_on_a_white_canvas(driver, server):
    d = driver
    _api(server, "POST", "api/projects", {"name": "points", "canvas_size": 32})
    _api(server, "POST", "api/projects/points/frames/path", {"path": str(server["frames"])})
    _open(d, server, "points", "keypoints")
    wait(d, "state.kp.image && busy === 0", what="the keypoint frame")
    dark = d.execute_script("""
        const kp = state.kp; kp.points = ['a', 'b']; kp.selected = 0;
        kp.frames[frameName()] = {a: [10, 10], b: [4, 60, 0]}; renderKeypoints();
        const c = document.getElementById('kp-canvas'), k = c.width / kp.image.naturalWidth;
        const x = Math.round(4 * k), y = Math.round(60 * k);
        const px = c.getContext('2d').getImageData(x - 8, y - 7, 16, 16).data;
        let n = 0;
        for (let i = 0; i < px.length; i += 4) if (px[i + 3] > 200 && px[i] + px[i + 1] + px[i + 2] < 360) n++;
        return n;""")
    assert dark >= 12, dark


def test_a_frame_uploaded_twice_is_refused_and_frames_can_be_removed(driver, server):
    d = driver
    _api(server, "POST", "api/projects", {"name": "dupes", "canvas_size": 32})
    _open(d, server, "dupes")
    files = sorted(server["frames"].glob("*.png"))[:3]
    by_id(d, "frames-upload").send_keys("\n".join(str(p) for p in files))
    wait(d, "busy === 0 && state.frames && state.frames.count === 3", what="three frames")
    by_id(d, "frames-upload").send_keys(str(files[0]))
    wait(d, "busy === 0 && !document.getElementById('error').hidden", what="the refused copy")
    assert "already in the project" in _banner(d) and files[0].name in _banner(d)
    assert _api(server, "GET", "api/projects/dupes/frames")["count"] == 3
    d.execute_script("document.getElementById('reference-select').value = '1';")
    _answer_confirms(d, True)
    by_id(d, "frames-remove").click()
    wait(d, "busy === 0 && state.frames.count === 2", what="the removed frame")
    assert [f["name"] for f in _api(server, "GET", "api/projects/dupes/frames")["frames"]] == [files[0].name, files[2].name]


def test_reset_pose_clears_the_caption(driver, server, trained):
    d = driver
    d.get(server["url"] + f"runs/{trained}/")
    wait(d, "typeof state !== 'undefined' && state.pose && state.images.pose", timeout=90, what="the posing page")
    S = d.execute_script("return state.S;")
    p = d.execute_script("""const f = state.info.faces.find(f => state.info.vertex_part[f[0]] === 1);
        const v = state.pose.vertices; return [0, 1].map(k => (v[f[0]][k] + v[f[1]][k] + v[f[2]][k]) / 3);""")
    drag_on(d, by_id(d, "pose-canvas"), [(p[0], p[1]), (p[0] + 5, p[1] + 2), (p[0] + 10, p[1] + 4)], (S, S))
    wait(d, "document.getElementById('pose-stats').textContent.includes('px off') && !state.inFlight && "
            "!state.settleAfter", what="the solved drag")
    by_id(d, "reset").click()
    wait(d, "busy === 0 && state.pose.pins.length === 0", what="the reset")
    assert by_id(d, "pose-stats").text == ""
    assert "undertrained: 2 of" in by_id(d, "run-name").text  # 2 steps of train's default
    # pictures out at the character's own size: the canvas at its 64 px frames' scale (one exported
    # pixel a frame's pixel, about 64 with the fitting's margin), not the 32 px canvas nor 512
    own = int(by_id(d, "export-size").get_attribute("value"))
    assert abs(own - 64) <= 2 and by_id(d, "ib-size").get_attribute("value") == str(own), own
    # bug 1 on the posing page: a refused action's banner goes with the next export that works
    d.execute_script("showError('MP4 needs ffmpeg on the server');")
    by_id(d, "export-png").click()
    wait(d, "busy === 0", what="the export")
    assert _banner(d) is None


def test_training_presets_the_undertrained_badge_and_the_loss_note(driver, server, trained):
    d = driver
    d.get(server["url"])
    wait(d, "state.studio && busy === 0", what="the start screen")
    default_steps = d.execute_script("return state.studio.train_defaults.steps;")
    row = next(li for li in by_id(d, "run-list").find_elements("css selector", "li") if li.text.startswith(trained))
    assert f"undertrained: 2 of {default_steps} steps" in row.text
    _open(d, server, trained, "train")
    d.execute_script("const s = document.getElementById('train-preset'); s.value = 'quick'; s.onchange();")
    assert by_id(d, "train-steps").get_attribute("value") == str(max(50, round(default_steps / 10)))
    assert "quick look" in by_id(d, "preset-help").text
    d.execute_script("const s = document.getElementById('train-preset'); s.value = 'best'; s.onchange();")
    assert by_id(d, "train-steps").get_attribute("value") == str(default_steps * 3)
    rising = [[s, 1.0 + (0.8 if 5 <= s <= 15 else 0.0) - s / 200, 0.5] for s in range(1, 100)]
    falling = [[s, 1.0 - s / 200, 0.5] for s in range(1, 100)]
    note = "drawLosses({steps: 100, keys: ['total', 'rec'], losses: %s}); return document.getElementById('loss-note').textContent;"
    assert "rose early" in d.execute_script(note % json.dumps(rising))
    assert d.execute_script(note % json.dumps(falling)) == ""


# ---- what a user of animation tools expects ---------------------------------------------------------
def test_zoom_and_pan_keep_painting_where_the_pointer_is(driver, server):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.actions.wheel_input import ScrollOrigin
    from selenium.webdriver.common.keys import Keys

    d = driver
    _project(server, "zoom", build=False)
    _open(d, server, "zoom", "template")
    wait(d, "state.ref && state.parts.length === 2", what="the layers")
    canvas = by_id(d, "paint-canvas")
    w, h = d.execute_script("const r = arguments[0].getBoundingClientRect(); return [r.width, r.height];", canvas)
    # the wheel zooms about the pointer: the reference pixel under it stays there
    ActionChains(d).scroll_from_origin(ScrollOrigin.from_element(canvas, int(w / 4), int(h / 4)), 0, -400).perform()
    wait(d, "state.view.zoom > 1.5", what="the zoom")
    v = d.execute_script("return state.view;")
    under = d.execute_script("""const r = arguments[0].getBoundingClientRect();
        return refPoint({clientX: r.left + r.width * 3 / 4, clientY: r.top + r.height * 3 / 4});""", canvas)
    np.testing.assert_allclose(under, [48, 48], atol=0.6)
    assert "%" in by_id(d, "zoom-note").text and by_id(d, "zoom-note").text != "100 %"
    # a dab at the pointer lands on the reference pixel under it
    d.execute_script("state.active = 1; renderParts();")
    ActionChains(d).move_to_element_with_offset(canvas, int(w / 4) - 10, int(h / 4) - 10).click().perform()
    x, y = [int(round(c)) for c in under]
    assert d.execute_script(f"return state.parts[1].ctx.getImageData({x - 1}, {y - 1}, 1, 1).data[3];") > 0
    # space-drag pans and paints nothing
    painted = _painted(d, 1)
    d.execute_script("document.activeElement.blur();")
    ActionChains(d).key_down(Keys.SPACE).perform()
    drag_on(d, canvas, [(40, 40), (30, 30), (20, 20)], (64, 64))
    ActionChains(d).key_up(Keys.SPACE).perform()
    v2 = d.execute_script("return state.view;")
    assert v2["x"] > v["x"] and v2["zoom"] == v["zoom"]
    assert _painted(d, 1) == painted
    ActionChains(d).send_keys("0").perform()
    assert d.execute_script("return state.view;") == {"zoom": 1, "x": 0, "y": 0}


def test_layers_hide_lock_and_undo(driver, server):
    d = driver
    _project(server, "layers", build=False)
    _open(d, server, "layers", "template")
    wait(d, "state.ref && state.parts.length === 2", what="the layers")
    rows = lambda: by_id(d, "part-list").find_elements("css selector", "li")  # noqa: E731
    # lock: the part is not painted, and the banner says why
    rows()[1].find_element("css selector", ".part-lock").click()
    before = _painted(d, 1)
    drag_on(d, by_id(d, "paint-canvas"), [(5, 50), (60, 50)], (64, 64))
    assert _painted(d, 1) == before and "locked" in _banner(d)
    rows()[1].find_element("css selector", ".part-lock").click()
    # hidden: not drawn on the canvas
    shown = d.execute_script("return document.getElementById('paint-canvas').toDataURL();")
    rows()[1].find_element("css selector", ".part-visible").click()
    assert d.execute_script("return state.parts[1].hidden;") is True
    assert d.execute_script("return document.getElementById('paint-canvas').toDataURL();") != shown
    # layer edits are undone and redone: add, rename, move, delete
    by_id(d, "part-name").send_keys("hat")
    by_id(d, "part-add").click()
    d.execute_script("document.activeElement.blur();")
    names = "return state.parts.map(p => p.name);"
    assert d.execute_script(names) == ["body", "arm", "hat"]
    rows()[2].find_elements("css selector", "button")[0].click()  # hat one step back
    assert d.execute_script(names) == ["body", "hat", "arm"]
    rows()[0].find_elements("css selector", "button")[2].click()  # delete body
    assert d.execute_script(names) == ["hat", "arm"]
    for expected in (["body", "hat", "arm"], ["body", "arm", "hat"], ["body", "arm"]):
        d.execute_script("undo();")
        assert d.execute_script(names) == expected
    d.execute_script("redo(); redo(); redo();")
    assert d.execute_script(names) == ["hat", "arm"]
    assert d.execute_script("return undo() && state.parts.length === 3;")


def test_a_project_is_deleted_after_a_question(driver, server):
    d = driver
    _api(server, "POST", "api/projects", {"name": "doomed", "canvas_size": 32})
    d.get(server["url"])
    wait(d, "state.studio && busy === 0", what="the start screen")
    delete = lambda: next(li for li in by_id(d, "project-list").find_elements("css selector", "li")  # noqa: E731
                          if li.text.startswith("doomed")).find_element("css selector", ".project-delete")
    _answer_confirms(d, False)
    delete().click()
    assert d.execute_script("return window.asked.length;") == 1 and (server["workspace"] / "doomed").is_dir()
    _answer_confirms(d, True)
    delete().click()
    wait(d, "busy === 0 && !state.studio.projects.some(p => p.name === 'doomed')", what="the deleted project")
    assert not (server["workspace"] / "doomed").exists() and _banner(d) is None


def test_joints_are_named_by_their_parts_and_dragged(driver, server):
    d = driver
    built = _project(server, "joints")
    _open(d, server, "joints", "template")
    wait(d, "state.puppet && state.ref", what="the puppet")
    (a, b, x, y), = built["info"]["joints"]
    assert by_id(d, "joint-list").text.startswith(f"{a} – {b} at")
    drag_on(d, by_id(d, "paint-canvas"), [(x, y), (x + 2, y + 1), (x + 4, y + 2)], (64, 64))
    wait(d, "busy === 0 && state.puppet && state.puppet.info.joints.length === 1 && "
            f"Math.abs(state.puppet.info.joints[0][2] - {x}) > 1", what="the moved joint")
    edits = json.loads((server["workspace"] / "joints" / "template" / "joints.json").read_text())["joints"]
    assert edits[0]["parts"] == [a, b] and abs(edits[0]["at"][0] - (x + 4)) < 1.5, edits


def test_build_warnings_are_in_the_pages_words(driver, server):
    d = driver
    built = _project(server, "loose", parts=("body", "arm", "hat"))
    assert any("hat" in w for w in built["info"]["warnings"]), built["info"]["warnings"]
    _open(d, server, "loose", "template")
    wait(d, "state.puppet && state.ref", what="the puppet")
    shown = [li.text for li in by_id(d, "puppet-warnings").find_elements("css selector", "li")]
    hat = next(w for w in shown if "'hat'" in w)
    assert "move freely" in hat and "/" not in hat and ".png" not in hat, hat
    assert not any("--" in w for w in shown), shown


def test_the_training_time_is_estimated_by_timed_steps(driver, server):
    d = driver
    _project(server, "timed")
    _open(d, server, "timed", "train")
    d.execute_script("document.getElementById('train-steps').value = '1000';"
                     "document.getElementById('train-batch').value = '2';")
    by_id(d, "train-estimate").click()
    wait(d, "busy === 0 && document.getElementById('estimate-note').textContent.startsWith('about')", timeout=120,
         what="the estimate")
    note = by_id(d, "estimate-note").text
    assert "for 1000 steps at 32 px, batch 2" in note and "measured: 4 steps" in note, note
    assert not (server["workspace"] / "timed" / "run").exists()


def test_a_joint_is_added_by_a_shift_click_where_two_parts_overlap(driver, server):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.keys import Keys

    d = driver
    built = _project(server, "addj")
    _open(d, server, "addj", "template")
    wait(d, "state.puppet && state.ref", what="the puppet")
    (a, b, x, y), = built["info"]["joints"]
    canvas = by_id(d, "paint-canvas")
    drag_on(d, canvas, [(x, y)], (64, 64))  # a click releases it
    wait(d, "busy === 0 && state.puppet && state.puppet.info.joints.length === 0", what="the released joint")
    w = d.execute_script("return arguments[0].getBoundingClientRect().width;", canvas)
    at = (32, 28)  # where the two bands overlap, off the old joint
    off = [int(round(c * w / 64 - w / 2)) for c in at]
    ActionChains(d).key_down(Keys.SHIFT).move_to_element_with_offset(canvas, *off).click().key_up(Keys.SHIFT).perform()
    wait(d, "busy === 0 && state.puppet && state.puppet.info.joints.length === 1", what="the added joint")
    j = d.execute_script("return state.puppet.info.joints[0];")
    assert sorted(j[:2]) == sorted([a, b]) and abs(j[2] - at[0]) < 3 and abs(j[3] - at[1]) < 3, j


def test_a_finished_run_trains_more_steps(driver, server, trained):
    d = driver  # last: it changes the trained run (2 steps, then 4)
    _open(d, server, trained, "train")
    wait(d, "!document.getElementById('train-more-box').hidden", what="the more-steps control")
    d.execute_script("document.getElementById('train-more-steps').value = '2';")
    by_id(d, "train-more").click()
    wait(d, "busy === 0 && document.getElementById('train-text').textContent.startsWith('done: step 4 of 4')",
         timeout=120, what="the longer run")
    assert _banner(d) is None
    log = (server["workspace"] / trained / "train.log").read_text()
    assert "--resume --steps 4" in log
