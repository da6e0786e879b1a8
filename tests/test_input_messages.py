"""Bad or oversized input says so in one line, early (issue 34, item 11 and the follow-ups of the
input limits): warnings while reading frames, train --max-frames, images with nothing to fit, a
busy port, a label map too large to build, point tracks the puppet cannot take, and the studio's
frames (decoded on demand, too many of them a 413)."""

from __future__ import annotations

import gc
import io
import json
import shutil
import socket
import struct
import tracemalloc
import warnings
import zlib

import numpy as np
import pytest
from PIL import Image

from neuralpuppet.cli import main
from neuralpuppet.errors import InputError
from test_studio import char, client  # noqa: F401 (fixtures)


def _last_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert err, "nothing on stderr"
    return err[-1]


def _invalid_apng(png: bytes) -> bytes:
    """``png`` with an acTL chunk of 0 frames after IHDR: PIL warns (a UserWarning) and reads the image."""
    data = struct.pack(">II", 0, 0)
    chunk = struct.pack(">I", len(data)) + b"acTL" + data + struct.pack(">I", zlib.crc32(b"acTL" + data))
    end_of_ihdr = 8 + 4 + 4 + 13 + 4
    return png[:end_of_ihdr] + chunk + png[end_of_ihdr:]


@pytest.fixture()
def odd_frames(tiny_run, tmp_path):
    """tiny_run's 16 frames, a text file and a frame PIL warns about."""
    folder = tmp_path / "frames"
    shutil.copytree(tiny_run["frames"], folder)
    (folder / "notes.txt").write_text("not a frame")
    first = sorted(folder.glob("*.png"))[0]
    (folder / "frame_9999.png").write_bytes(_invalid_apng(first.read_bytes()))
    return folder


# ----------------------------------------------------------------------------- 1. train warnings, --max-frames
def test_train_warns_in_one_line_and_keeps_max_frames(tiny_run, odd_frames, tmp_path, capsys, monkeypatch):
    from neuralpuppet.data import readers
    from neuralpuppet.data.split import read_manifest

    monkeypatch.setattr(readers, "MAX_FRAMES", 8)  # 17 readable frames: too many
    base = ["train", "--puppet", str(tiny_run["dir"] / "puppet"), "--frames", str(odd_frames), "--size", "32",
            "--steps", "1", "--batch-size", "2", "--latent-dim", "8", "--search-at", "none", "--pose-augment", "0",
            "--keep-joints", "--preview-every", "1", "--checkpoint-every", "1", "--quiet"]
    assert main([*base, "--out", str(tmp_path / "r0")]) == 2
    line = _last_line(capsys)
    assert line.startswith("error: ") and "more than the 8 frames" in line and "--max-frames" in line, line
    assert main([*base, "--out", str(tmp_path / "r1"), "--max-frames", "0"]) == 2
    assert "--max-frames must be at least 1" in _last_line(capsys)

    assert main([*base, "--out", str(tmp_path / "r1"), "--max-frames", "6"]) == 0
    err = capsys.readouterr().err
    assert f"warning: {odd_frames / 'notes.txt'}: skipped, not a readable image" in err, err
    assert "warning: Invalid APNG" in err, err
    assert "FrameWarning" not in err and "UserWarning" not in err and "warnings.warn" not in err, err
    man = read_manifest(tmp_path / "r1")
    assert len(man.names) == 6 and man.load.get("max_frames") == 6  # resumes and reloads read the same frames
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the same two files, read again
        assert len(man.load_frames()) == 6
    # --resume reads the run's own 6 frames again (all 17 would be refused)
    assert main(["train", "--out", str(tmp_path / "r1"), "--resume", "--steps", "2", "--quiet"]) == 0
    assert "frames: 6 from" in capsys.readouterr().err


def test_frames_prints_pil_warnings_in_one_line(odd_frames, tmp_path, capsys):
    assert main(["frames", str(odd_frames), "--out", str(tmp_path / "sheet.png"), "--size", "32"]) == 0
    err = capsys.readouterr().err
    assert "warning: Invalid APNG" in err and "UserWarning" not in err, err
    assert f"warning: {odd_frames / 'notes.txt'}: skipped" in err, err


# ----------------------------------------------------------------------------- 2. nothing to fit
def test_fit_refuses_an_image_with_nothing_to_fit(tiny_run, tiny_model, tmp_path, capsys):
    from neuralpuppet.apps.images import load_run_image

    clear = tmp_path / "clear.png"
    Image.fromarray(np.zeros((32, 32, 4), np.uint8)).save(clear)
    dot = tmp_path / "dot.png"
    Image.fromarray(np.zeros((1, 1, 3), np.uint8)).save(dot)
    for img, words in ((clear, "no foreground"), (dot, "1 x 1 pixels")):
        rc = main(["fit", str(tiny_run["dir"]), str(img), "--out", str(tmp_path / f"fit_{img.stem}")])
        line = _last_line(capsys)
        assert rc == 2 and line.startswith(f"error: {img}: nothing to fit") and words in line, line
        with pytest.raises(InputError, match="nothing to fit"):  # render, export, inbetween, deform, correspond
            load_run_image(tiny_model, img)
    ok = load_run_image(tiny_model, sorted(tiny_run["frames"].glob("*.png"))[3])
    assert ok.same_footage and float(ok.mask.sum()) > 0


# ----------------------------------------------------------------------------- 3. busy port
@pytest.mark.parametrize("what", ["run", "studio"])
def test_serve_on_a_busy_port_fails_in_one_line_and_leaves_no_folder(what, tiny_run, tmp_path, capsys, monkeypatch):
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    busy = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        where = [str(tiny_run["dir"])] if what == "run" else ["--workspace", str(tmp_path / "ws")]
        rc = main(["serve", *where, "--port", str(port)])
    finally:
        busy.close()
    assert not list(tmp_path.glob("neuralpuppet-*")), list(tmp_path.iterdir())
    assert not (tmp_path / "ws").exists()
    line = _last_line(capsys)
    assert rc == 2 and line.startswith(f"error: cannot listen on 127.0.0.1:{port}") and "--port" in line, line


# ----------------------------------------------------------------------------- 4. a label map too large
def test_puppet_build_refuses_a_huge_label_map_before_reading_it(tmp_path, capsys):
    import neuralpuppet.puppet.build  # noqa: F401 (imported before the memory is traced)
    from neuralpuppet.cli import build_parser

    build_parser()
    side = 4100  # just over 4096 x 4096; the files compress to a few KB
    Image.fromarray(np.zeros((side, side), np.uint8)).save(tmp_path / "labels.png")
    Image.fromarray(np.zeros((side, side), np.uint8)).save(tmp_path / "ref.png")
    tracemalloc.start()
    try:
        rc = main(["puppet", "build", "--image", str(tmp_path / "ref.png"), "--parts", str(tmp_path / "labels.png"),
                   "--order", "body", "--out", str(tmp_path / "p")])
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    line = _last_line(capsys)
    assert rc == 2 and f"{side} x {side} pixels" in line and "more than the 4096 x 4096" in line
    assert "scale" in line and peak < 8 * 2 ** 20, (line, peak)  # refused from the header: nothing decoded
    assert not (tmp_path / "p").exists()


# ----------------------------------------------------------------------------- 5. evaluate's point tracks
def test_evaluate_refuses_tracks_of_parts_the_puppet_lacks_or_far_outside(tiny_run, tmp_path):
    from neuralpuppet.data.split import read_manifest
    from neuralpuppet.data.truth import TRACKS_FORMAT, load_truth
    from neuralpuppet.eval.evaluate import truth_track_sets
    from neuralpuppet.puppet.model import load_puppet

    man = read_manifest(tiny_run["dir"])
    puppet = load_puppet(tiny_run["dir"] / "puppet")
    names = list(man.names[:4])
    part = puppet.part_names[0]

    def sets(points, frame_points):
        path = tmp_path / "tracks.json"
        path.write_text(json.dumps({"format": TRACKS_FORMAT, "version": 1, "points": points,
                                    "frames": {names[1]: frame_points}}))
        return truth_track_sets(load_truth(path), man, puppet, names, [])

    out, _ = sets([{"name": "tip", "part": part}], {"tip": [10, 12]})  # a part it has: fine
    assert out and out[0][1].parts.tolist() == [0]
    with pytest.raises(InputError, match=r"point 'tip' belongs to part 'no_such_part', which the puppet does not have"):
        sets([{"name": "tip", "part": "no_such_part"}], {"tip": [10, 12]})
    with pytest.raises(InputError, match=rf"{names[1]}: point 'nose' at \(500, 10\) lies far outside the 32 x 32"):
        sets(["nose"], {"nose": [500, 10]})


# ----------------------------------------------------------------------------- 6. the studio's frames
def _big_frames(folder, n=8, side=512):
    folder.mkdir()
    for i in range(n):
        a = np.zeros((side, side, 4), np.uint8)
        a[100 + 10 * i:400, 150:350] = (200, 40 + 20 * i, 60, 255)
        Image.fromarray(a).save(folder / f"f_{i:02d}.png")
    return folder


def test_studio_decodes_original_frames_on_demand(client, tmp_path):  # noqa: F811 (fixture)
    frames = _big_frames(tmp_path / "big")  # 8 x 1 MB decoded
    assert client.post("/api/projects", json={"name": "m", "canvas_size": 32}).status_code == 200
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        r = client.post("/api/projects/m/frames/path", json={"path": str(frames)})
        gc.collect()
        held = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert r.status_code == 200, r.text
    assert [f["size"] for f in r.json()["frames"]] == [[512, 512]] * 8
    assert held < 3 * 2 ** 20, held  # the canvas frames, not the 8 MB of originals
    png = client.get("/api/projects/m/frames/5.png")
    assert png.status_code == 200
    np.testing.assert_array_equal(np.array(Image.open(io.BytesIO(png.content))),
                                  np.array(Image.open(frames / "f_05.png")))
    doc = client.post("/api/projects/m/reference", json={"frame": 6}).json()
    assert doc["reference"] == "f_06.png"
    np.testing.assert_array_equal(np.array(Image.open(client.ws / "m" / "template" / "reference.png")),
                                  np.array(Image.open(frames / "f_06.png")))
    body = {"points": ["nose"], "frames": {"f_02.png": {"nose": [500, 20]}}}
    assert client.put("/api/projects/m/keypoints", json=body).status_code == 200  # sizes from the frames


def test_studio_answers_too_many_frames_with_413(client, char, monkeypatch):  # noqa: F811 (fixtures)
    from neuralpuppet.data import readers

    monkeypatch.setattr(readers, "MAX_FRAMES", 3)  # the character has 10
    client.post("/api/projects", json={"name": "t", "canvas_size": 32})
    r = client.post("/api/projects/t/frames/path", json={"path": str(char["frames"])})
    msg = r.json()["error"]
    assert r.status_code == 413 and "\n" not in msg and "10 frames" in msg and "3 frames" in msg, (r.status_code, msg)
    assert client.get("/api/projects/t").status_code == 200
    gif = [Image.fromarray(np.full((16, 16, 3), 40 * i, np.uint8)) for i in range(5)]  # 5 frames, all different
    buf = io.BytesIO()
    gif[0].save(buf, "GIF", save_all=True, append_images=gif[1:])
    r = client.post("/api/projects/t/frames/upload?kind=video", content=buf.getvalue(),
                    headers={"x-filename": "walk.gif"})
    msg = r.json()["error"]
    assert r.status_code == 413 and "walk.gif" in msg and ".frames-new-" not in msg, (r.status_code, msg)
