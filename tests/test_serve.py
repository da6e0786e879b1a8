"""The interactive page (issue 10): every endpoint's happy path, drags, uploads, path safety, the page, the CLI."""

import io
import json
import re
import shutil
import subprocess
import threading
import time
import warnings
import zipfile

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("fastapi")
pytest.importorskip("httpx")
with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # starlette's note that it prefers httpx2 to httpx
    from fastapi.testclient import TestClient

from neuralpuppet.apps.export import ffmpeg_available
from neuralpuppet.cli import build_parser, main
from neuralpuppet.cli.serve import is_loopback
from neuralpuppet.serve.app import STATIC_DIR, create_app

S = 32
UPLOAD_LIMIT = 64 * 1024


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def run(tiny_run):
    """The shared tiny trained run (tests/conftest.py)."""
    return tiny_run


@pytest.fixture(scope="module")
def client(run):
    tmp = run["root"] / "server-tmp"
    app = create_app(run["dir"], tmp_dir=tmp, max_upload_bytes=UPLOAD_LIMIT)
    with TestClient(app, base_url="http://127.0.0.1") as c:
        c.tmp = tmp
        yield c


@pytest.fixture(scope="module")
def info(client):
    r = client.get("/api/info")
    assert r.status_code == 200
    return r.json()


def _png_array(data: bytes | str) -> np.ndarray:
    if isinstance(data, str):
        assert data.startswith("data:image/png;base64,")
        import base64

        data = base64.b64decode(data.split(",", 1)[1])
    with Image.open(io.BytesIO(data)) as im:
        assert im.format == "PNG"
        return np.array(im)


def _inside_point(info, vertices, k=0):
    """Centroid (canvas px) of the k-th face of the front-most part."""
    faces = np.asarray(info["faces"])
    vp = np.asarray(info["vertex_part"])
    fpart = vp[faces[:, 0]]
    f = faces[np.nonzero(fpart == fpart.max())[0][k]]
    return np.asarray(vertices)[f].mean(0)


def _session(client, frame=0):
    r = client.post("/api/sessions", json={"frame": frame})
    assert r.status_code == 200, r.text
    return r.json()


# ---- the page ----------------------------------------------------------------------------------
def test_page_is_served_and_references_only_local_static_files(client):
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    refs = re.findall(r'(?:src|href)="([^"]+)"', r.text)
    # relative, so that the same page works mounted under /runs/NAME/ of the studio
    assert {"static/app.js", "static/style.css"} <= set(refs)
    for ref in refs:
        if ref == "../../":  # the way back to the start screen, shown when mounted under /runs/NAME/
            continue
        assert ref.startswith("static/"), ref
        assert client.get("/" + ref).status_code == 200, ref
    for name in ("index.html", "common.js", "app.js", "style.css", "studio.html", "studio.js", "studio.css"):
        text = (STATIC_DIR / name).read_text()
        assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}/", text, re.I), f"{name} references a remote URL"
        assert "@import" not in text


def test_info_lists_frames_mesh_and_limits(info, client):
    assert info["canvas_size"] == S and info["frames"] and info["frames_error"] is None
    assert len(info["vertex_part"]) == info["num_vertices"] and np.asarray(info["faces"]).shape[1] == 3
    assert {f["split"] for f in info["frames"]} == {"train", "test"}
    assert info["max_upload_bytes"] == UPLOAD_LIMIT and info["has_generator"] is False
    img = _png_array(client.get("/api/frames/0.png").content)
    assert img.shape == (S, S, 3)
    r = client.get(f"/api/frames/{len(info['frames'])}.png")
    assert r.status_code == 404 and "no frame" in r.json()["error"]


# ---- sessions and drags ------------------------------------------------------------------------
def test_session_from_a_frame_returns_the_fit_and_images(client, info):
    d = _session(client, 1)
    assert len(d["vertices"]) == info["num_vertices"] and d["vertices"] == d["fit_vertices"]
    assert _png_array(d["input"]).shape == (S, S, 3) and _png_array(d["rendered"]).shape == (S, S, 3)
    again = client.get(f"/api/sessions/{d['id']}").json()
    assert again["vertices"] == d["vertices"] and again["pins"] == []
    ex = d["explained"]  # how well the fit explains the frame (deform/explained.py), kept with the session
    assert again["explained"] == ex and 0.0 <= ex["unexplained"] <= 1.0
    assert ex["flagged"] == (ex["unexplained"] > ex["flag_limit"])
    r = client.get(f"/api/sessions/{d['id']}/image.png", params={"which": "fit"})
    assert r.status_code == 200 and _png_array(r.content).shape == (S, S, 3)
    r = client.get(f"/api/sessions/{d['id']}/image.png", params={"kind": "generated"})
    assert r.status_code == 409 and "refinement" in r.json()["error"]
    assert client.delete(f"/api/sessions/{d['id']}").status_code == 200
    assert client.get(f"/api/sessions/{d['id']}").status_code == 404


def test_drag_returns_an_image_and_moves_the_point_towards_the_target(client, info):
    d = _session(client, 2)
    sid = d["id"]
    p = _inside_point(info, d["vertices"])
    r = client.post(f"/api/sessions/{sid}/pins", json={"x": p[0], "y": p[1]})
    assert r.status_code == 200, r.text
    pid = r.json()["id"]
    target = p + np.array([3.0, -2.0])
    before = float(np.linalg.norm(target - p))
    r = client.post(f"/api/sessions/{sid}/drag", json={"targets": {pid: target.tolist()}, "steps": 30,
                                                       "vertex_space": True})
    assert r.status_code == 200, r.text
    j = r.json()
    assert _png_array(j["rendered"]).shape == (S, S, 3)
    assert j["iterations"] >= 1 and j["distance_px"][0] < before
    at = np.asarray(j["pins"][0]["at"])
    assert np.linalg.norm(at - target) < before
    assert not np.allclose(np.asarray(j["vertices"]), np.asarray(d["vertices"]))
    vs = j["vertex_space"]
    assert vs["distance_px"][0] < before and _png_array(vs["rendered"]).shape == (S, S, 3)
    # the next drag warm-starts from this pose; image "none" returns just the vertices
    r = client.post(f"/api/sessions/{sid}/drag", json={"targets": {pid: target.tolist()}, "steps": 5, "image": "none"})
    assert r.status_code == 200 and "rendered" not in r.json()
    assert r.json()["distance_px"][0] <= j["distance_px"][0] + 0.5
    # the vertex-space pose can be shown and exported
    assert client.get(f"/api/sessions/{sid}/image.png", params={"which": "vertex"}).status_code == 200
    # a second pin, then removing it; reset goes back to the fit
    q = _inside_point(info, j["vertices"], k=-1)
    r2 = client.post(f"/api/sessions/{sid}/pins", json={"x": q[0], "y": q[1]})
    assert r2.status_code == 200 and len(r2.json()["pins"]) == 2
    r3 = client.delete(f"/api/sessions/{sid}/pins/{r2.json()['id']}")
    assert r3.status_code == 200 and [p["id"] for p in r3.json()["pins"]] == [pid]
    assert client.delete(f"/api/sessions/{sid}/pins/99").status_code == 404
    r4 = client.post(f"/api/sessions/{sid}/reset")
    assert r4.status_code == 200 and r4.json()["pins"] == [] and r4.json()["vertices"] == d["fit_vertices"]


def test_bad_drag_requests_are_4xx_with_a_message(client, info):
    sid = _session(client, 0)["id"]
    r = client.post(f"/api/sessions/{sid}/pins", json={"x": 0.5, "y": 0.5})
    assert r.status_code == 400 and "outside the character" in r.json()["error"]
    r = client.post(f"/api/sessions/{sid}/pins", json={"x": 5 * S, "y": 1})
    assert r.status_code == 422 and "outside" in r.json()["error"]
    r = client.post(f"/api/sessions/{sid}/drag", json={"targets": {"7": [1, 2]}})
    assert r.status_code == 404 and "no pin" in r.json()["error"]
    r = client.post(f"/api/sessions/{sid}/drag", json={"steps": "many"})
    assert r.status_code == 422 and r.json()["error"].startswith("bad request: steps")
    r = client.post("/api/sessions/nope/drag", json={})
    assert r.status_code == 404 and "no session" in r.json()["error"]
    r = client.post("/api/sessions", json={"frame": 10_000})
    assert r.status_code == 404 and "no frame" in r.json()["error"]


def test_export_png_has_alpha(client, info):
    sid = _session(client, 3)["id"]
    r = client.get(f"/api/sessions/{sid}/export.png", params={"size": 64})
    assert r.status_code == 200 and "attachment" in r.headers["content-disposition"]
    a = _png_array(r.content)
    assert a.shape == (64, 64, 4) and a[..., 3].min() == 0 and a[..., 3].max() == 255
    r = client.get(f"/api/sessions/{sid}/export.png", params={"size": 5000})
    assert r.status_code == 422 and "size" in r.json()["error"]


# ---- uploads -----------------------------------------------------------------------------------
def test_upload_an_image_fits_it(client, run, info):
    data = (run["frames"] / "frame_0004.png").read_bytes()
    r = client.post("/api/sessions/upload", content=data,
                    headers={"content-type": "image/png", "x-filename": "../../my pose?.png"})
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["same_footage"] is True and len(d["vertices"]) == info["num_vertices"]
    assert d["name"] == "my pose.png"
    # a name in another script arrives as itself (percent-encoded UTF-8: headers carry Latin-1 only)
    from urllib.parse import quote

    r = client.post("/api/sessions/upload", content=data,
                    headers={"content-type": "image/png", "x-filename": quote("Ünïcode 字.png")})
    assert r.status_code == 200 and r.json()["name"] == "Ünïcode 字.png"
    # nothing is left behind in the temporary folder
    assert not any(p.is_file() for p in (client.tmp / "uploads").iterdir())


def test_upload_of_a_non_image_or_an_oversized_file_is_refused(client):
    r = client.post("/api/sessions/upload", content=b"#!/bin/sh\necho hi\n", headers={"content-type": "image/png"})
    assert r.status_code == 415 and "not a readable image" in r.json()["error"]
    r = client.post("/api/sessions/upload", content=b"")
    assert r.status_code == 400 and "empty" in r.json()["error"]
    big = b"\x89PNG" + bytes(UPLOAD_LIMIT)
    r = client.post("/api/sessions/upload", content=big, headers={"content-type": "image/png"})
    assert r.status_code == 413 and "limit" in r.json()["error"] and str(UPLOAD_LIMIT) in r.json()["error"]

    def chunks():  # no Content-Length: refused while streaming
        for _ in range(4):
            yield bytes(UPLOAD_LIMIT // 2)

    r = client.post("/api/sessions/upload", content=chunks())
    assert r.status_code == 413 and "limit" in r.json()["error"]
    # a readable image of a refused format (TIFF) and a pickle are both refused
    buf = io.BytesIO()
    Image.new("RGB", (16, 16)).save(buf, "TIFF")
    r = client.post("/api/sessions/upload", content=buf.getvalue())
    assert r.status_code == 415 and "TIFF" in r.json()["error"]
    import pickle

    r = client.post("/api/sessions/upload", content=pickle.dumps({"a": 1}))
    assert r.status_code == 415


# ---- path safety -------------------------------------------------------------------------------
@pytest.mark.parametrize("url", [
    "/static/../pyproject.toml",
    "/static/..%2f..%2fpyproject.toml",
    "/static/%2e%2e/%2e%2e/%2e%2e/etc/passwd",
    "/static/%2e%2e%2f%2e%2e%2fapp.py",
    "/api/frames/..%2f..%2fmanifest.json.png",
    "/api/frames/-1.png",
    "/api/sessions/..%2f..%2fmanifest.json",
    "/api/sessions/%2e%2e/image.png",
    "/api/inbetween/..%2fcheckpoint.pt/export",
    "/..%2fmanifest.json",
])
def test_path_traversal_is_rejected(client, url):
    r = client.get(url)
    assert 400 <= r.status_code < 500, (url, r.status_code)
    assert "[build-system]" not in r.text and "root:" not in r.text and "neuralpuppet.frames_manifest" not in r.text
    assert "error" in r.json()


# ---- in-betweens, exports, correspondence ------------------------------------------------------
def test_inbetween_scrub_and_exports(client, info):
    a, b = _session(client, 0)["id"], _session(client, 5)["id"]
    r = client.post("/api/inbetween", json={"keys": [a, b], "steps": 3})
    assert r.status_code == 200, r.text
    seq = r.json()
    assert seq["count"] == 5 and [f["keyframe"] for f in seq["frames"]] == [0, None, None, None, 1]
    names = {f["name"] for f in info["frames"] if f["split"] == "train"}
    for f in seq["frames"]:
        assert _png_array(f["rendered"]).shape == (S, S, 3) and f["generated"] is None
        assert f["nearest"]["name"] in names
    # the ends are the keyframes' fits
    assert np.allclose(seq["frames"][0]["vertices"], client.get(f"/api/sessions/{a}").json()["fit_vertices"], atol=0.02)
    qid = seq["id"]
    r = client.get(f"/api/inbetween/{qid}/export", params={"format": "gif"})
    assert r.status_code == 200 and r.content[:6] in (b"GIF89a", b"GIF87a")
    r = client.get(f"/api/inbetween/{qid}/export", params={"format": "sheet", "loop": "repeat"})
    assert r.status_code == 200
    with zipfile.ZipFile(io.BytesIO(r.content)) as zf:
        assert sorted(zf.namelist()) == ["sprites.json", "sprites.png"]
        assert json.loads(zf.read("sprites.json"))["meta"]["count"] == 5
    r = client.get(f"/api/inbetween/{qid}/export", params={"format": "png", "index": 2, "size": 64})
    assert r.status_code == 200 and _png_array(r.content).shape == (64, 64, 4)
    if ffmpeg_available():
        r = client.get(f"/api/inbetween/{qid}/export", params={"format": "mp4"})
        assert r.status_code == 200 and b"ftyp" in r.content[:32]
    r = client.get(f"/api/inbetween/{qid}/export", params={"format": "exe"})
    assert r.status_code == 422 and "format" in r.json()["error"]
    # posed keyframes: the in-between starts at the dragged pose
    r = client.post("/api/inbetween", json={"keys": [a, b], "steps": 1, "pose": "current"})
    assert r.status_code == 200 and r.json()["count"] == 3
    r = client.post("/api/inbetween", json={"keys": [a], "steps": 1})
    assert r.status_code == 422
    # exports leave nothing in the temporary folder
    assert not [p for p in client.tmp.iterdir() if p.name.startswith("export-")]


def test_correspondence_carries_points_to_the_other_frame(client, info):
    da, db = _session(client, 0), _session(client, 6)
    p = _inside_point(info, da["vertices"])
    r = client.post("/api/correspond", json={"a": da["id"], "b": db["id"], "points": [p.tolist(), [0.5, 0.5]]})
    assert r.status_code == 200, r.text
    j = r.json()
    assert j["inside"] == [True, False] and j["points"][1] is None
    expected = _inside_point(info, db["vertices"])  # the same face's centroid in B's fit
    assert np.linalg.norm(np.asarray(j["points"][0]) - expected) < 0.5


def test_the_run_folder_is_not_written(run, client):
    before = {p: p.stat().st_mtime_ns for p in run["dir"].rglob("*")}
    _session(client, 0)
    assert {p: p.stat().st_mtime_ns for p in run["dir"].rglob("*")} == before


# ---- command line ------------------------------------------------------------------------------
def test_serve_parser_defaults_to_loopback():
    args = build_parser().parse_args(["serve", "some/run"])
    assert args.host == "127.0.0.1" and args.port == 8765 and args.func.__module__ == "neuralpuppet.cli.serve"
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.4") and not is_loopback("example.org")


def test_serve_warns_loudly_off_loopback_and_fails_in_one_line(tmp_path, capsys):
    rc = main(["serve", str(tmp_path / "missing"), "--host", "0.0.0.0"])
    err = capsys.readouterr().err
    assert rc == 2 and "WARNING" in err and "0.0.0.0" in err
    assert err.strip().splitlines()[-1].startswith("error: ")
    assert main(["serve", str(tmp_path), "--port", "70000"]) == 2


def test_export_size_is_capped(client):
    a, b = _session(client, 0)["id"], _session(client, 5)["id"]
    r = client.post("/api/inbetween", json={"keys": [a, b], "steps": 40})
    assert r.status_code == 200, r.text
    r = client.get(f"/api/inbetween/{r.json()['id']}/export", params={"format": "gif", "size": 1024})
    assert r.status_code == 422 and "megapixels" in r.json()["error"] and "smaller size" in r.json()["error"]


def test_a_run_that_does_not_load_leaves_no_temporary_folder(tmp_path, monkeypatch):
    import tempfile

    from neuralpuppet.errors import NeuralPuppetError

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    with pytest.raises(NeuralPuppetError):
        create_app(tmp_path / "not-a-run")
    assert not list(tmp_path.glob("neuralpuppet-serve-*"))


# ---- a real server on 127.0.0.1 ----------------------------------------------------------------
@pytest.fixture(scope="module")
def live(run):
    """A real uvicorn server on a loopback socket, as `neuralpuppet serve` starts it."""
    import socket

    import uvicorn

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.bind(("127.0.0.1", 0))
    sock.listen(16)
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(create_app(run["dir"], tmp_dir=run["root"] / "live-tmp"),
                                           log_level="error"))
    t = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    t.start()
    while not server.started:
        time.sleep(0.05)
    yield port
    server.should_exit = True
    t.join(10)


def _raw(port: int, request: bytes) -> tuple[int, bytes]:
    import socket

    with socket.create_connection(("127.0.0.1", port), timeout=30) as c:
        c.sendall(request)
        data = b""
        while True:
            try:
                chunk = c.recv(65536)
            except ConnectionResetError:
                break
            if not chunk:
                break
            data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    return int(head.split()[1]), body


def test_live_server_answers_only_loopback_host_names(live):
    for host, want in ((f"127.0.0.1:{live}", 200), (f"localhost:{live}", 200), (f"[::1]:{live}", 200),
                       (f"attacker.example:{live}", 400), ("attacker.example", 400)):
        code, body = _raw(live, f"GET /api/info HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n".encode())
        assert code == want, (host, code, body[:200])
        if want == 400:
            assert b"not served here" in body


def test_live_server_refuses_a_chunked_body_over_the_limit(live):
    from neuralpuppet.serve.app import MAX_JSON_BYTES

    payload = b'{"frame": 0, "pad": "' + b"x" * (2 * MAX_JSON_BYTES) + b'"}'
    chunks = b"".join(b"%x\r\n%s\r\n" % (len(payload[i:i + 65536]), payload[i:i + 65536])
                      for i in range(0, len(payload), 65536)) + b"0\r\n\r\n"
    head = (f"POST /api/sessions HTTP/1.1\r\nHost: 127.0.0.1:{live}\r\nContent-Type: application/json\r\n"
            "Transfer-Encoding: chunked\r\nConnection: close\r\n\r\n").encode()
    code, body = _raw(live, head + chunks)
    assert code == 413 and b"over the limit" in body, body[:200]
    # a small chunked body is still served
    small = b'{"frame": 0}'
    code, body = _raw(live, head + b"%x\r\n%s\r\n0\r\n\r\n" % (len(small), small))
    assert code == 200, body[:200]


def test_serve_binds_to_loopback_by_default(run, tmp_path):
    """`neuralpuppet serve RUN` listens on 127.0.0.1 only."""
    import os
    import re
    import signal
    import socket
    import sys

    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1", "TMPDIR": str(tmp_path)}
    log = tmp_path / "serve.log"
    with open(log, "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "neuralpuppet", "serve", str(run["dir"]), "--port", "0"],
                                env=env, stderr=err)
    try:
        m = None
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None and m is None:
            time.sleep(0.5)
            m = re.search(r"open http://([^/]+):(\d+)/", log.read_text())
        assert m and m.group(1) == "127.0.0.1", log.read_text()
        port = int(m.group(2))
        socket.create_connection(("127.0.0.1", port), timeout=10).close()
        try:  # the machine's own addresses, where its name resolves
            addrs = {a[4][0] for a in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET)}
        except OSError:
            addrs = set()
        for ip in addrs:
            if not ip.startswith("127."):
                with pytest.raises(OSError):
                    socket.create_connection((ip, port), timeout=5).close()
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


# ---- optional browser check --------------------------------------------------------------------
def test_page_runs_in_a_headless_browser(run):
    exe = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if exe is None:
        pytest.skip("no chromium installed (the browser-level test is optional)")
    import socket

    import uvicorn

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(create_app(run["dir"]), log_level="error"))
    t = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    t.start()
    try:
        while not server.started:
            time.sleep(0.05)
        out = subprocess.run([exe, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=8000",
                              "--dump-dom", f"http://127.0.0.1:{port}/"], capture_output=True, text=True, timeout=60)
        assert "run (32 px" in out.stdout, out.stderr[-2000:]
        # the first frame is fitted on load, and the page says how well the fit explains it
        assert "The fit explains the image but for" in out.stdout or "The puppet cannot explain this image" in out.stdout
    finally:
        server.should_exit = True
        t.join(10)
