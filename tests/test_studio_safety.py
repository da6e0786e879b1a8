"""The studio's data-loss cases (issue 34): frames replaced only once the new ones have loaded,
state-changing requests from pages of another origin refused, parallel uploads serialised, one
trainer per run (a lock with its PID, re-attached after a server was killed), and a bounded
number of numbered training previews."""

from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image
from test_studio import _project_with_puppet, _wait_state, char, client  # noqa: F401 (fixtures)

from neuralpuppet.serve.studio import create_studio

pytestmark = pytest.mark.usefixtures("one_thread")

FOREIGN = {"Origin": "http://evil.example", "Sec-Fetch-Site": "cross-site"}


def _upload(c, name, data, filename, headers=None, **params):
    return c.post(f"/api/projects/{name}/frames/upload", params=params, content=data,
                  headers={"x-filename": filename, **(headers or {})})


def _project_with_frames(c, char, name, n):
    assert c.post("/api/projects", json={"name": name, "canvas_size": 32}).status_code == 200
    files = sorted(char["frames"].glob("*.png"))[:n]
    for f in files:
        r = _upload(c, name, f.read_bytes(), f.name)
        assert r.status_code == 200, r.text
    return files


def _frame_files(c, name):
    return sorted(p.name for p in (c.ws / name / "frames").iterdir())


def _one_line(r, status, *words):
    msg = r.json()["error"]
    assert r.status_code == status and "\n" not in msg and all(w in msg for w in words), (r.status_code, msg)


# ---- 4: new frames are read and checked before the old ones go ------------------------------------
def test_a_damaged_video_or_a_grid_that_does_not_fit_keeps_the_frames(client, char):
    files = _project_with_frames(client, char, "keep", 4)
    before = _frame_files(client, "keep")
    try:  # a recording cut off half-way (no index at its end)
        import imageio.v3 as iio

        video = iio.imwrite("<bytes>", np.stack([np.array(Image.open(f).convert("RGB")) for f in files]),
                            plugin="FFMPEG", extension=".mp4", fps=10)
    except Exception:  # noqa: BLE001 (no ffmpeg: the start of an MP4 alone)
        video = b"\x00\x00\x00\x20ftypisom\x00\x00\x02\x00isomiso2avc1mp41" + b"\x00\x00\x10\x00mdat" + b"\x17" * 300
    r = _upload(client, "keep", video[:len(video) // 2], "clip.mp4", kind="video")
    _one_line(r, 400, "clip.mp4", "cannot read frames")
    assert ".frames-new" not in r.json()["error"]  # names the file, not the staging folder
    r = _upload(client, "keep", files[0].read_bytes(), "sheet.png", kind="sheet", sheet_grid="3x3")
    _one_line(r, 400, "does not divide")
    doc = client.get("/api/projects/keep")
    assert doc.status_code == 200 and doc.json()["frames"]["count"] == 4
    assert _frame_files(client, "keep") == before
    assert not [p for p in (client.ws / "keep").iterdir() if p.name.startswith(".frames")]  # nothing left over
    # frames that load still replace them: a sheet, a GIF, then images again
    r = _upload(client, "keep", files[0].read_bytes(), "sheet.png", kind="sheet", sheet_grid="1x1")
    assert r.status_code == 200 and r.json()["count"] == 1 and _frame_files(client, "keep") == ["sheet.png"]
    import io

    gif = io.BytesIO()
    ims = [Image.open(f).convert("RGB") for f in files[:3]]
    ims[0].save(gif, "GIF", save_all=True, append_images=ims[1:], duration=100)
    r = _upload(client, "keep", gif.getvalue(), "clip.gif", kind="video")
    assert r.status_code == 200 and r.json()["count"] == 3 and r.json()["saved"] == "clip.gif", r.text
    assert client.get("/api/projects/keep").json()["frames"]["source"].endswith("frames/clip.gif")
    r = _upload(client, "keep", files[1].read_bytes(), files[1].name)
    assert r.status_code == 200 and r.json()["count"] == 1 and _frame_files(client, "keep") == [files[1].name]


# ---- 5: other origins change nothing ---------------------------------------------------------------
def test_requests_from_another_origin_are_refused(client, char):
    files = _project_with_frames(client, char, "o", 3)
    sheet = files[0].read_bytes()
    # the attack of the issue: a text/plain form post from any page, no preflight
    for headers in (FOREIGN, {"Origin": "http://evil.example"}, {"Sec-Fetch-Site": "cross-site"},
                    {"Sec-Fetch-Site": "same-site"}, {"Origin": "null"}, {"Origin": "http://127.0.0.1:9999"},
                    {"Origin": "https://127.0.0.1"}):
        r = _upload(client, "o", sheet, "x.png", headers={"Content-Type": "text/plain", **headers},
                    kind="sheet", sheet_grid="1x1")
        _one_line(r, 403, "refused", "another")
    assert client.get("/api/projects/o").json()["frames"]["count"] == 3
    # every state-changing route of the start screen, a JSON body sent as text/plain too
    for method, path, body in (("post", "/api/projects", {"name": "new"}), ("post", "/api/projects/o/reference",
                                                                            {"frame": 0}),
                               ("post", "/api/projects/o/template", {"parts": []}),
                               ("post", "/api/projects/o/template/upload", None),
                               ("post", "/api/projects/o/puppet", {}), ("post", "/api/projects/o/train", {}),
                               ("post", "/api/projects/o/train/stop", None),
                               ("post", "/api/projects/o/train/resume", None),
                               ("put", "/api/projects/o/keypoints", {"points": []}),
                               ("post", "/runs/o/api/sessions", {"frame": 0})):
        r = client.request(method.upper(), path, content=json.dumps(body) if body is not None else b"",
                           headers={"Content-Type": "text/plain", **FOREIGN})
        _one_line(r, 403, "refused")
    assert not (client.ws / "new").exists()
    # the page itself (same origin), and clients that send neither header, pass; reading passes
    same = {"Origin": "http://127.0.0.1", "Sec-Fetch-Site": "same-origin"}
    assert _upload(client, "o", sheet, "y.png", headers=same).status_code == 200
    assert client.get("/api/projects/o", headers=FOREIGN).status_code == 200
    assert client.post("/api/projects", json={"name": "plain"}).status_code == 200


def test_the_posing_page_refuses_other_origins(tiny_run, tmp_path):
    from neuralpuppet.serve.app import create_app

    app = create_app(tiny_run["dir"], tmp_dir=tmp_path / "tmp", warm_up=False)
    with TestClient(app, base_url="http://127.0.0.1:8765") as c:
        for method, path in (("POST", "/api/sessions"), ("POST", "/api/sessions/upload"), ("DELETE", "/api/sessions/x"),
                             ("POST", "/api/inbetween"), ("POST", "/api/correspond")):
            r = c.request(method, path, content=b'{"frame": 0}', headers={"Content-Type": "text/plain", **FOREIGN})
            _one_line(r, 403, "refused")
        r = c.post("/api/sessions", json={"frame": 0}, headers={"Origin": "http://127.0.0.1:8765"})
        assert r.status_code == 200, r.text
        assert c.delete(f"/api/sessions/{r.json()['id']}").status_code == 200


def test_serve_keeps_the_host_check_on_every_address():
    from neuralpuppet.cli import build_parser
    from neuralpuppet.cli.serve import allowed_host_names
    from neuralpuppet.errors import InputError

    args = build_parser().parse_args(["serve", "--host", "0.0.0.0", "--allow-host", "box.lan,10.0.0.5",
                                      "--allow-host", "[fe80::1]:8765"])
    hosts = allowed_host_names(args.host, args.allow_host)
    assert hosts == ("127.0.0.1", "localhost", "::1", "box.lan", "10.0.0.5", "fe80::1")
    assert allowed_host_names("0.0.0.0") == ("127.0.0.1", "localhost", "::1")  # never "any host"
    assert allowed_host_names("192.168.1.4") == ("127.0.0.1", "localhost", "::1", "192.168.1.4")
    with pytest.raises(InputError, match="--allow-host"):
        allowed_host_names("0.0.0.0", ["*"])


# ---- 6: parallel uploads -------------------------------------------------------------------------
def test_parallel_first_uploads_of_one_name_all_land(client, char):
    client.post("/api/projects", json={"name": "par", "canvas_size": 32})
    data = [f.read_bytes() for f in sorted(char["frames"].glob("*.png"))]
    with ThreadPoolExecutor(20) as ex:
        rs = list(ex.map(lambda k: _upload(client, "par", data[k % len(data)], "same.png"), range(20)))
    assert [r.status_code for r in rs] == [200] * 20, [r.text for r in rs if r.status_code != 200][:3]
    saved = {r.json()["saved"] for r in rs}
    assert len(saved) == 20 and set(_frame_files(client, "par")) == saved
    assert client.get("/api/projects/par").json()["frames"]["count"] == 20


# ---- 7: one trainer per run ------------------------------------------------------------------------
def test_a_killed_server_leaves_a_trainer_the_next_one_attaches_to(char, tmp_path):
    """The first studio "is killed" (no shutdown: its trainer goes on); a second one on the same
    workspace refuses a second writer, shows the orphan as running and stops it."""
    ws = tmp_path / "ws"
    first = TestClient(create_studio(ws, tmp_dir=tmp_path / "t1"), base_url="http://127.0.0.1")
    first.ws = ws
    _project_with_puppet(first, char, "a")
    r = first.post("/api/projects/a/train", json={"steps": 3000, "batch_size": 2, "search": False, "pose_augment": 0})
    assert r.status_code == 200, r.text
    orphan = first.app.state.studio.jobs.get("a")
    try:
        lock = json.loads((ws / "a" / "run.lock").read_text())
        assert lock["pid"] == orphan.process.pid
        t0 = time.time()
        while not (first.get("/api/projects/a/train").json().get("progress") or {}).get("step"):
            assert time.time() - t0 < 90, first.get("/api/projects/a/train").json()
            time.sleep(0.3)
        with TestClient(create_studio(ws, tmp_dir=tmp_path / "t2"), base_url="http://127.0.0.1") as second:
            s = second.get("/api/projects/a/train").json()
            assert s["state"] == "running" and s["attached"] == orphan.process.pid
            r = second.post("/api/projects/a/train/resume")
            _one_line(r, 409, "already running", str(orphan.process.pid))
            r = second.post("/api/projects/a/train", json={"steps": 5, "replace": True})
            _one_line(r, 409, "already running")
            # a lock alone (a server of another workspace view) refuses a second writer too
            job = second.app.state.studio.jobs.jobs.pop("a")
            r = second.post("/api/projects/a/train/resume")
            _one_line(r, 409, "another process", f"pid {orphan.process.pid}")
            second.app.state.studio.jobs.jobs["a"] = job
            assert second.post("/api/projects/a/train/stop").status_code == 200
            s = _wait_state(second, "a", {"stopped", "failed", "done"})
            assert s["state"] == "stopped", s
            assert orphan.process.wait(30) is not None
            t0 = time.time()
            while (ws / "a" / "run.lock").exists():  # released by the first studio's watcher
                assert time.time() - t0 < 10
                time.sleep(0.1)
            # the run is free again: it resumes
            r = second.post("/api/projects/a/train/resume")
            assert r.status_code == 200 and r.json()["resume"] is True, r.text
            second.post("/api/projects/a/train/stop")
            assert _wait_state(second, "a", {"stopped", "failed", "done"})["state"] in ("stopped", "done")
    finally:
        orphan.kill()


def test_a_stale_lock_does_not_block_training(tmp_path):
    from neuralpuppet.serve.jobs import lock_holder, lock_path, process_alive

    run = tmp_path / "run"
    lock_path(run).write_text(json.dumps({"pid": 2 ** 22 + 12345, "token": "1", "command": []}))
    assert lock_holder(run) is None and not lock_path(run).exists()
    assert process_alive(__import__("os").getpid()) and not process_alive(-1)


# ---- 9: previews ---------------------------------------------------------------------------------
def test_live_previews_keep_the_latest_and_a_bounded_history(tmp_path, monkeypatch):
    import neuralpuppet.deform.preview as preview_mod
    from neuralpuppet.data.synth import SynthConfig, synth_frameset, synthesize
    from neuralpuppet.deform.model import DeformConfig
    from neuralpuppet.deform.train import TrainConfig, train_deformation
    from neuralpuppet.puppet.build import BuildSettings

    ch = synthesize(SynthConfig(frames=8, size=32, seed=3))
    puppet, frames = ch.build_puppet(BuildSettings(target_edge_px=6.0)), synth_frameset(ch)
    mc = DeformConfig(canvas_size=32, latent_dim=8, encoder_base_channels=4, decoder_hidden=(16,))
    base = dict(steps=6, batch_size=2, checkpoint_every=100, search_at=(), release_at=None, pose_augment=0)
    # live previews every step (the page's 2.5 s): only preview_latest.png, not one file each
    train_deformation(puppet, frames, tmp_path / "a", mc, TrainConfig(**base, preview_every=100, preview_seconds=1e-6),
                      progress=False)
    assert (tmp_path / "a" / "preview_latest.png").is_file()
    assert sorted(p.name for p in (tmp_path / "a").glob("preview_0*.png")) == ["preview_000006.png"]
    # previews by steps: the latest PREVIEW_HISTORY
    monkeypatch.setattr(preview_mod, "PREVIEW_HISTORY", 3)
    train_deformation(puppet, frames, tmp_path / "b", mc, TrainConfig(**base, preview_every=1), progress=False)
    assert sorted(p.name for p in (tmp_path / "b").glob("preview_0*.png")) == [
        "preview_000004.png", "preview_000005.png", "preview_000006.png"]
    latest = np.array(Image.open(tmp_path / "b" / "preview_latest.png"))
    assert (latest == np.array(Image.open(tmp_path / "b" / "preview_000006.png"))).all()
