"""``--out``, ``--force`` and ``--resume`` never lose data (issue 34).

The rule, for every command that writes a folder: a new or empty folder is used; one that
holds something is replaced only with ``--force`` and only when it holds an earlier output of
the same command (its ``.neuralpuppet`` marker, or for an older output its own files); never a
folder that is, or holds, one of the command's inputs. ``train --resume`` continues only a run.
Every refusal is one ``error:`` line (exit 2) and leaves the folder as it was.

``tiny_run`` is shared by the whole session: the tests write only into copies of it.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from neuralpuppet.cli import main
from neuralpuppet.errors import InputError
from neuralpuppet.utils.io import (
    OUTPUT_KINDS,
    OUTPUT_MARKER,
    check_output_folder,
    output_kind,
    write_output_marker,
)


def _error(capsys) -> str:
    """The one `error:` line of a refused command."""
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if line.startswith("error: ")]
    assert len(errors) == 1 and errors[0] == err[-1], err
    return errors[0]


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture
def run_copy(tiny_run, tmp_path) -> dict:
    """A copy of the tiny run and of its frames, the copy's config pointing at the copied frames."""
    frames = tmp_path / "frames"
    shutil.copytree(tiny_run["frames"], frames)
    run = tmp_path / "run"
    shutil.copytree(tiny_run["dir"], run)
    cfg = json.loads((run / "config.json").read_text())
    cfg["frames_source"] = str(frames)
    (run / "config.json").write_text(json.dumps(cfg))
    images = sorted(frames.glob("*.png"))
    return {"run": run, "frames": frames, "images": images}


@pytest.fixture
def character(tmp_path) -> Path:
    """A small synth character folder (reference.png, parts/, frames/, ground_truth.json)."""
    out = tmp_path / "char"
    assert main(["synth", "--out", str(out), "--frames", "4", "--size", "32"]) == 0
    return out


# ----------------------------------------------------------------------------- the helper
def test_a_new_an_empty_and_a_marked_folder(tmp_path):
    assert check_output_folder(tmp_path / "new", "fit", force=False) is False
    (tmp_path / "empty").mkdir()
    assert check_output_folder(tmp_path / "empty", "fit", force=False) is False
    out = tmp_path / "fit"
    out.mkdir()
    write_output_marker(out, "fit")
    assert check_output_folder(out, "fit", force=False) is False  # the marker alone: still empty
    (out / "fit.json").write_text("{}")
    assert json.loads((out / OUTPUT_MARKER).read_text()) == {"kind": "fit", "command": "neuralpuppet fit",
                                                              "version": 1}
    assert output_kind(out) == "fit"
    with pytest.raises(InputError, match="use --force"):
        check_output_folder(out, "fit", force=False)
    assert check_output_folder(out, "fit", force=True) is True
    with pytest.raises(InputError, match="not written by `neuralpuppet render` \\(it holds a fit output\\)"):
        check_output_folder(out, "render", force=True)
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="is a file"):
        check_output_folder(tmp_path / "file", "fit", force=True)


LEGACY = {  # folders written before the marker existed, by their own files
    "run": ("config.json", "manifest.json", "checkpoint.pt"),
    "puppet": ("puppet.json", "atlas.png", "reference.png"),
    "fit": ("fit.json", "sheet.png", "0000_a_render.png"),
    "render": ("0000_frame_0001_1024.png", "0001_frame_0002_1024.png"),
    "inbetween": ("inbetween.json", "contact.png"),
    "deform": ("deform.json", "compare.png", "result.png"),
    "correspond": ("correspond.json", "correspond.png"),
    "report": ("results.json", "report.md", "report.html"),
    "export": (".neuralpuppet-export", "demo.json"),
}


@pytest.mark.parametrize("kind", sorted(LEGACY))
def test_outputs_written_before_the_marker_are_recognised(tmp_path, kind):
    for name in LEGACY[kind]:
        (tmp_path / name).write_text("{}")
    assert output_kind(tmp_path) == kind
    assert check_output_folder(tmp_path, kind, force=True) is True


def test_a_users_folder_is_nobodys_output(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    (tmp_path / "fit.json").write_text("{}")  # one file of a fit output is not a fit output
    assert output_kind(tmp_path) is None
    for kind in OUTPUT_KINDS:
        with pytest.raises(InputError, match="notes.txt"):
            check_output_folder(tmp_path, kind, force=True)


def test_a_folder_holding_an_input_is_refused_even_when_it_is_an_earlier_output(tmp_path):
    out = tmp_path / "fit"
    out.mkdir()
    write_output_marker(out, "fit")
    (out / "0000_a_render.png").write_bytes(b"png")
    for given in (out / "0000_a_render.png", out, out / "sub" / "x.png"):
        with pytest.raises(InputError, match="an input"):
            check_output_folder(out, "fit", force=True, inputs=[given])
    check_output_folder(out, "fit", force=True, inputs=[tmp_path / "elsewhere.png"])  # no error


# ----------------------------------------------------------------------------- issue 34, item 1
TRAIN_FAST = ["--size", "32", "--steps", "1", "--latent-dim", "8", "--search-at", "none", "--pose-augment", "0",
              "--keep-joints", "--quiet"]


def test_resume_of_a_folder_that_is_not_a_run_is_an_error(run_copy, tmp_path, capsys):
    d = tmp_path / "d"
    d.mkdir()
    (d / "a.txt").write_text("x")
    rc = main(["train", "--puppet", str(run_copy["run"] / "puppet"), "--frames", str(run_copy["frames"]),
               "--out", str(d), "--resume", *TRAIN_FAST])
    assert rc == 2 and "not a training run" in _error(capsys) and (d / "a.txt").read_text() == "x"


def test_resume_into_the_frames_folder_keeps_the_frames(run_copy, capsys):
    frames = run_copy["frames"]
    before = _snapshot(frames)
    rc = main(["train", "--puppet", str(run_copy["run"] / "puppet"), "--frames", str(frames),
               "--out", str(frames), "--resume", *TRAIN_FAST])
    assert rc == 2 and "not a training run" in _error(capsys)
    assert _snapshot(frames) == before


def test_train_into_a_users_folder_says_it_is_not_a_run(run_copy, tmp_path, capsys):
    d = tmp_path / "d"
    d.mkdir()
    (d / "a.txt").write_text("x")
    rc = main(["train", "--puppet", str(run_copy["run"] / "puppet"), "--frames", str(run_copy["frames"]),
               "--out", str(d), *TRAIN_FAST])
    err = _error(capsys)
    assert rc == 2 and "not a training run" in err and "a.txt" in err and "--resume" not in err


def test_library_resume_never_empties_a_folder_that_is_not_a_run(run_copy, tmp_path):
    from neuralpuppet.data.frames import load_frames
    from neuralpuppet.deform.config import TrainConfig
    from neuralpuppet.deform.train import train_deformation
    from neuralpuppet.puppet.model import load_puppet

    d = tmp_path / "d"
    d.mkdir()
    (d / "a.txt").write_text("x")
    frames = load_frames(run_copy["frames"], canvas_size=32)
    with pytest.raises(InputError, match="not a training run"):
        train_deformation(load_puppet(run_copy["run"] / "puppet"), frames, d, train_config=TrainConfig(steps=1),
                          resume=True, progress=False)
    assert (d / "a.txt").read_text() == "x"


def test_resume_restart_keeps_inputs_inside_the_run(run_copy, capsys):
    run = run_copy["run"]
    (run / "checkpoint.pt").unlink()  # stopped before its first checkpoint: --resume empties it and starts again
    shutil.copytree(run_copy["frames"], run / "myframes")
    rc = main(["train", "--puppet", str(run / "puppet"), "--frames", str(run / "myframes"), "--out", str(run),
               "--resume", *TRAIN_FAST])
    assert rc == 2 and "an input" in _error(capsys)
    assert (run / "myframes").is_dir() and (run / "puppet" / "puppet.json").is_file()


def test_a_new_run_is_marked_and_resumes(run_copy, tmp_path, capsys):
    run = tmp_path / "new_run"
    argv = ["train", "--puppet", str(run_copy["run"] / "puppet"), "--frames", str(run_copy["frames"]),
            "--out", str(run), *TRAIN_FAST]
    assert main(argv) == 0
    assert output_kind(run) == "run" and json.loads((run / OUTPUT_MARKER).read_text())["kind"] == "run"
    assert main(["train", "--out", str(run), "--resume", "--steps", "2", "--quiet"]) == 0


# ----------------------------------------------------------------------------- issue 34, item 2, and every command
RUN_COMMANDS = {  # argv after the command name, given the run copy; --out and --force are added
    "fit": lambda r: [str(r["run"]), str(r["images"][0]), "--fit-mode", "none"],
    "render": lambda r: [str(r["run"]), str(r["images"][0]), "--size", "32", "--fit-mode", "none"],
    "inbetween": lambda r: [str(r["run"]), str(r["images"][0]), str(r["images"][1]), "--steps", "1",
                            "--format", "png", "--no-nearest", "--fit-mode", "none"],
    "deform": lambda r: [str(r["run"]), str(r["images"][0]), "--drag", "16,16:17,16", "--steps", "1",
                         "--fit-mode", "none"],
    "correspond": lambda r: [str(r["run"]), str(r["images"][0]), str(r["images"][1]), "--points", "16,16",
                             "--fit-mode", "none"],
    "evaluate": lambda r: [str(r["run"]), "--no-dae", "--flow", "dis", "--pair-limit", "2", "--fit-mode", "none",
                           "--quiet"],
    "export": lambda r: [str(r["run"]), "--format", "spine", "--rest"],
}


def test_fit_into_its_own_run_with_force_keeps_the_run(run_copy, capsys):
    run = run_copy["run"]
    before = _snapshot(run)
    rc = main(["fit", str(run), str(run_copy["images"][0]), "--out", str(run), "--force", "--fit-mode", "none"])
    assert rc == 2 and "an input" in _error(capsys)
    assert _snapshot(run) == before


@pytest.mark.parametrize("command", sorted(RUN_COMMANDS))
@pytest.mark.parametrize("target", ["the run", "the frames folder", "a users folder", "another output"])
def test_force_never_replaces_inputs_or_other_folders(run_copy, tmp_path, capsys, command, target):
    if target == "the run":
        out, says = run_copy["run"], "an input"
    elif target == "the frames folder":  # the images' own folder, and the frames the run records
        out, says = run_copy["frames"], "an input"
    elif target == "a users folder":
        out, says = tmp_path / "mine", "notes.txt"
        out.mkdir()
        (out / "notes.txt").write_text("keep me")
    else:
        out, says = tmp_path / "pup", "a puppet"
        shutil.copytree(run_copy["run"] / "puppet", out)
    before = _snapshot(out)
    rc = main([command, *RUN_COMMANDS[command](run_copy), "--out", str(out), "--force"])
    assert rc == 2 and says in _error(capsys)
    assert _snapshot(out) == before


def test_force_replaces_an_earlier_output_new_or_old(run_copy, tmp_path, capsys):
    out = tmp_path / "fit"
    argv = ["fit", *RUN_COMMANDS["fit"](run_copy), "--out", str(out)]
    assert main(argv) == 0 and output_kind(out) == "fit"
    (out / "old.txt").write_text("an earlier output")
    assert main(argv) == 2 and "use --force" in _error(capsys)
    assert main([*argv, "--force"]) == 0 and not (out / "old.txt").exists()
    (out / OUTPUT_MARKER).unlink()  # as written before the marker existed
    assert main([*argv, "--force"]) == 0 and (out / OUTPUT_MARKER).is_file()
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["fit", *RUN_COMMANDS["fit"](run_copy), "--out", str(empty)]) == 0


# ----------------------------------------------------------------------------- issue 34, item 3: puppet build, synth
def test_puppet_build_into_its_character_folder_with_force_keeps_it(character, capsys):
    before = _snapshot(character)
    rc = main(["puppet", "build", "--image", str(character / "reference.png"), "--parts", str(character / "parts"),
               "--out", str(character), "--force"])
    assert rc == 2 and "an input" in _error(capsys)
    assert _snapshot(character) == before


@pytest.mark.parametrize("target", ["a users folder", "a run"])
def test_puppet_build_and_synth_force_replace_only_their_own(character, run_copy, tmp_path, capsys, target):
    if target == "a run":
        out, says = run_copy["run"], "a training run"
    else:
        out, says = tmp_path / "mine", "notes.txt"
        out.mkdir()
        (out / "notes.txt").write_text("keep me")
    before = _snapshot(out)
    build = ["puppet", "build", "--image", str(character / "reference.png"), "--parts", str(character / "parts")]
    for argv in (build, ["synth", "--frames", "2", "--size", "32"]):
        assert main([*argv, "--out", str(out), "--force"]) == 2
        assert says in _error(capsys)
        assert _snapshot(out) == before


def test_puppet_build_and_synth_use_an_empty_folder_and_replace_their_own(character, tmp_path, capsys):
    build = ["puppet", "build", "--image", str(character / "reference.png"), "--parts", str(character / "parts")]
    for kind, argv in (("puppet", build), ("character", ["synth", "--frames", "2", "--size", "32"])):
        out = tmp_path / kind
        out.mkdir()
        assert main([*argv, "--out", str(out)]) == 0 and output_kind(out) == kind
        assert main([*argv, "--out", str(out)]) == 2 and "use --force" in _error(capsys)
        assert main([*argv, "--out", str(out), "--force"]) == 0


# ----------------------------------------------------------------------------- keypoints convert
def test_keypoints_convert_force(character, tmp_path, capsys):
    folder = tmp_path / "somewhere"
    folder.mkdir()
    assert main(["keypoints", "convert", str(character), "--out", str(folder), "--force"]) == 2
    assert "is a folder" in _error(capsys)
    truth = character / "ground_truth.json"
    before = truth.read_bytes()
    assert main(["keypoints", "convert", str(character), "--out", str(truth), "--force"]) == 2
    assert "an input" in _error(capsys) and truth.read_bytes() == before
    mine = tmp_path / "mine.json"
    mine.write_text('{"my": "notes"}')
    assert main(["keypoints", "convert", str(character), "--out", str(mine), "--force"]) == 2
    assert "not written by" in _error(capsys) and mine.read_text() == '{"my": "notes"}'
    out = tmp_path / "tracks.json"
    assert main(["keypoints", "convert", str(character), "--out", str(out), "--points", "20"]) == 0
    assert main(["keypoints", "convert", str(character), "--out", str(out), "--points", "20"]) == 2
    assert "use --force" in _error(capsys)
    assert main(["keypoints", "convert", str(character), "--out", str(out), "--points", "20", "--force"]) == 0


# ----------------------------------------------------------------------------- file outputs beside the inputs
def test_file_outputs_never_overwrite_their_inputs(character, tmp_path, capsys):
    frames = character / "frames"
    before = _snapshot(character)
    first = sorted(frames.glob("*.png"))[0]
    assert main(["frames", str(frames), "--out", str(first), "--size", "32"]) == 2
    assert "inside the frames folder" in _error(capsys)
    assert main(["frames", str(frames), "--out", str(frames / "sheet.png"), "--size", "32"]) == 2
    assert "inside the frames folder" in _error(capsys)
    assert main(["keypoints", "show", str(character), "--out", str(first), "--count", "1"]) == 2
    assert "an input" in _error(capsys)
    pup = tmp_path / "pup"
    assert main(["puppet", "build", "--image", str(character / "reference.png"), "--parts", str(character / "parts"),
                 "--out", str(pup)]) == 0
    atlas = (pup / "atlas.png").read_bytes()
    assert main(["puppet", "show", str(pup), "--out", str(pup / "atlas.png")]) == 2
    assert "an input" in _error(capsys) and (pup / "atlas.png").read_bytes() == atlas
    assert _snapshot(character) == before


def test_frames_run_never_rewrites_a_trained_runs_manifest(run_copy, tmp_path, capsys):
    manifest = (run_copy["run"] / "manifest.json").read_bytes()
    assert main(["frames", str(run_copy["frames"]), "--out", str(tmp_path / "sheet.png"), "--size", "32",
                 "--run", str(run_copy["run"])]) == 2
    assert "training run" in _error(capsys) and (run_copy["run"] / "manifest.json").read_bytes() == manifest


def test_demo_replaces_only_an_earlier_demo(tmp_path, monkeypatch, capsys):
    import neuralpuppet.cli

    calls = []
    monkeypatch.setattr(neuralpuppet.cli, "main", lambda argv: calls.append(argv) or 2)  # no pipeline run
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    assert main(["demo", "--out", str(mine)]) == 2
    assert "notes.txt" in _error(capsys) and (mine / "notes.txt").read_text() == "keep me" and not calls
    earlier = tmp_path / "demo-output"
    for name in ("puppet", "run"):
        (earlier / name).mkdir(parents=True)
    (earlier / "puppet_preview.png").write_bytes(b"png")  # a demo's output from before the marker
    assert main(["demo", "--out", str(earlier)]) == 2 and len(calls) == 1  # replaced, then the stub's failure
    assert output_kind(earlier) == "demo" and not (earlier / "puppet_preview.png").exists()
