"""Bad input gives one clear error (issue 18): each case here failed on the main of that issue,
with a traceback or a silent wrong result."""

from __future__ import annotations

import json
import shutil
import struct
import warnings
import zlib

import numpy as np
import pytest
import torch
from PIL import Image

from neuralpuppet.cli import main
from neuralpuppet.data.frames import FrameWarning, load_frames
from neuralpuppet.errors import CheckpointError, InputError, PuppetError
from neuralpuppet.puppet.model import load_puppet, save_puppet
from neuralpuppet.utils.io import MAX_IMAGE_PIXELS, load_tensors, read_image


def _png_header_only(path, width: int, height: int) -> None:
    """A valid PNG header announcing width x height, with a tiny IDAT: a decompression bomb's
    first bytes, a few hundred bytes on disk."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)  # 8-bit greyscale
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
                     + chunk(b"IEND", b""))


@pytest.fixture
def bomb(tmp_path):
    p = tmp_path / "bomb.png"
    _png_header_only(p, 14000, 14000)
    return p


# ----------------------------------------------------------------------------- huge images
def test_decompression_bomb_is_a_one_line_error(bomb):
    with pytest.raises(InputError, match=r"14000 x 14000|too large"):
        read_image(bomb)


def test_large_image_is_refused_without_pils_warning(tmp_path):
    p = tmp_path / "big.png"
    _png_header_only(p, 9500, 9500)  # 90 megapixels: PIL warns, does not raise
    assert 9500 * 9500 > MAX_IMAGE_PIXELS
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # PIL's DecompressionBombWarning would fail here
        with pytest.raises(InputError, match="9500 x 9500 pixels"):
            read_image(p)


def test_bomb_inside_a_frames_folder_is_skipped_with_a_warning(tmp_path, bomb):
    d = tmp_path / "frames"
    d.mkdir()
    for i in range(3):
        Image.fromarray(np.full((20, 20, 3), 60 * i + 30, np.uint8)).save(d / f"f{i}.png")
    shutil.copy(bomb, d / "f1b.png")
    with pytest.warns(FrameWarning, match="f1b.png"):
        fs = load_frames(d, canvas_size=32)
    assert len(fs) == 3


@pytest.mark.parametrize("command", ["frames", "fit"])
def test_bomb_on_the_command_line(tmp_path, bomb, command, capsys, request):
    # fit runs against a real trained run, so that the error comes from the image, not the run
    run = request.getfixturevalue("tiny_run")["dir"] if command == "fit" else None
    argv = {"frames": ["frames", str(bomb), "--out", str(tmp_path / "sheet.png")],
            "fit": ["fit", str(run), str(bomb), "--out", str(tmp_path / "fit")]}[command]
    capsys.readouterr()  # what building the fixture printed
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("error:"), err
    assert "14000" in err[0] or "too large" in err[0], err


def test_bomb_as_puppet_reference(tmp_path, bomb, capsys):
    labels = tmp_path / "labels.png"
    Image.fromarray(np.zeros((16, 16), np.uint8)).save(labels)
    rc = main(["puppet", "build", "--image", str(bomb), "--parts", str(labels), "--out", str(tmp_path / "p")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("error:") and ("14000" in err[-1] or "too large" in err[-1]), err


# ----------------------------------------------------------------------------- puppet.json
@pytest.fixture(scope="module")
def puppet_dir(tmp_path_factory):
    from neuralpuppet.puppet.build import BuildSettings, build_puppet_from_masks
    from neuralpuppet.puppet.examples import toy_character

    ref, parts, _ = toy_character(64)
    puppet = build_puppet_from_masks(ref, parts, BuildSettings(target_edge_px=6.0))
    return save_puppet(puppet, tmp_path_factory.mktemp("puppet") / "p")


def _edited(puppet_dir, tmp_path, edit):
    d = tmp_path / "edited"
    shutil.copytree(puppet_dir, d)
    doc = json.loads((d / "puppet.json").read_text())
    doc = edit(doc)
    (d / "puppet.json").write_text(json.dumps(doc))
    return d


def _set(key, value):
    def edit(doc):
        doc[key] = value
        return doc
    return edit


def _vertex(i, value):
    def edit(doc):
        doc["vertices"][i] = value
        return doc
    return edit


BAD_PUPPETS = {
    "top level a list": (lambda doc: [doc], "top level is a list"),
    "joint index out of range": (lambda doc: {**doc, "joints": [[0, 10 ** 6]]}, "joint vertex indices"),
    "joint within one part": (lambda doc: {**doc, "joints": [[0, 1]]}, "same part"),
    "NaN vertex": (_vertex(0, [float("nan"), 1.0]), "finite number"),
    "1e30 vertex": (_vertex(0, [1e30, 1.0]), "outside the reference frame"),
    "odd-length vertex": (_vertex(0, [1.0, 2.0, 3.0]), "vertices.0"),
    "string vertex": (_vertex(0, ["1.0", 2.0]), "vertices.0.0"),
    "zero image size": (_set("image_size", [0, 0]), "image_size"),
    "negative image size": (_set("image_size", [-64, 64]), "image_size"),
    "no faces": (_set("faces", []), "no triangles"),
    "missing field": (lambda doc: {k: v for k, v in doc.items() if k != "uvs"}, "uvs"),
}


@pytest.mark.parametrize("case", sorted(BAD_PUPPETS))
def test_malformed_puppet_file_is_one_line(puppet_dir, tmp_path, case):
    edit, match = BAD_PUPPETS[case]
    d = _edited(puppet_dir, tmp_path, edit)
    with pytest.raises(PuppetError, match=match) as err:
        load_puppet(d)
    assert "\n" not in str(err.value) and "puppet.json" in str(err.value)


def test_part_without_triangles_is_refused(puppet_dir, tmp_path):
    def drop_part(doc):
        vp = doc["vertex_part"]
        doc["faces"] = [f for f in doc["faces"] if vp[f[0]] != 0]
        return doc

    with pytest.raises(PuppetError, match="without triangles"):
        load_puppet(_edited(puppet_dir, tmp_path, drop_part))


@pytest.mark.parametrize("command", [["puppet", "info"], ["puppet", "show"]])
def test_malformed_puppet_on_the_command_line(puppet_dir, tmp_path, command, capsys):
    d = _edited(puppet_dir, tmp_path, lambda doc: {**doc, "joints": [[0, 10 ** 6]]})
    argv = [*command, str(d)] + (["--out", str(tmp_path / "show.png")] if command[-1] == "show" else [])
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "joint vertex indices" in err[0], err
    assert not (tmp_path / "show.png").exists()


def test_the_good_puppet_still_loads(puppet_dir):
    p = load_puppet(puppet_dir)
    assert p.num_faces > 0 and len(p.joints) > 0


# ----------------------------------------------------------------------------- run folders
BAD_CONFIGS = {
    "not JSON": (lambda text: text[: len(text) // 2], "corrupt run config"),
    "a list": (lambda text: "[1, 2]", "top level is a list"),
    "model missing": (lambda text: json.dumps({k: v for k, v in json.loads(text).items() if k != "model"}), "'model'"),
    "steps a string": (lambda text: json.dumps({**json.loads(text), "train": {**json.loads(text)["train"], "steps": "x"}}),
                       "train.steps"),
    "canvas size odd": (lambda text: json.dumps({**json.loads(text), "model": {**json.loads(text)["model"],
                                                                                "canvas_size": 33}}), "power of two"),
    "loss weight NaN": (lambda text: json.dumps({**json.loads(text), "loss": {**json.loads(text)["loss"],
                                                                               "reg": float("nan")}}), "loss.reg"),
}


@pytest.mark.parametrize("case", sorted(BAD_CONFIGS))
def test_invalid_run_config_is_one_line(tiny_run, tmp_path, case, capsys):
    run = tmp_path / "run"
    shutil.copytree(tiny_run["dir"], run)
    edit, match = BAD_CONFIGS[case]
    (run / "config.json").write_text(edit((run / "config.json").read_text()))
    frame = sorted(tiny_run["frames"].glob("*.png"))[0]
    for argv in (["fit", str(run), str(frame), "--out", str(tmp_path / "fit"), "--fit-mode", "none"],
                 ["train", "--out", str(run), "--resume", "--steps", "41", "--quiet"]):
        rc = main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and err and err[-1].startswith("error:") and match in err[-1], (argv[0], err)


class Payload:
    """Any Python object: a checkpoint holding one must not be unpickled."""


def test_unpickling_checkpoint_is_refused_in_one_line(tmp_path):
    torch.save({"format": "neuralpuppet.deform.checkpoint", "obj": Payload()}, tmp_path / "checkpoint.pt")
    with pytest.raises(CheckpointError) as err:
        load_tensors(tmp_path / "checkpoint.pt")
    msg = str(err.value)
    assert "\n" not in msg and "refused" in msg and "weights_only" not in msg


# ----------------------------------------------------------------------------- outputs and options
def test_fit_refuses_an_existing_output_folder(tiny_run, tmp_path, capsys):
    out = tmp_path / "fit"
    frame = sorted(tiny_run["frames"].glob("*.png"))[0]
    argv = ["fit", str(tiny_run["dir"]), str(frame), "--out", str(out), "--fit-mode", "none"]
    assert main(argv) == 0
    (out / "old.txt").write_text("an earlier output")
    capsys.readouterr()
    assert main(argv) == 2
    assert "exists (use --force" in capsys.readouterr().err
    assert main([*argv, "--force", "--json"]) == 0
    assert not (out / "old.txt").exists() and (out / "fit.json").exists()  # replaced, not merged
    doc = json.loads(capsys.readouterr().out)  # --json: what was written, on stdout
    assert doc["command"] == "fit" and doc["frames"] == 1 and "fit.json" in doc["files"]
    assert sorted(doc["files"]) == sorted(str(p.relative_to(out)) for p in out.rglob("*")
                                          if p.is_file() and not p.name.startswith("."))  # not the marker


@pytest.mark.parametrize("flag,value,match", [("--size", "33", "--size must be a power of two"),
                                              ("--steps", "0", "--steps must be at least 1"),
                                              ("--batch-size", "-2", "--batch-size must be at least 1"),
                                              ("--lr", "nan", "--lr must be a positive number"),
                                              ("--search-at", "0.5,1.5", "--search-at")])
def test_train_checks_its_options_before_loading_anything(tmp_path, flag, value, match, capsys):
    # the puppet and frames do not exist: the option's error must come first
    rc = main(["train", "--puppet", str(tmp_path / "nopuppet"), "--frames", str(tmp_path / "noframes"),
               "--out", str(tmp_path / "run"), flag, value, "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and match in err[-1], err


def test_resume_refuses_other_frames(tiny_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(tiny_run["dir"], run)
    other = tmp_path / "other"
    shutil.copytree(tiny_run["frames"], other)
    sorted(other.glob("*.png"))[-1].unlink()
    rc = main(["train", "--out", str(run), "--resume", "--frames", str(other), "--steps", "41", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "the run was trained on" in err[-1], err


def test_short_training_skips_the_limb_search():
    from neuralpuppet.deform.config import TrainConfig

    tc = TrainConfig(steps=5)
    assert tc.planned_search_steps() and tc.search_steps_at() == [] and tc.release_step() is None
    assert TrainConfig(steps=3000).search_steps_at() == [900, 1500, 2100]


def test_vertex_estimate_matches_the_mesher_and_caps_the_build(tmp_path, capsys):
    from neuralpuppet.puppet.build import (
        BuildSettings,
        build_puppet_from_masks,
        estimated_vertices,
    )

    yy, xx = np.mgrid[0:200, 0:200]
    disc = (xx - 100) ** 2 + (yy - 100) ** 2 < 80 ** 2
    box = (abs(xx - 100) < 30) & (yy > 20) & (yy < 120)
    ref = np.zeros((200, 200, 4), np.uint8)
    ref[disc | box] = (200, 80, 40, 255)
    for h in (6.0, 12.0):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            p = build_puppet_from_masks(ref, [("body", disc), ("arm", box)], BuildSettings(target_edge_px=h))
        est = estimated_vertices([disc, box], h)
        assert 0.6 < est / p.num_vertices < 1.6, (h, est, p.num_vertices)
    # a big label map with a tiny edge: refused at once, with an edge length that fits
    big = np.zeros((3000, 3000), np.uint8)
    big[200:2800, 200:2800] = 1
    Image.fromarray(big).save(tmp_path / "labels.png")
    Image.fromarray(np.full((3000, 3000, 3), 128, np.uint8)).save(tmp_path / "ref.png")
    rc = main(["puppet", "build", "--image", str(tmp_path / "ref.png"), "--parts", str(tmp_path / "labels.png"),
               "--order", "body", "--edge-length", "2", "--out", str(tmp_path / "p")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "more than the 20000" in err[-1] and "--edge-length" in err[-1], err


# ----------------------------------------------------------------------------- interrupted work
def test_resume_restarts_a_run_stopped_before_its_first_checkpoint(tiny_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(tiny_run["dir"], run)
    (run / "checkpoint.pt").unlink()  # as if killed during the first steps
    (run / ".checkpoint.abc123.pt").write_bytes(b"half a checkpoint")
    rc = main(["train", "--out", str(run), "--resume", "--steps", "3", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "starting it again" in err and (run / "checkpoint.pt").exists()
    assert not list(run.glob(".checkpoint.*.pt"))
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 3


def test_resume_sweeps_a_half_written_checkpoint(tiny_run, tmp_path):
    from neuralpuppet.utils.io import sweep_temporaries

    (tmp_path / ".checkpoint.x1y2.pt").write_bytes(b"x")
    (tmp_path / "checkpoint.pt").write_bytes(b"kept")
    (tmp_path / ".config.q.json").write_bytes(b"not ours to remove")
    removed = sweep_temporaries(tmp_path, ("checkpoint.pt",))
    assert [p.name for p in removed] == [".checkpoint.x1y2.pt"]
    assert (tmp_path / "checkpoint.pt").exists() and (tmp_path / ".config.q.json").exists()


def test_sigterm_stops_training_with_a_checkpoint(tiny_run, tmp_path):
    """`kill` (SIGTERM) during training: the step in progress finishes, a checkpoint of it is
    written, and --resume continues from there."""
    import os
    import signal
    import subprocess
    import sys
    import time

    run = tmp_path / "run"
    puppet = tiny_run["dir"] / "puppet"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "neuralpuppet", "train", "--puppet", str(puppet), "--frames", str(tiny_run["frames"]),
           "--out", str(run), "--size", "32", "--steps", "100000", "--checkpoint-every", "100000",
           "--search-at", "none", "--pose-augment", "0", "--keep-joints", "--latent-dim", "8"]
    proc = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not (run / "manifest.json").exists():
        time.sleep(0.5)
    time.sleep(3.0)  # some steps
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "SIGTERM" in err and "checkpoint written" in err, err
    step = torch.load(run / "checkpoint.pt", weights_only=True)["step"]
    assert 0 < step < 100000
    rc = main(["train", "--out", str(run), "--resume", "--steps", str(step + 2), "--quiet"])
    assert rc == 0
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == step + 2


# ----------------------------------------------------------------------------- the command line
def _actions(parser, path=()):
    import argparse

    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield from _actions(sub, path + (name,))
        elif not isinstance(a, (argparse._HelpAction, argparse._VersionAction)):
            yield path, a


def test_every_option_has_help_that_states_its_default():
    from neuralpuppet.cli import build_parser

    missing = []
    for path, a in _actions(build_parser()):
        if not a.option_strings:
            if not a.help:
                missing.append(f"{' '.join(path)} {a.dest}: no help")
            continue
        flag = f"{' '.join(path)} {a.option_strings[-1]}"
        if not a.help:
            missing.append(f"{flag}: no help")
        elif a.default not in (None, False, [], ()) and "default" not in a.help and "%(default)" not in a.help:
            missing.append(f"{flag}: help does not say its default ({a.default!r})")
    assert not missing, "\n".join(missing)


@pytest.mark.parametrize("argv", [["synth", "--frames", "4", "--size", "32", "--out", "{tmp}/c"],
                                  ["frames", "{tmp}/c/frames", "--out", "{tmp}/sheet.png", "--size", "32"]])
def test_human_messages_go_to_stderr(tmp_path, argv, capsys):
    if argv[0] == "frames":
        assert main(["synth", "--frames", "4", "--size", "32", "--out", str(tmp_path / "c")]) == 0
        capsys.readouterr()
    rc = main([t.replace("{tmp}", str(tmp_path)) for t in argv])
    out, err = capsys.readouterr()
    assert rc == 0 and out == "" and err.strip()
