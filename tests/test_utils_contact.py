"""neuralpuppet.utils.images and the ``frames`` / ``synth`` commands (parsers and runs)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
from PIL import Image

from neuralpuppet.cli import frames as frames_cli
from neuralpuppet.cli import synth as synth_cli
from neuralpuppet.utils.images import contact_sheet
from neuralpuppet.data.split import read_manifest
from neuralpuppet.errors import InputError
from neuralpuppet.utils.io import read_image


def test_contact_sheet_layout():
    imgs = [np.full((10, 12, 3), i * 40, np.uint8) for i in range(5)]
    sheet = contact_sheet(imgs, columns=3, pad=2)
    assert sheet.shape == (2 * 10 + 3 * 2, 3 * 12 + 4 * 2, 3)
    assert (sheet[2 + 10 + 2:2 + 10 + 2 + 10, 2 + 12 + 2] == 160).all()  # 5th image: row 1, column 1


def test_contact_sheet_rgba_labels_and_mixed_sizes():
    rgba = np.zeros((8, 8, 4), np.uint8)  # transparent -> background
    sheet = contact_sheet([rgba, np.zeros((16, 6, 3), np.uint8), np.zeros((5, 5), np.uint8)],
                          labels=["a", "b", "c"])
    assert sheet.dtype == np.uint8 and sheet.ndim == 3
    assert tuple(sheet[3, 3]) == (255, 255, 255)
    assert (sheet[16 + 2:, :8 + 2] < 100).any()  # some label text is drawn


def test_contact_sheet_bad():
    with pytest.raises(InputError):
        contact_sheet([])
    with pytest.raises(InputError):
        contact_sheet([np.zeros((4, 4, 3), np.uint8)], labels=["a", "b"])
    with pytest.raises(InputError):
        contact_sheet([np.zeros((4, 4, 3), np.float32)])


def parser_for(module):
    p = argparse.ArgumentParser()
    module.add_parser(p.add_subparsers(dest="command"))
    return p


def test_parsers():
    a = parser_for(synth_cli).parse_args(["synth", "--out", "x", "--effects", "shading,outline", "--background", "clutter"])
    assert a.func is synth_cli.run and a.frames == 64 and a.size == 128
    b = parser_for(frames_cli).parse_args(["frames", "f", "--out", "s.png", "--grid", "2x3", "--background", "0,0,0"])
    assert b.func is frames_cli.run and b.background == (0, 0, 0) and b.grid == "2x3"
    with pytest.raises(SystemExit):
        parser_for(frames_cli).parse_args(["frames", "f", "--out", "s.png", "--grid", "2x3", "--cell", "8"])
    with pytest.raises(InputError):
        frames_cli.parse_color("purple")


def test_synth_then_frames(tmp_path, capsys):
    out = tmp_path / "char"
    args = parser_for(synth_cli).parse_args(["synth", "--out", str(out), "--frames", "6", "--size", "32",
                                             "--effects", "all", "--background", "photo"])
    assert args.func(args) == 0
    assert "6 at 32x32" in capsys.readouterr().err
    (out / "frames" / "notes.txt").write_text("not a frame")
    sheet = tmp_path / "sheet.png"
    args = parser_for(frames_cli).parse_args(["frames", str(out / "frames"), "--out", str(sheet), "--size", "32",
                                              "--run", str(tmp_path / "run")])
    assert args.func(args) == 0
    o = capsys.readouterr()
    assert "frames: 6" in o.err and "4 train, 2 test" in o.err and "estimated" in o.err and o.out == ""
    assert "warning:" in o.err and "notes.txt" in o.err
    assert read_image(sheet, "RGB").ndim == 3
    assert len(read_manifest(tmp_path / "run").names) == 6


def test_frames_bad_input_is_one_error(tmp_path):
    Image.fromarray(np.zeros((10, 10, 3), np.uint8)).save(tmp_path / "sheet.png")
    args = parser_for(frames_cli).parse_args(["frames", str(tmp_path / "sheet.png"), "--out", "x.png",
                                              "--grid", "3x3"])
    with pytest.raises(InputError, match="does not divide"):
        args.func(args)
