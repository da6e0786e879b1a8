"""Issue 34, item 10: the tracebacks and 500s that were left. Each is one line now: ``error: ...``
with exit status 2 on the command line, a 4xx (or 507) with ``{"error": ...}`` in the servers.

a. a checkpoint of the right puppet with other tensor shapes or a missing key (both stages);
b. a full disk while ``train``, ``puppet build``, ``fit`` and ``frames`` write (the last
   checkpoint intact);
c. frames that are all copies of one drawing (the split leaves no training frame);
d. a download named in Cyrillic (Content-Disposition, RFC 5987);
e. a drag target far off the canvas (1e30);
f. concurrent ``train`` requests with ``replace`` in the studio;
g. a project created on a full disk (created whole or not at all), and any other write of the
   servers on a full disk: 507, naming the file.
"""

from __future__ import annotations

import errno
import shutil
import sys
from concurrent.futures import ThreadPoolExecutor
from types import SimpleNamespace
from urllib.parse import quote

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient
from test_studio import _project_with_puppet, char, client  # noqa: F401 (fixtures)
from test_studio_safety import _one_line

from neuralpuppet.cli import main
from neuralpuppet.errors import CheckpointError, InputError

pytestmark = pytest.mark.usefixtures("one_thread")


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("error: "), err
    assert not any("Traceback" in line for line in err), err
    return err[-1]


def _enospc(*_args, **_kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


# ---- a: a checkpoint with other shapes or a missing key ------------------------------------------
def _damaged_run(tiny_run, tmp_path, damage: str):
    """(a copy of the tiny run, its checkpoint) with the checkpoint damaged as ``damage`` says."""
    run = shutil.copytree(tiny_run["dir"], tmp_path / "run")
    ckpt = run / "checkpoint.pt"
    state = torch.load(ckpt, weights_only=True)
    net = state["network"]
    key = next(k for k, v in net.items() if v.ndim == 2)
    if damage == "missing key":
        del net[key]
    elif damage == "other shape":
        net[key] = torch.zeros(net[key].shape[0] + 1, net[key].shape[1])
    elif damage == "not a dict":
        state["network"] = [1, 2]
    else:
        del state["puppet_hash"]
    torch.save(state, ckpt)
    return run, ckpt


@pytest.mark.parametrize("damage", ["missing key", "other shape", "not a dict", "no puppet hash"])
def test_a_deformation_checkpoint_that_does_not_fit_the_network_is_one_line(tiny_run, tmp_path, damage, capsys):
    from neuralpuppet.deform.stage import load_deformation_model

    run, ckpt = _damaged_run(tiny_run, tmp_path, damage)
    with pytest.raises(CheckpointError) as e:
        load_deformation_model(run)
    assert str(ckpt) in str(e.value) and "\n" not in str(e.value), e.value
    image = sorted(tiny_run["frames"].glob("*.png"))[0]
    assert main(["fit", str(run), str(image), "--out", str(tmp_path / "fit"), "--fit-mode", "none"]) == 2
    assert str(ckpt) in _error_line(capsys)


@pytest.mark.parametrize("damage", ["missing key", "other shape"])
def test_train_resume_of_a_checkpoint_that_does_not_fit_is_one_line(tiny_run, tmp_path, damage, capsys):
    run, ckpt = _damaged_run(tiny_run, tmp_path, damage)
    before = ckpt.read_bytes()
    assert main(["train", "--out", str(run), "--resume", "--steps", "45", "--quiet"]) == 2
    assert str(ckpt) in _error_line(capsys)
    assert ckpt.read_bytes() == before  # nothing written over it


def test_a_refinement_checkpoint_that_does_not_fit_its_generator_is_one_line(tmp_path):
    from neuralpuppet.refine.config import RefineConfig
    from neuralpuppet.refine.networks import UNetGenerator
    from neuralpuppet.refine.stage import CHECKPOINT_VERSION, load_generator
    from neuralpuppet.utils import run_folder

    cfg = RefineConfig(base_channels=4, max_channels=8, depth=2)
    weights = UNetGenerator(cfg).state_dict()
    missing = dict(weights)
    missing.pop(next(iter(missing)))
    cases = {"other shapes": (cfg.replace(base_channels=8).to_dict(), weights),
             "missing key": (cfg.to_dict(), missing),
             "config not an object": (5, weights),
             "config mistyped": ({**cfg.to_dict(), "depth": "two"}, weights),
             "no weights": (cfg.to_dict(), None)}
    for name, (config, generator) in cases.items():
        path = tmp_path / name / "checkpoint.pt"
        run_folder.save_checkpoint(path, "refine", CHECKPOINT_VERSION, {"config": config, "generator": generator})
        with pytest.raises(CheckpointError) as e:
            load_generator(path)
        assert str(path) in str(e.value) and "\n" not in str(e.value), (name, e.value)


# ---- b: a full disk --------------------------------------------------------------------------------
@pytest.mark.parametrize("raised", ["OSError", "torch's RuntimeError"])
def test_a_full_disk_in_train_keeps_the_last_checkpoint(tiny_run, tmp_path, monkeypatch, capsys, raised):
    from neuralpuppet.utils import run_folder

    run = shutil.copytree(tiny_run["dir"], tmp_path / "run")
    before = (run / "checkpoint.pt").read_bytes()
    if raised == "OSError":
        monkeypatch.setattr(torch, "save", _enospc)
    else:  # what torch.save raises on a full disk (tried on /dev/full), and the disk it leaves
        def full(*_a, **_k):
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 704 vs 598")

        monkeypatch.setattr(torch, "save", full)
        monkeypatch.setattr(run_folder.shutil, "disk_usage", lambda _p: SimpleNamespace(total=10**9, used=10**9, free=0))
    rc = main(["train", "--out", str(run), "--resume", "--steps", "41", "--quiet"])
    line = _error_line(capsys)
    assert rc == 2
    assert "no space left on device" in line.lower() and str(run / "checkpoint.pt") in line, line
    assert "intact" in line and "--resume" in line, line
    assert (run / "checkpoint.pt").read_bytes() == before
    assert not list(run.glob(".checkpoint.*")), "a temporary file was left"


@pytest.mark.parametrize("command", ["puppet build", "fit", "frames"])
def test_a_full_disk_while_writing_images_is_one_line(tiny_run, tmp_path, monkeypatch, capsys, command):
    from PIL import Image

    char_dir = tiny_run["root"] / "char"
    out = tmp_path / "out"
    argv = {"puppet build": ["puppet", "build", "--image", str(char_dir / "reference.png"), "--parts",
                             str(char_dir / "parts"), "--out", str(out)],
            "fit": ["fit", str(tiny_run["dir"]), str(sorted(tiny_run["frames"].glob("*.png"))[0]), "--out", str(out),
                    "--fit-mode", "none"],
            "frames": ["frames", str(tiny_run["frames"]), "--out", str(tmp_path / "sheet.png"), "--size", "32"]}[command]
    monkeypatch.setattr(Image.Image, "save", _enospc)
    assert main(argv) == 2
    line = _error_line(capsys)
    assert "no space left on device" in line.lower(), line
    assert str(tmp_path / ("sheet.png" if command == "frames" else "out")) in line, line
    assert ".out." not in line, line  # the file as the user knows it, not the temporary folder
    if command == "puppet build":
        assert not out.exists() and not list(tmp_path.glob(".out.*"))
    if command == "fit":
        assert "--force" in line, line
    if command == "frames":
        assert not (tmp_path / "sheet.png").exists() and not list(tmp_path.glob(".sheet.*"))


# ---- c: frames that are all copies of one drawing --------------------------------------------------
def test_train_refuses_frames_that_are_all_one_drawing(tiny_run, tmp_path, capsys):
    frames = sorted(tiny_run["frames"].glob("*.png"))
    copies = tmp_path / "copies"
    copies.mkdir()
    for i in range(6):
        shutil.copy(frames[5], copies / f"copy_{i:02d}.png")
    rc = main(["train", "--puppet", str(tiny_run["dir"] / "puppet"), "--frames", str(copies), "--out",
               str(tmp_path / "run"), "--size", "32", "--steps", "2", "--quiet"])
    line = _error_line(capsys)
    assert rc == 2 and "same drawing" in line and "no frame to train on" in line, line


# ---- d: a download named in Cyrillic ----------------------------------------------------------------
def test_downloads_named_in_cyrillic(tiny_run, tmp_path):
    from neuralpuppet.serve.app import create_app

    app = create_app(tiny_run["dir"], tmp_dir=tmp_path / "tmp", warm_up=False)
    name = "Кадр один.png"
    with TestClient(app, base_url="http://127.0.0.1") as c:
        data = sorted(tiny_run["frames"].glob("*.png"))[0].read_bytes()
        r = c.post("/api/sessions/upload", content=data, headers={"x-filename": quote(name)})
        assert r.status_code == 200, r.text
        sid = r.json()["id"]
        assert r.json()["name"] == name
        for path, want in ((f"/api/sessions/{sid}/export.png", "Кадр_один_current_rendered.png"),
                           (f"/api/sessions/{sid}/pose.json", "Кадр_один_current_pose.json")):
            r = c.get(path)
            assert r.status_code == 200, r.text
            header = r.headers["content-disposition"]
            assert header.isascii() and f"filename*=UTF-8''{quote(want)}" in header, header
            fallback = header.split('filename="', 1)[1].split('"', 1)[0]
            assert fallback.isascii() and fallback.endswith(want.rsplit(".", 1)[1]), header
    from neuralpuppet.serve.http import attachment

    assert attachment("a.png") == {"Content-Disposition": 'attachment; filename="a.png"'}
    assert attachment("Кадр.png")["Content-Disposition"].startswith('attachment; filename="download.png"; ')


# ---- e: a drag target far off the canvas ------------------------------------------------------------
def test_drag_targets_far_off_the_canvas_are_refused(tiny_run, tiny_model, tmp_path, capsys):
    from neuralpuppet.apps.constrain import constrained_deformation, locate_controls
    from neuralpuppet.serve.app import create_app

    app = create_app(tiny_run["dir"], tmp_dir=tmp_path / "tmp", warm_up=False)
    S = tiny_model.canvas_size
    with TestClient(app, base_url="http://127.0.0.1") as c:
        s = c.post("/api/sessions", json={"frame": 0}).json()
        v = np.asarray(s["vertices"])
        x, y = v[tiny_model.puppet.faces[0]].mean(0)
        r = c.post(f"/api/sessions/{s['id']}/pins", json={"x": x, "y": y})
        assert r.status_code == 200, r.text
        pid = r.json()["id"]
        for target in ([1e30, y], [x, -1e30], [-10 * S, y]):
            r = c.post(f"/api/sessions/{s['id']}/drag", json={"targets": {pid: target}})
            _one_line(r, 422, f"pin {pid}", "canvas")
        # a target a little off the canvas is still a drag
        r = c.post(f"/api/sessions/{s['id']}/drag", json={"targets": {pid: [S + 4, y]}, "image": "none"})
        assert r.status_code == 200, r.text
    controls = locate_controls(tiny_model, torch.as_tensor(v / S, dtype=torch.float32), [[x, y]])
    z0 = torch.zeros(1, tiny_model.model_config.latent_dim)
    with pytest.raises(InputError, match="canvas"):
        constrained_deformation(tiny_model, z0, controls, torch.tensor([[1e30, 0.5]]), steps=1)
    image = sorted(tiny_run["frames"].glob("*.png"))[0]
    assert main(["deform", str(tiny_run["dir"]), str(image), "--drag", f"{x:.2f},{y:.2f}:1e30,5",
                 "--out", str(tmp_path / "deform")]) == 2
    assert "--drag target" in _error_line(capsys)


# ---- f: concurrent training requests that replace the run --------------------------------------------
def test_concurrent_train_requests_with_replace_never_500(client, char, monkeypatch):
    import neuralpuppet.serve.studio as studio

    _project_with_puppet(client, char, "p")
    assert client.get("/api/projects/p/frames").status_code == 200  # the frames read once, up front
    run = client.ws / "p" / "run"
    for i in range(400):  # an earlier run, slow enough to delete for the requests to meet
        (run / f"d{i // 50}").mkdir(parents=True, exist_ok=True)
        (run / f"d{i // 50}" / f"{i}.txt").write_text("x")
    # a trainer that only waits to be stopped: the requests, not training, are under test
    monkeypatch.setattr(studio, "train_command",
                        lambda *a, **k: [sys.executable, "-c", "import time; time.sleep(60)"])
    body = {"steps": 5, "replace": True, "search": False}
    with ThreadPoolExecutor(20) as pool:
        answers = list(pool.map(lambda _: client.post("/api/projects/p/train", json=body), range(20)))
    codes = sorted(r.status_code for r in answers)
    assert codes.count(200) == 1 and codes.count(409) == 19, [(r.status_code, r.text[:120]) for r in answers]
    for r in answers:
        if r.status_code == 409:
            _one_line(r, 409, "already")
    assert client.post("/api/projects/p/train/stop").status_code == 200


# ---- g: a project created on a full disk -----------------------------------------------------------------
def test_a_project_created_on_a_full_disk_leaves_nothing(client, monkeypatch):
    import neuralpuppet.serve.studio as studio

    with monkeypatch.context() as m:
        m.setattr(studio, "write_json", _enospc)
        r = client.post("/api/projects", json={"name": "full", "canvas_size": 32})
        _one_line(r, 507, "no space left on device")
    assert list(client.ws.iterdir()) == []
    r = client.post("/api/projects", json={"name": "full", "canvas_size": 32})
    assert r.status_code == 200, r.text
    assert client.get("/api/projects/full").status_code == 200
    assert [p.name for p in client.ws.iterdir()] == ["full"]
    # the empty folder such a creation left before it was atomic no longer blocks the name
    (client.ws / "left").mkdir()
    assert client.post("/api/projects", json={"name": "left", "canvas_size": 32}).status_code == 200
    assert client.get("/api/projects/left").status_code == 200


def test_any_other_write_on_a_full_disk_is_a_507_naming_the_file(client, char, monkeypatch):
    import neuralpuppet.serve.studio as studio
    from neuralpuppet.utils import io

    assert client.post("/api/projects", json={"name": "p", "canvas_size": 32}).status_code == 200
    assert client.post("/api/projects/p/frames/path", json={"path": str(char["frames"])}).status_code == 200

    def full(path, _obj):  # the project file's write, through the atomic writer as always
        with io.atomic_path(path):
            _enospc()

    monkeypatch.setattr(studio, "write_json", full)
    r = client.post("/api/projects/p/reference", json={"frame": 0})
    _one_line(r, 507, "no space left on device", str(client.ws / "p" / "project.json"))
