"""The whole pipeline driven as a user drives it: `neuralpuppet demo`, then train / fit on its run."""

import json

import pytest

from neuralpuppet.cli import build_parser, main
from neuralpuppet.data.assets import demo_character_dir


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "out"
    rc = main(["demo", "--out", str(out), "--steps", "4", "--refine-steps", "2", "--size", "32", "--quiet"])
    assert rc == 0
    return out


def test_parsers_without_running():
    p = build_parser()
    a = p.parse_args(["train", "--puppet", "p", "--frames", "f", "--out", "r", "--stage", "all", "--steps", "5"])
    assert (a.stage, a.steps, a.size, a.device) == ("all", 5, 128, "cpu")
    a = p.parse_args(["fit", "run", "a.png", "b.png", "--out", "o", "--fit-steps", "3"])
    assert [str(x) for x in a.images] == ["a.png", "b.png"] and (a.fit_mode, a.fit_steps) == ("search", 3)


@pytest.mark.parametrize("command", ["fit", "evaluate", "correspond", "inbetween", "render", "deform"])
def test_old_fit_spellings_still_work_with_a_note(command, capsys):
    """--refine / --refine-steps of one release before: the same settings, and a note naming the new flag."""
    positional = {"fit": ["run", "a.png"], "evaluate": ["run"], "correspond": ["run", "a.png", "b.png", "--points", "1,2"],
                  "inbetween": ["run", "a.png", "b.png"], "render": ["run", "a.png"], "deform": ["run", "a.png", "--drag", "1,2:3,4"]}[command]
    p = build_parser()
    old = p.parse_args([command, *positional, "--out", "o", "--refine", "z", "--refine-steps", "7"])
    err = capsys.readouterr().err
    assert "--refine is now --fit-mode" in err and "--refine-steps is now --fit-steps" in err
    new = p.parse_args([command, *positional, "--out", "o", "--fit-mode", "z", "--fit-steps", "7"])
    assert capsys.readouterr().err == ""
    assert (old.fit_mode, old.fit_steps) == (new.fit_mode, new.fit_steps) == ("z", 7)
    default = p.parse_args([command, *positional, "--out", "o"])
    assert (default.fit_mode, default.fit_steps) == ("search", 30)


def test_demo_runs_the_whole_pipeline(demo_out):
    for rel in ("puppet/puppet.json", "puppet_preview.png", "run/config.json", "run/checkpoint.pt",
                "run/preview_latest.png", "run/losses.png", "run/refine/checkpoint.pt", "run/refine/preview.png",
                "fit/sheet.png", "fit/fit.json", "inbetween/inbetween.gif", "inbetween/contact.png",
                "deform/compare.png", "deform/deform.json", "export/demo.glb", "export/spine/demo.json",
                "export/spine/demo.atlas", "export/spine/demo.png", "export/godot/demo.tscn", "export/godot/demo.png"):
        assert (demo_out / rel).exists(), rel
    fit = json.loads((demo_out / "fit" / "fit.json").read_text())
    manifest = json.loads((demo_out / "run" / "manifest.json").read_text())
    assert len(fit["frames"]) == len(manifest["split"]["test"]) > 0
    puppet = json.loads((demo_out / "puppet" / "puppet.json").read_text())
    assert len(fit["frames"][0]["vertices_image_px"]) == len(puppet["vertices"])
    # a test frame fitted by the generated stage too
    assert list((demo_out / "fit").glob("*_generated.png"))


def test_train_resume_and_bad_inputs(demo_out, capsys):
    run = demo_out / "run"
    frames = demo_character_dir() / "frames"
    rc = main(["train", "--puppet", str(demo_out / "puppet"), "--frames", str(frames), "--out", str(run), "--size", "32", "--quiet"])
    assert rc == 2 and "exists" in capsys.readouterr().err
    rc = main(["train", "--out", str(run), "--resume", "--steps", "6", "--quiet"])
    assert rc == 0
    capsys.readouterr()
    hist_steps = json.loads(__import__("torch").load(run / "checkpoint.pt", weights_only=True)["history"])
    assert [h["step"] for h in hist_steps] == [1, 2, 3, 4, 5, 6]
    rc = main(["fit", str(run), str(demo_out / "missing.png"), "--out", str(demo_out / "fit2")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "missing.png" in err[0] and err[0].startswith("error:")
    rc = main(["fit", str(demo_out / "puppet"), str(frames / "frame_0000.png"), "--out", str(demo_out / "fit3")])
    assert rc == 2 and "not a training run" in capsys.readouterr().err
    # crop options of runs in the wild, given for a plain run
    for cmd in (["fit", str(run), str(frames / "frame_0000.png")],
                ["inbetween", str(run), str(frames / "frame_0000.png"), str(frames / "frame_0001.png")]):
        rc = main(cmd + ["--out", str(demo_out / "wildopt"), "--track", "1,1,8,8"])
        assert rc == 2 and "are for runs trained --in-the-wild" in capsys.readouterr().err
    rc = main(["train", "--puppet", str(demo_out / "nope"), "--frames", str(frames), "--out", str(demo_out / "r2")])
    assert rc == 2 and "nope" in capsys.readouterr().err


def test_stage_all_resume_continues_the_refinement_stage(tiny_run, tmp_path):
    """train --stage all --resume on a run whose refinement stage has a checkpoint continues it
    (the finished deformation stage untouched) instead of refusing the existing refinement run."""
    import shutil

    import torch

    run = tmp_path / "run"
    shutil.copytree(tiny_run["dir"], run)
    assert main(["train", "--out", str(run), "--stage", "refine", "--refine-steps", "2", "--quiet"]) == 0
    def refine_state():
        return torch.load(run / "refine" / "checkpoint.pt", weights_only=True)

    first = refine_state()["history"]
    deform_before = (run / "checkpoint.pt").read_bytes()
    assert main(["train", "--out", str(run), "--stage", "all", "--resume", "--refine-steps", "4", "--quiet"]) == 0
    state = refine_state()
    history = state["history"]
    assert state["step"] == 4 and len(history) == 4
    assert [h["l1"] for h in history[:2]] == [h["l1"] for h in first]
    assert (run / "checkpoint.pt").read_bytes() == deform_before
    assert json.loads((run / "refine" / "progress.json").read_text())["state"] == "done"
    assert json.loads((run / "progress.json").read_text())["state"] == "done"  # the finished stage too


def test_demo_exports_load_in_their_checkers(demo_out):
    """The demo character's engine exports (issue 30): the Khronos validator and the project's
    glTF reader, the Spine and Godot readers, against the in-between poses they were made from."""
    from test_engines_real import _check

    from neuralpuppet.apps.engines.animation import poses_from_json
    from neuralpuppet.apps.engines.scene import scene_from_model
    from neuralpuppet.deform.stage import load_deformation_model

    model = load_deformation_model(demo_out / "run")
    poses, names = poses_from_json(demo_out / "inbetween" / "inbetween.json", model.canvas_size,
                                   model.puppet.num_vertices)
    assert len(poses) == 10  # two keyframes, 8 in-betweens
    scene = scene_from_model(model, poses, fps=12, interpolation="linear", key_names=names, name="demo")
    export = demo_out / "export"
    for fmt, out in (("gltf", export / "demo.glb"), ("spine", export / "spine"), ("godot", export / "godot")):
        assert _check(fmt, scene, out) == [], fmt
