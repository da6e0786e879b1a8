"""The start screen's server (neuralpuppet.serve.studio) through its HTTP API: projects, frames
in, the painted template, the puppet and its joints, training jobs, keypoints, bad input.
The same walk in a real browser is tests/test_browser.py."""

from __future__ import annotations

import base64
import io
import json
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from neuralpuppet.data.synth import SynthConfig, synthesize, write_character
from neuralpuppet.serve.studio import create_studio


def _url(mask: np.ndarray) -> str:
    rgba = np.zeros(mask.shape + (4,), np.uint8)
    rgba[mask] = 255
    buf = io.BytesIO()
    Image.fromarray(rgba).save(buf, "PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _bands(H: int, W: int):
    a = np.zeros((H, W), bool)
    a[H // 2 - 8:H // 2 + 8, 10:W - 10] = True
    b = np.zeros((H, W), bool)
    b[8:H - 8, W // 2 - 6:W // 2 + 6] = True
    return a, b


@pytest.fixture(scope="module")
def char(tmp_path_factory):
    root = tmp_path_factory.mktemp("studio_api")
    c = synthesize(SynthConfig(frames=10, size=64, seed=5))
    return {"frames": write_character(c, root / "char") / "frames", "root": root}


@pytest.fixture()
def client(char, tmp_path):
    app = create_studio(tmp_path / "ws", tmp_dir=tmp_path / "tmp")
    with TestClient(app, base_url="http://127.0.0.1") as c:
        c.ws = tmp_path / "ws"
        yield c


def _project_with_puppet(c, char, name="p"):
    assert c.post("/api/projects", json={"name": name, "canvas_size": 32}).status_code == 200
    r = c.post(f"/api/projects/{name}/frames/path", json={"path": str(char["frames"])})
    assert r.status_code == 200, r.text
    assert c.post(f"/api/projects/{name}/reference", json={"frame": 0}).status_code == 200
    a, b = _bands(64, 64)
    r = c.post(f"/api/projects/{name}/template", json={"parts": [{"name": "body", "mask": _url(a)},
                                                                {"name": "arm", "mask": _url(b)}]})
    assert r.status_code == 200, r.text
    r = c.post(f"/api/projects/{name}/puppet", json={})
    assert r.status_code == 200, r.text
    return r.json()


def test_projects_are_named_safely_and_once(client):
    assert client.post("/api/projects", json={"name": "Fröhlich 2", "canvas_size": 64}).status_code == 200
    r = client.post("/api/projects", json={"name": "Fröhlich 2"})
    assert r.status_code == 409 and "already exists" in r.json()["error"]
    for bad in ("../up", "a/b", ".hidden", "_x"):
        r = client.post("/api/projects", json={"name": bad})
        assert r.status_code == 400 and "project name" in r.json()["error"], bad
    r = client.post("/api/projects", json={"name": "odd", "canvas_size": 100})
    assert r.status_code == 400 and "power of two" in r.json()["error"]
    listing = client.get("/api/studio").json()
    assert [p["name"] for p in listing["projects"]] == ["Fröhlich 2"]
    assert client.get("/api/projects/nope").status_code == 404


def test_frames_from_a_path_give_the_split_and_a_contact_sheet(client, char):
    client.post("/api/projects", json={"name": "p", "canvas_size": 32})
    r = client.post("/api/projects/p/frames/path", json={"path": str(char["frames"] / "missing")})
    assert r.status_code == 400 and "no such file or folder" in r.json()["error"]
    doc = client.post("/api/projects/p/frames/path", json={"path": str(char["frames"])}).json()
    assert doc["count"] == 10 and {f["split"] for f in doc["frames"]} == {"train", "test"}
    assert doc["frames"][0]["size"] == [64, 64]
    sheet = np.array(Image.open(io.BytesIO(client.get("/api/projects/p/frames/sheet.png").content)))
    assert sheet.ndim == 3 and sheet.shape[0] > 32 * 3
    full = np.array(Image.open(io.BytesIO(client.get("/api/projects/p/frames/3.png").content)))
    canvas = np.array(Image.open(io.BytesIO(client.get("/api/projects/p/frames/3.png?canvas=1").content)))
    assert full.shape[:2] == (64, 64) and canvas.shape[:2] == (32, 32)
    # the reference frame always trains
    doc = client.post("/api/projects/p/reference", json={"frame": 7}).json()
    assert doc["reference"] == doc["frames"][7]["name"] and doc["frames"][7]["split"] == "train"
    assert client.post("/api/projects/p/reference", json={"frame": 99}).status_code == 404


def test_uploads_images_and_refuses_a_non_image(client, char):
    client.post("/api/projects", json={"name": "up", "canvas_size": 32})
    r = client.post("/api/projects/up/frames/upload", content=b"hello", headers={"x-filename": "notes.txt"})
    assert r.status_code == 415 and "not a readable image" in r.json()["error"]
    for f in sorted(char["frames"].glob("*.png"))[:3]:
        r = client.post("/api/projects/up/frames/upload", content=f.read_bytes(),
                        headers={"x-filename": "b%C3%A4r.png"})  # "bär.png", percent-encoded
        assert r.status_code == 200, r.text
    doc = r.json()
    assert doc["count"] == 3 and {f["name"] for f in doc["frames"]} == {"bär.png", "bär-2.png", "bär-3.png"}
    r = client.post("/api/projects/up/frames/upload?kind=video", content=b"x", headers={"x-filename": "a.png"})
    assert r.status_code == 415 and "not a video" in r.json()["error"]


def test_local_paths_are_refused_off_loopback(char, tmp_path):
    app = create_studio(tmp_path / "ws", tmp_dir=tmp_path / "tmp", local_paths=False)
    with TestClient(app, base_url="http://127.0.0.1") as c:
        c.post("/api/projects", json={"name": "p"})
        r = c.post("/api/projects/p/frames/path", json={"path": str(char["frames"])})
        assert r.status_code == 403 and "upload" in r.json()["error"]
        assert c.post("/api/projects/p/template/import", json={"path": "/etc"}).status_code == 403
        assert c.get("/api/studio").json()["local_paths"] is False


def test_template_masks_are_checked(client, char):
    client.post("/api/projects", json={"name": "p", "canvas_size": 32})
    client.post("/api/projects/p/frames/path", json={"path": str(char["frames"])})
    a, b = _bands(64, 64)
    r = client.post("/api/projects/p/template", json={"parts": [{"name": "body", "mask": _url(a)}]})
    assert r.status_code == 409 and "reference" in r.json()["error"]
    client.post("/api/projects/p/reference", json={"frame": 0})
    r = client.post("/api/projects/p/template", json={"parts": [{"name": "body", "mask": _url(a[:32])}]})
    assert r.status_code == 400 and "64 x 32" in r.json()["error"]
    r = client.post("/api/projects/p/template", json={"parts": [{"name": "body", "mask": _url(a & False)}]})
    assert r.status_code == 400 and "nothing painted" in r.json()["error"]
    r = client.post("/api/projects/p/template", json={"parts": [{"name": "x", "mask": _url(a)},
                                                               {"name": "x", "mask": _url(b)}]})
    assert r.status_code == 400 and "same name" in r.json()["error"]
    r = client.post("/api/projects/p/puppet", json={})
    assert r.status_code == 409 and "paint" in r.json()["error"]


def test_built_puppet_is_what_the_saved_command_rebuilds(client, char):
    import shlex
    import subprocess
    import sys

    doc = _project_with_puppet(client, char)
    info = doc["info"]
    assert info["parts"] == ["body", "arm"] and len(info["joints"]) == 1
    assert len(doc["mesh"]["vertices"]) == info["vertices"] and len(doc["mesh"]["faces"]) == info["triangles"]
    tpl = client.ws / "p" / "template"
    assert sorted(f.name for f in (tpl / "masks").iterdir()) == ["00_body.png", "01_arm.png"]
    assert (tpl / "order.txt").read_text().split() == ["body", "arm"]
    # the label map: the front-most part where the two overlap, and it reads back as the same parts
    from neuralpuppet.puppet.sources import read_parts

    src = read_parts(tpl / "labels.png", tpl / "reference.png")
    a, b = _bands(64, 64)
    assert [part.name for part in src.parts] == ["body", "arm"]
    assert (src.parts[1].mask == b).all() and (src.parts[0].mask == (a & ~b)).all()
    # the command of BUILD.txt, run as a user would, gives the same puppet
    cmd = [line for line in (tpl / "BUILD.txt").read_text().splitlines() if line.startswith("neuralpuppet")][0]
    args = shlex.split(cmd)[1:]
    out = client.ws / "rebuilt"
    args[args.index("--out") + 1] = str(out)
    subprocess.run([sys.executable, "-m", "neuralpuppet", *args], check=True, capture_output=True)
    a = json.loads((client.ws / "p" / "puppet" / "puppet.json").read_text())
    b = json.loads((out / "puppet.json").read_text())
    assert a["vertices"] == b["vertices"] and a["faces"] == b["faces"] and a["joints"] == b["joints"]
    # releasing the joint writes the joints file; an empty edit list goes back to the automatic joints
    a_name, b_name = info["joints"][0][:2]
    r = client.post("/api/projects/p/puppet", json={"joints": [{"parts": [a_name, b_name], "remove": True}]})
    assert r.status_code == 200 and r.json()["info"]["joints"] == []
    assert json.loads((tpl / "joints.json").read_text())["joints"] == [{"parts": [a_name, b_name], "remove": True}]
    assert "--joints" in (tpl / "BUILD.txt").read_text()
    r = client.post("/api/projects/p/puppet", json={"joints": []})
    assert len(r.json()["info"]["joints"]) == 1 and not (tpl / "joints.json").exists()


def _wait_state(c, name, states, timeout=120):
    t0 = time.time()
    while time.time() - t0 < timeout:
        s = c.get(f"/api/projects/{name}/train").json()
        if s["state"] in states:
            return s
        time.sleep(0.3)
    raise AssertionError(f"job of {name} still {s['state']} after {timeout} s: {s.get('log')}")


def test_training_jobs_one_at_a_time_stop_and_resume(client, char):
    _project_with_puppet(client, char, "a")
    _project_with_puppet(client, char, "b")
    r = client.post("/api/projects/a/train/resume")
    assert r.status_code == 409 and "no stopped run" in r.json()["error"]
    r = client.post("/api/projects/a/train", json={"steps": 3000, "batch_size": 2, "search": False, "pose_augment": 0})
    assert r.status_code == 200 and r.json()["state"] == "running"
    r = client.post("/api/projects/b/train", json={"steps": 10, "search": False})
    assert r.status_code == 409 and "already running (project 'a'" in r.json()["error"]
    # progress from the trainer's own file, then stop: it finishes its step and writes its checkpoint
    t0 = time.time()
    while not ((client.get("/api/projects/a/train").json().get("progress") or {}).get("step", 0) > 0):
        assert time.time() - t0 < 60, client.get("/api/projects/a/train").json()
        time.sleep(0.2)
    assert client.post("/api/projects/a/train/stop").status_code == 200
    s = _wait_state(client, "a", {"stopped", "failed", "done"})
    assert s["state"] == "stopped", s
    step = s["progress"]["step"]
    assert 0 < step < 3000 and s["progress"]["state"] == "stopped"
    assert (client.ws / "a" / "run" / "checkpoint.pt").is_file()
    r = client.post("/api/projects/a/train", json={"steps": 5})
    assert r.status_code == 409 and "already has a run" in r.json()["error"]
    # resume continues from the checkpoint; stop again at once
    assert client.post("/api/projects/a/train/resume").json()["resume"] is True
    client.post("/api/projects/a/train/stop")
    s = _wait_state(client, "a", {"stopped", "failed", "done"})
    assert s["state"] == "stopped" and s["progress"]["step"] >= step
    # the other project may train now, to the end, and then opens in the posing page
    r = client.post("/api/projects/b/train", json={"steps": 8, "batch_size": 2, "search": False, "pose_augment": 0})
    assert r.status_code == 200
    s = _wait_state(client, "b", {"done", "failed"})
    assert s["state"] == "done", s
    assert s["progress"]["step"] == 8 and len(s["progress"]["losses"]) == 8
    assert client.get("/api/projects/b/train/preview.png").headers["content-type"] == "image/png"
    info = client.get("/runs/b/api/info").json()
    assert info["canvas_size"] == 32 and len(info["frames"]) == 10
    assert client.get("/runs/b", follow_redirects=False).status_code in (307, 308)
    assert client.get("/runs/nope/api/info").status_code == 404
    # a workspace that holds runs trained elsewhere (RUN/ or NAME/run/) lists them beside the projects
    import shutil

    shutil.copytree(client.ws / "b" / "run", client.ws / "elsewhere" / "run")
    shutil.copytree(client.ws / "b" / "run", client.ws / "plain")
    listing = client.get("/api/studio").json()
    assert {r["name"] for r in listing["runs"]} == {"elsewhere", "plain"}
    assert client.get("/runs/plain/api/info").json()["run"] == "plain"


def test_keypoints_saved_as_point_tracks(client, char):
    from neuralpuppet.data.truth import load_truth

    client.post("/api/projects", json={"name": "k", "canvas_size": 32})
    names = [f["name"] for f in client.post("/api/projects/k/frames/path",
                                            json={"path": str(char["frames"])}).json()["frames"]]
    body = {"points": ["nose", "tail"], "frames": {names[0]: {"nose": [10, 12], "tail": [40.5, 50, 0]},
                                                   names[3]: {"nose": [11, 13]}}}
    r = client.put("/api/projects/k/keypoints", json=body)
    assert r.status_code == 200 and r.json() == {"saved": str(client.ws / "k" / "keypoints.json"), "points": 2,
                                                 "frames": 2}
    tracks = load_truth(client.ws / "k" / "keypoints.json").tracks
    xy, vis = tracks.for_frames([names[0], names[3]])
    np.testing.assert_allclose(xy[0], [[10, 12], [40.5, 50]])
    assert vis.tolist() == [[True, False], [True, False]] and np.isnan(xy[1, 1]).all()
    assert client.get("/api/projects/k/keypoints").json()["frames"][names[0]]["tail"] == [40.5, 50.0, 0]
    for bad, msg in (({"points": ["a"], "frames": {names[0]: {"a": [70, 1]}}}, "outside the 64 x 64 frame"),
                     ({"points": ["a"], "frames": {"nope.png": {"a": [1, 1]}}}, "no frame"),
                     ({"points": ["a"], "frames": {names[0]: {"b": [1, 1]}}}, "not in the list"),
                     ({"points": ["a", "a"], "frames": {}}, "unique")):
        r = client.put("/api/projects/k/keypoints", json=bad)
        assert r.status_code == 400 and msg in r.json()["error"], (bad, r.json())


def test_template_imports_masks_and_layered_files(client, char, tmp_path):
    from neuralpuppet.puppet.sources import write_ora

    client.post("/api/projects", json={"name": "i", "canvas_size": 32})
    client.post("/api/projects/i/frames/path", json={"path": str(char["frames"])})
    r = client.post("/api/projects/i/template/import", json={"path": str(tmp_path)})
    assert r.status_code == 409 and "reference" in r.json()["error"]
    client.post("/api/projects/i/reference", json={"frame": 0})
    r = client.post("/api/projects/i/template/import", json={"path": str(tmp_path)})
    assert r.status_code == 400 and "no mask images" in r.json()["error"]
    a, b = _bands(64, 64)
    folder = tmp_path / "masks"
    folder.mkdir()
    for k, (n, m) in enumerate((("body", a), ("arm", b))):
        Image.fromarray((m * 255).astype(np.uint8)).save(folder / f"{k:02d}_{n}.png")
    doc = client.post("/api/projects/i/template/import", json={"path": str(folder)}).json()
    assert [q["name"] for q in doc["parts"]] == ["body", "arm"]
    got = np.array(Image.open(io.BytesIO(base64.b64decode(doc["parts"][1]["mask"].split(",", 1)[1]))))
    assert ((got[..., 3] > 0) == b).all()
    # an ORA upload: its layers, bottom first; a layered file of another size is refused
    layers = [("torso", np.dstack([np.full((64, 64, 3), 90, np.uint8), (a * 255).astype(np.uint8)])),
              ("head", np.dstack([np.full((64, 64, 3), 200, np.uint8), (b * 255).astype(np.uint8)]))]
    ora = write_ora(tmp_path / "char.ora", layers)
    doc = client.post("/api/projects/i/template/upload", content=ora.read_bytes()).json()
    assert [q["name"] for q in doc["parts"]] == ["torso", "head"]
    small = write_ora(tmp_path / "small.ora", [(n, im[:32, :32]) for n, im in layers])
    r = client.post("/api/projects/i/template/upload", content=small.read_bytes())
    assert r.status_code == 400 and "64x64" in r.json()["error"] and "32x32" in r.json()["error"]


def test_training_both_stages_from_the_page(client, char):
    """stage "all": the refinement stage follows, with its own progress and preview."""
    _project_with_puppet(client, char, "g")
    r = client.post("/api/projects/g/train", json={"steps": 6, "batch_size": 2, "search": False, "pose_augment": 0,
                                                  "stage": "all", "refine_steps": 3})
    assert r.status_code == 200, r.text
    s = _wait_state(client, "g", {"done", "failed"}, timeout=180)
    assert s["state"] == "done", s
    p = s["progress"]
    assert p["stage"] == "refine" and p["step"] == p["steps"] == 3 and p["keys"] == ["l1", "wasserstein"]
    assert (client.ws / "g" / "run" / "refine" / "checkpoint.pt").is_file()
    png = client.get("/api/projects/g/train/preview.png")
    assert png.status_code == 200
    assert png.content == (client.ws / "g" / "run" / "refine" / "preview.png").read_bytes()
    assert "--stage all --refine-steps 3" in (client.ws / "g" / "train.log").read_text()
    assert client.get("/runs/g/api/info").json()["has_generator"] is True


def test_serve_opens_the_page_its_folder_asks_for(tiny_run, tmp_path, capsys):
    """serve RUN: the posing page; serve FOLDER (or no folder: --workspace): the start screen;
    a folder that looks like a broken run: the posing page's loader says what is wrong."""
    import argparse

    from neuralpuppet.cli.serve import make_app
    from neuralpuppet.errors import NeuralPuppetError

    def args(run, workspace=tmp_path / "ws"):
        return argparse.Namespace(run=run, workspace=workspace, device="cpu")

    with TestClient(make_app(args(tiny_run["dir"]), None, True), base_url="http://127.0.0.1") as c:
        assert c.get("/api/info").status_code == 200 and c.get("/api/studio").status_code == 404
    for a in (args(None), args(tmp_path / "folder")):
        (tmp_path / "folder").mkdir(exist_ok=True)
        with TestClient(make_app(a, None, True), base_url="http://127.0.0.1") as c:
            assert c.get("/api/studio").json()["local_paths"] is True
    assert (tmp_path / "ws").is_dir()
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text("{}")
    with pytest.raises(NeuralPuppetError):
        make_app(args(broken), None, True)
    with pytest.raises(NeuralPuppetError, match="no such run folder"):
        make_app(args(tmp_path / "missing"), None, True)


def test_keypoints_from_the_page_are_what_evaluate_scores(client, char, tmp_path):
    """Points saved through the page give `evaluate` the same PCK tables as the same points
    written directly in the point-tracks format (here: the synthetic character's true points)."""
    from neuralpuppet.cli import main
    from neuralpuppet.data.truth import PointTracks, load_truth

    _project_with_puppet(client, char, "e")
    client.post("/api/projects/e/train", json={"steps": 8, "batch_size": 2, "search": False, "pose_augment": 0})
    assert _wait_state(client, "e", {"done", "failed"})["state"] == "done"
    truth = load_truth(char["frames"].parent).tracks
    frames = {}
    for i, f in enumerate(truth.frames):
        frames[f] = {n: ([float(x), float(y)] if truth.visible[i, j] else [float(x), float(y), 0])
                     for j, (n, (x, y)) in enumerate(zip(truth.names, truth.xy[i])) if np.isfinite(x)}
    r = client.put("/api/projects/e/keypoints", json={"points": list(truth.names), "frames": frames})
    assert r.status_code == 200, r.text
    direct = tmp_path / "direct.json"
    direct.write_text(json.dumps(PointTracks(truth.names, truth.frames, truth.xy, truth.visible,
                                             (None,) * len(truth.names)).to_json()))
    tables = []
    for gt, out in ((client.ws / "e" / "keypoints.json", tmp_path / "a"), (direct, tmp_path / "b")):
        assert main(["evaluate", str(client.ws / "e" / "run"), "--ground-truth", str(gt), "--out", str(out),
                     "--no-dae", "--flow", "dis", "--quiet"]) == 0
        sets = json.loads((out / "results.json").read_text())["correspondence"]["sets"]
        tables.append(json.dumps({k: {s: v[s] for s in ("reference", "pairs") if s in v} for k, v in sets.items()},
                                 sort_keys=True))
    assert "pck@0.05" in tables[0] and tables[0] == tables[1]


def test_an_imported_label_map_builds_the_puppet_puppet_build_makes(client, tmp_path):
    """gbot's label map imported on the page, saved, built: the same puppet (6 joints from the
    parts grown under each other) as `puppet build` from the label map itself; the parts'
    modal masks would give no joint if they were built as a mask folder."""
    from pathlib import Path

    from neuralpuppet.cli import main

    gbot = Path(__file__).parent / "fixtures" / "gbot_mini"
    order = "RightArm,RightLeg,Body,LeftLeg,Head,Chin,LeftArm"
    client.post("/api/projects", json={"name": "gbot", "canvas_size": 128})
    names = [f["name"] for f in client.post("/api/projects/gbot/frames/path",
                                            json={"path": str(gbot / "frames")}).json()["frames"]]
    client.post("/api/projects/gbot/reference", json={"frame": names.index("rest_000.png")})
    doc = client.post("/api/projects/gbot/template/import",
                      json={"path": str(gbot / "masks" / "rest_000.png"), "order": order}).json()
    assert [q["name"] for q in doc["parts"]] == order.split(",")
    assert client.post("/api/projects/gbot/template", json={"parts": doc["parts"]}).status_code == 200
    built = client.post("/api/projects/gbot/puppet", json={}).json()
    assert len(built["info"]["joints"]) == 6 and "labels.png" in (client.ws / "gbot" / "template" / "BUILD.txt").read_text()
    out = tmp_path / "cli"
    assert main(["puppet", "build", "--image", str(gbot / "frames" / "rest_000.png"), "--parts",
                 str(gbot / "masks" / "rest_000.png"), "--order", order, "--out", str(out)]) == 0
    a = json.loads((client.ws / "gbot" / "puppet" / "puppet.json").read_text())
    b = json.loads((out / "puppet.json").read_text())
    assert a["vertices"] == b["vertices"] and a["faces"] == b["faces"] and a["joints"] == b["joints"]
