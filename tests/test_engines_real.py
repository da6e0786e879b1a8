"""The shared characters out to every format through the command line (issue 30): gbot's
``run_*`` frames, one key per frame, and an in-between of two of brawler's test frames, each
exported as glTF, Spine and Godot by ``neuralpuppet export`` and read back by each format's
checker (the Khronos validator and the project's glTF reader, the Spine reader and, where a
user installed it, the official Spine runtime, the Godot reader).

The runs are the tiny ``gbot_run`` / ``brawler_run`` of ``conftest.py`` (a few training steps):
what is checked is that the files hold the puppets and the poses exactly, not how good the
poses are. ``--fit-mode none`` keeps the poses the network's, so the expected scene is rebuilt
here from the same network.
"""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
import torch

from neuralpuppet.apps.engines.scene import scene_from_model
from neuralpuppet.cli import main
from neuralpuppet.data.split import read_manifest
from neuralpuppet.deform.stage import load_deformation_model
from neuralpuppet.pipeline import Pipeline


def _network_poses(run_dir, indices=None) -> tuple[np.ndarray, list[str]]:
    pipe = Pipeline(run_dir)
    rf = pipe.run_frames()
    idx = list(range(len(rf.frameset.names))) if indices is None else indices
    with torch.no_grad():
        v = pipe.model.network(rf.images[idx]).double().numpy()
    return v, [rf.frameset.names[i].rsplit(".", 1)[0] for i in idx]


def _check(fmt: str, scene, out):
    """Read ``out`` back with ``fmt``'s checkers; the list of problems found."""
    if fmt == "gltf":
        from test_engines_gltf import check_export, image_bytes, read_glb, validate

        report = validate(out)
        assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]
        doc, buf = read_glb(out)
        check_export(scene, doc, buf, image_bytes(doc, buf))
        return []
    if fmt == "spine":
        from test_engines_spine import SPINE_JS, mismatches, spine_core

        from neuralpuppet.apps.engines.spine import read_spine

        bad = mismatches(scene, read_spine(out))
        core = spine_core()
        if core is not None:  # the official runtime, where the user installed it
            name = next(out.glob("*.json")).stem
            res = subprocess.run(["node", str(SPINE_JS), str(core), str(out), name,
                                  *map(repr, scene.times.tolist())], capture_output=True, text=True, timeout=120)
            assert res.returncode == 0, res.stderr[-2000:]
            frames = json.loads(res.stdout)["frames"]
            flip = np.array([1.0, -1.0])
            for k, f in enumerate(frames):
                for p, part in enumerate(scene.parts):
                    err = np.abs(np.asarray(f["slots"][part.name]).reshape(-1, 2) * flip - scene.part_vertices(p, k)).max()
                    if err > 0.01:
                        bad.append(f"spine-core: {part.name} key {k} off by {err:.3g} px")
        return bad
    from test_engines_godot import mismatches

    from neuralpuppet.apps.engines.godot import read_godot

    return mismatches(scene, read_godot(next(out.glob("*.tscn"))))


@pytest.mark.parametrize("fmt", ["gltf", "spine", "godot"])
def test_gbot_run_frames_in_every_format(gbot_run, fmt, tmp_path):
    run = gbot_run["dir"]
    out = tmp_path / ("gbot.glb" if fmt == "gltf" else "gbot")
    assert main(["export", str(run), "--format", fmt, "--out", str(out), "--name", "gbot", "--fit-mode", "none",
                 "--fps", "12"]) == 0
    poses, names = _network_poses(run)
    assert all(n.startswith("run_") for n in names) and len(names) == 24
    model = load_deformation_model(run)
    scene = scene_from_model(model, poses, fps=12, interpolation="step", key_names=names, name="gbot")
    assert len(scene.parts) == 7 and len(scene.bones) == 8  # gbot's 7 parts, each on a bone of its 6 joints' tree
    assert _check(fmt, scene, out) == []


@pytest.mark.parametrize("fmt", ["gltf", "spine", "godot"])
def test_brawler_inbetween_of_two_test_frames_in_every_format(brawler_run, fmt, tmp_path):
    from neuralpuppet.apps.engines.animation import inbetween_poses
    from neuralpuppet.deform.fit_settings import FitSettings

    run = brawler_run["dir"]
    manifest = read_manifest(run)
    a, b = manifest.test[0], manifest.test[-1]
    pipe = Pipeline(run)
    rf = pipe.run_frames()
    na, nb = (rf.frameset.names[i].rsplit(".", 1)[0] for i in (a, b))
    out = tmp_path / ("brawler.glb" if fmt == "gltf" else "brawler")
    assert main(["export", str(run), "--format", fmt, "--out", str(out), "--name", "brawler", "--inbetween", na, nb,
                 "--steps", "6", "--fit-mode", "none"]) == 0
    poses = inbetween_poses(pipe, rf.images[[a, b]], rf.masks[[a, b]], 6, FitSettings("none", 0))
    scene = scene_from_model(pipe.model, poses, fps=12, interpolation="linear",
                             key_names=[f"inbetween_{t:04d}" for t in range(len(poses))], name="brawler")
    assert scene.num_keys == 8 and len(scene.parts) == 6
    # brawler's hands and feet float free: their bones hang from the skeleton root, not from the body
    free = [b for b in scene.bones if b.part is not None and b.parent == 0]
    assert len(free) == 4
    assert _check(fmt, scene, out) == []
