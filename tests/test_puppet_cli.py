"""`neuralpuppet puppet build|show|info`: parsers (without running) and end to end."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from PIL import Image

import neuralpuppet.cli as cli
from neuralpuppet.cli import puppet as puppet_cli
from neuralpuppet.puppet import load_puppet
from neuralpuppet.puppet.examples import toy_character


@pytest.fixture
def run(monkeypatch):
    """Run the real ``neuralpuppet`` main with only this subcommand registered."""
    monkeypatch.setattr(cli, "COMMANDS", ("puppet",))
    return lambda *argv: cli.main(list(argv))


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("in")
    ref, parts, _ = toy_character(64)
    Image.fromarray(ref).save(d / "ref.png")
    (d / "masks").mkdir()
    for i, (n, m) in enumerate(parts):
        Image.fromarray((m * 255).astype(np.uint8)).save(d / "masks" / f"{i:02d}_{n}.png")
    return d


def _parser():
    p = argparse.ArgumentParser()
    puppet_cli.add_parser(p.add_subparsers(dest="command", required=True))
    return p


def test_puppet_is_registered():
    assert "puppet" in cli.COMMANDS


def test_parsers_without_running():
    a = _parser().parse_args(["puppet", "build", "--parts", "m", "--image", "r.png", "--out", "o", "--order", "a,b",
                              "--edge-length", "5", "--subdivide", "1", "--triangulator", "triangle", "--force"])
    assert (a.parts, a.image, a.out, a.order, a.edge_length, a.subdivide, a.triangulator, a.force) == ("m", "r.png", "o", "a,b", 5.0, 1, "triangle", True)
    assert a.func is puppet_cli.cmd_build
    assert _parser().parse_args(["puppet", "show", "d", "--out", "p.png"]).func is puppet_cli.cmd_show
    a = _parser().parse_args(["puppet", "info", "d", "--json"])
    assert a.func is puppet_cli.cmd_info and a.json
    with pytest.raises(SystemExit):
        _parser().parse_args(["puppet", "build", "--parts", "m", "--out", "o", "--edge-length", "4", "--target-vertices", "9"])


def test_build_show_info(run, inputs, tmp_path, capsys):
    out = tmp_path / "pup"
    assert run("puppet", "build", "--parts", str(inputs / "masks"), "--image", str(inputs / "ref.png"), "--out", str(out)) == 0
    assert "8 parts" in capsys.readouterr().err
    assert load_puppet(out).part_names[3] == "torso"
    assert run("puppet", "info", str(out), "--json") == 0
    info = json.loads(capsys.readouterr().out)
    for key in ("parts", "vertices", "triangles", "joints", "min_angle_deg", "coverage", "outside"):
        assert key in info
    assert info["parts"][0] == "arm_back" and info["min_angle_deg"] >= 20 and info["coverage"] >= 0.98
    assert all(len(j) == 4 and isinstance(j[0], str) for j in info["joints"])
    assert run("puppet", "info", str(out)) == 0
    assert "parts (back to front)" in capsys.readouterr().out
    png = tmp_path / "preview.png"
    assert run("puppet", "show", str(out), "--out", str(png)) == 0
    with Image.open(png) as im:
        assert im.width > im.height  # reference and atlas side by side


def _one_line_error(capsys, *names):
    err = capsys.readouterr().err.strip().splitlines()
    errors = [l for l in err if l.startswith("error: ")]
    assert len(errors) == 1, err
    for n in names:
        assert n in errors[0]
    return errors[0]


def test_existing_output_needs_force(run, inputs, tmp_path, capsys):
    out = tmp_path / "pup"
    out.mkdir()  # an empty folder may be used
    args = ["puppet", "build", "--parts", str(inputs / "masks"), "--image", str(inputs / "ref.png"), "--out", str(out)]
    assert run(*args) == 0
    assert run(*args) == 2  # now it holds a puppet
    _one_line_error(capsys, "pup", "--force")
    assert run(*args, "--force") == 0
    assert (out / "puppet.json").exists()


@pytest.mark.parametrize("case", ["missing_image", "corrupt_image", "bad_size", "empty", "order"])
def test_bad_input_one_line_no_output(run, inputs, tmp_path, capsys, case):
    masks = tmp_path / "masks"
    masks.mkdir()
    ref = inputs / "ref.png"
    a = np.zeros((64, 64), np.uint8)
    a[5:30, 5:30] = 255
    Image.fromarray(a).save(masks / "00_body.png")
    order = None
    if case == "missing_image":
        ref, expect = tmp_path / "nope.png", "nope.png"
    elif case == "corrupt_image":
        ref = tmp_path / "bad.png"
        ref.write_bytes(b"garbage")
        expect = "bad.png"
    elif case == "bad_size":
        Image.fromarray(np.zeros((10, 20), np.uint8)).save(masks / "01_arm.png")
        expect = "01_arm.png"
    elif case == "empty":
        Image.fromarray(np.zeros((64, 64), np.uint8)).save(masks / "01_arm.png")
        expect = "empty"
    else:
        order, expect = "body,tail", "tail"
    out = tmp_path / "pup"
    args = ["puppet", "build", "--parts", str(masks), "--image", str(ref), "--out", str(out)]
    if order:
        args += ["--order", order]
    assert run(*args) == 2
    _one_line_error(capsys, expect)
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".pup")]  # no half-built folder


def test_warning_is_printed(run, tmp_path, capsys):
    masks = tmp_path / "masks"
    masks.mkdir()
    a = np.zeros((32, 32), np.uint8)
    a[2:12, 2:12] = 255
    b = np.zeros((32, 32), np.uint8)
    b[18:30, 18:30] = 255
    Image.fromarray(a).save(masks / "0_a.png")
    Image.fromarray(b).save(masks / "1_b.png")
    Image.fromarray(np.full((32, 32, 3), 200, np.uint8)).save(tmp_path / "ref.png")
    assert run("puppet", "build", "--parts", str(masks), "--image", str(tmp_path / "ref.png"), "--out", str(tmp_path / "p")) == 0
    assert "warning: " in capsys.readouterr().err


def test_label_map_completion_on_the_command_line(run, tmp_path, capsys):
    """A label map with a hand over the body's edge: built by default the body continues under
    the hand (``puppet info --json`` says how much), with ``--no-complete-under`` it keeps its
    bite, and a reach out of range is a one-line error that writes nothing."""
    H = 128
    yy, xx = np.mgrid[:H, :H]
    square = (yy >= 30) & (yy < 90) & (xx >= 30) & (xx < 90)
    disc = (yy - 60) ** 2 + (xx - 88) ** 2 <= 14 ** 2
    ref = np.zeros((H, H, 4), np.uint8)
    ref[square] = (30, 40, 90, 255)
    ref[disc] = (220, 30, 30, 255)
    labels = np.zeros((H, H), np.uint8)
    labels[square] = 1
    labels[disc] = 2
    Image.fromarray(ref).save(tmp_path / "ref.png")
    Image.fromarray(labels).save(tmp_path / "labels.png")
    base = ["puppet", "build", "--image", str(tmp_path / "ref.png"), "--parts", str(tmp_path / "labels.png"),
            "--order", "body,hand"]
    assert run(*base, "--out", str(tmp_path / "on")) == 0
    assert run(*base, "--out", str(tmp_path / "off"), "--no-complete-under") == 0
    capsys.readouterr()
    assert run("puppet", "info", str(tmp_path / "on"), "--json") == 0
    on = json.loads(capsys.readouterr().out)
    assert run("puppet", "info", str(tmp_path / "off"), "--json") == 0
    off = json.loads(capsys.readouterr().out)
    assert on["completed_under_px"]["body"] > 100 and off["completed_under_px"] == {}
    body = [p for p in on["per_part"] if p["name"] == "body"][0]
    body_off = [p for p in off["per_part"] if p["name"] == "body"][0]
    assert body["mask_px"] >= body_off["mask_px"] + 100
    assert run(*base, "--out", str(tmp_path / "bad"), "--complete-max", "0") == 2
    _one_line_error(capsys, "--complete-max")
    assert not (tmp_path / "bad").exists()
