"""`neuralpuppet export` and the scene every engine writer starts from (issue 30).

The scene: part meshes split from the packed puppet (hull first, triangles kept), bones from the
kinematic tree of the kept joints, keys mapped to the original frames' pixels. The command:
each animation source, one-line errors for bad input, and ``--force`` that replaces only an
earlier export. Every format's own checker (the validator, three.js, Spine's and Godot's
readers) is in the test module of that format.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from neuralpuppet.apps.engines.scene import boundary_loops, scene_from_model
from neuralpuppet.cli import main
from neuralpuppet.deform.stage import load_deformation_model
from neuralpuppet.errors import InputError


# ---- the scene --------------------------------------------------------------------------------
def test_boundary_loops_of_a_square_and_of_a_square_with_a_hole():
    # 2 x 2 grid of squares (9 vertices), CCW in y-down image coordinates
    quads = [(0, 1, 4, 3), (1, 2, 5, 4), (3, 4, 7, 6), (4, 5, 8, 7)]
    tris = [t for a, b, c, d in quads for t in ((a, c, b), (a, d, c))]
    loops = boundary_loops(np.array(tris))
    assert len(loops) == 1 and sorted(loops[0]) == [0, 1, 2, 3, 5, 6, 7, 8]
    ring = [(i, j) for i, j in zip(loops[0], loops[0][1:] + loops[0][:1])]
    assert all(abs(a - b) in (1, 3) for a, b in ring)  # neighbours along the outline only
    # 3 x 3 grid less its middle square: an outer loop of 12 and a hole of 4
    idx = lambda r, c: 4 * r + c  # noqa: E731
    cells = [(r, c) for r in range(3) for c in range(3) if (r, c) != (1, 1)]
    tris = []
    for r, c in cells:
        a, b, cc, d = idx(r, c), idx(r, c + 1), idx(r + 1, c + 1), idx(r + 1, c)
        tris += [(a, cc, b), (a, d, cc)]
    loops = boundary_loops(np.array(tris))
    assert [len(lp) for lp in loops] == [12, 4]
    assert sorted(loops[1]) == [idx(1, 1), idx(1, 2), idx(2, 1), idx(2, 2)]


def test_scene_splits_the_puppet_into_parts_and_maps_keys_to_frame_pixels(tiny_run):
    model = load_deformation_model(tiny_run["dir"])
    p = model.puppet
    keys = model.rest_pose(3).double().numpy() + np.random.default_rng(0).normal(0, 0.01, (3, p.num_vertices, 2))
    sc = scene_from_model(model, keys, fps=10, interpolation="step", key_names=["a", "b", "c"])
    # every vertex in exactly one part, every face in its part's triangles, hull loop first
    allv = np.concatenate([m.vertex_index for m in sc.parts])
    assert sorted(allv.tolist()) == list(range(p.num_vertices))
    assert sum(len(m.triangles) for m in sc.parts) == p.num_faces
    for k, m in enumerate(sc.parts):
        assert (p.vertex_part[m.vertex_index] == k).all()
        got = {tuple(sorted(t)) for t in m.vertex_index[m.triangles].tolist()}
        want = {tuple(sorted(t)) for t in p.faces[p.face_part == k].tolist()}
        assert got == want
        hull = m.vertex_index[:m.hull]
        assert m.hull >= 3 and set(hull.tolist()) <= set(p.faces[p.face_part == k].ravel().tolist())
        np.testing.assert_array_equal(m.uvs, p.uvs[m.vertex_index])
    # keys: canvas -> original frame pixels, the inverse of the run's transform
    S = model.canvas_size
    back = model.transform.to_canvas(sc.keys.reshape(-1, 2)).reshape(sc.keys.shape) / S
    np.testing.assert_allclose(back, keys, atol=1e-9)
    np.testing.assert_allclose(sc.times, [0, 0.1, 0.2])
    assert sc.draw_order.tolist() == [list(range(len(p.part_names)))] * 3 and not sc.order_changes
    # the canvas square in frame pixels: its corners map to the canvas corners
    corners = model.transform.to_canvas(np.array([sc.canvas_origin, sc.canvas_origin + sc.canvas_extent]))
    np.testing.assert_allclose(corners, [[0, 0], [S, S]], atol=1e-9)


def test_bones_follow_the_kinematic_tree_and_skip_released_joints(tiny_run):
    model = load_deformation_model(tiny_run["dir"])
    tree = model.kinematic_tree()
    sc = scene_from_model(model, model.rest_pose(1).numpy(), fps=12, interpolation="step", key_names=["rest"])
    assert sc.bones[0].name == "root" and sc.bones[0].parent is None
    by_part = {b.part: i for i, b in enumerate(sc.bones) if b.part is not None}
    for k, parent in tree.parent.items():
        b = sc.bones[by_part[k]]
        assert b.parent < by_part[k]  # parents first
        if parent is None:
            assert b.parent == 0
            np.testing.assert_allclose(b.position, sc.rest[model.puppet.vertex_part == k].mean(0))
        else:
            assert sc.bones[b.parent].part == parent
            np.testing.assert_allclose(b.position, sc.rest[tree.pivot[k]])
    assert [sc.parts[k].bone for k in range(len(sc.parts))] == [by_part[k] for k in range(len(sc.parts))]
    # a released joint is no bone: its part hangs from the skeleton root
    limb = tree.limbs[0]
    j = next(i for i, (a, b) in enumerate(model.puppet.joints.tolist())
             if {int(model.puppet.vertex_part[a]), int(model.puppet.vertex_part[b])} == {limb, tree.parent[limb]})
    model.release([j])
    sc2 = scene_from_model(model, model.rest_pose(1).numpy(), fps=12, interpolation="step", key_names=["rest"])
    b = next(b for b in sc2.bones if b.part == limb)
    assert sc2.bones[b.parent].part != tree.parent[limb]


def test_scene_rejects_bad_poses(tiny_run):
    model = load_deformation_model(tiny_run["dir"])
    V = model.puppet.num_vertices
    with pytest.raises(InputError, match="poses must be"):
        scene_from_model(model, np.zeros((2, V + 1, 2)), fps=12, interpolation="step", key_names=["a", "b"])
    with pytest.raises(InputError, match="fps"):
        scene_from_model(model, np.zeros((1, V, 2)), fps=0, interpolation="step", key_names=["a"])
    with pytest.raises(InputError, match="NaN"):
        scene_from_model(model, np.full((1, V, 2), np.nan), fps=12, interpolation="step", key_names=["a"])
    with pytest.raises(InputError, match="permutations"):
        scene_from_model(model, np.zeros((1, V, 2)), fps=12, interpolation="step", key_names=["a"],
                         draw_order=np.zeros((1, len(model.puppet.part_names)), np.int64))
    with pytest.raises(InputError, match="interpolation"):
        scene_from_model(model, np.zeros((1, V, 2)), fps=12, interpolation="cubic", key_names=["a"])


# ---- the command ------------------------------------------------------------------------------
def _glb_json(path) -> dict:
    data = path.read_bytes()
    assert data[:4] == b"glTF"
    n = int.from_bytes(data[12:16], "little")
    return json.loads(data[20:20 + n])


def test_export_the_runs_frames_as_gltf_one_key_per_frame(tiny_run, tmp_path, capsys):
    out = tmp_path / "char.glb"
    assert main(["export", str(tiny_run["dir"]), "--format", "gltf", "--out", str(out), "--fit-mode", "none",
                 "--fps", "8", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    n_frames = len(list(tiny_run["frames"].glob("*.png")))
    assert doc["keys"] == n_frames and doc["interpolation"] == "step" and doc["files"] == [str(out)]
    g = _glb_json(out)
    assert g["asset"]["generator"].startswith("neuralpuppet")
    assert len(g["animations"]) == 1
    # the keys are the network's fits of the run's frames, in the manifest's order
    model = load_deformation_model(tiny_run["dir"])
    from neuralpuppet.pipeline import Pipeline

    rf = Pipeline(tiny_run["dir"]).run_frames()
    with torch.no_grad():
        want = model.network(rf.images).double().numpy()
    from neuralpuppet.apps.engines.animation import fitted_poses

    from neuralpuppet.deform.fit_settings import FitSettings

    got = fitted_poses(Pipeline(tiny_run["dir"]), rf.images, rf.masks, FitSettings("none", 0))
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_export_select_poses_rest_and_inbetween(tiny_run, tmp_path, capsys):
    run = str(tiny_run["dir"])
    names = sorted(p.stem for p in tiny_run["frames"].glob("*.png"))
    assert main(["export", run, "--format", "gltf", "--out", str(tmp_path / "sel"), "--select",
                 f"{names[3]},{names[1]}", "--fit-mode", "none", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["keys"] == 2 and (tmp_path / "sel" / "run.glb").is_file()
    assert (tmp_path / "sel" / ".neuralpuppet-export").is_file()
    # a fit.json from `fit` as poses: its vertices exactly
    assert main(["fit", run, str(tiny_run["frames"] / f"{names[2]}.png"), "--out", str(tmp_path / "fit"),
                 "--fit-mode", "none"]) == 0
    assert main(["export", run, "--format", "gltf", "--out", str(tmp_path / "p.glb"), "--poses",
                 str(tmp_path / "fit" / "fit.json"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["keys"] == 1
    # the rest pose alone; an in-between of two of the run's frames by name: linear keys
    assert main(["export", run, "--format", "gltf", "--out", str(tmp_path / "r.glb"), "--rest"]) == 0
    assert main(["export", run, "--format", "gltf", "--out", str(tmp_path / "ib.glb"), "--inbetween", names[1],
                 str(tiny_run["frames"] / f"{names[5]}.png"), "--steps", "3", "--fit-mode", "none", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["keys"] == 5 and doc["interpolation"] == "linear"


def test_poses_file_of_another_puppet_or_canvas_is_refused(tiny_run, tmp_path):
    from neuralpuppet.apps.engines.animation import poses_from_json

    f = tmp_path / "pose.json"
    f.write_text(json.dumps({"name": "x", "canvas_size": 32, "vertices_canvas_px": [[1, 2]] * 7}))
    with pytest.raises(InputError, match="has 7 vertices; this run's puppet has"):
        poses_from_json(f, 32, 50)
    f.write_text(json.dumps({"name": "x", "canvas_size": 64, "vertices_canvas_px": [[1, 2]] * 50}))
    with pytest.raises(InputError, match="64 px canvas"):
        poses_from_json(f, 32, 50)
    f.write_text("{not json")
    with pytest.raises(InputError, match="not a JSON poses file"):
        poses_from_json(f, 32, 50)
    f.write_text(json.dumps({"something": 1}))
    with pytest.raises(InputError, match="holds no poses"):
        poses_from_json(f, 32, 50)
    f.write_text(json.dumps({"canvas_size": 32, "vertices_canvas_px": [[1, 2]] * 49 + [[float("nan"), 0]]}))
    with pytest.raises(InputError, match="pose 'pose'"):
        poses_from_json(f, 32, 50)
    with pytest.raises(InputError, match="poses file not found"):
        poses_from_json(tmp_path / "missing.json", 32, 50)
    f.write_text(json.dumps({"canvas_size": 32, "vertices_canvas_px": [[3.2, 6.4]] * 50}))
    poses, names = poses_from_json(f, 32, 50)
    assert poses.shape == (1, 50, 2) and names == ["pose"]
    np.testing.assert_allclose(poses[0, 0], [0.1, 0.2])


@pytest.mark.parametrize("argv, message", [
    (["--format", "fbx"], "--format 'fbx': choose gltf, spine or godot"),
    (["--format", "gltf", "--inbetween", "no_such_frame", "also_not"], "frame 'no_such_frame' is not in the run"),
    (["--format", "gltf", "--frames", "/no/such/image.png"], "/no/such/image.png: not found"),
    (["--format", "gltf", "--inbetween", "only_one"], "at least two keyframes"),
    (["--format", "gltf", "--fps", "0"], "--fps must be a positive number"),
    (["--format", "gltf", "--select", "nope"], "frame 'nope' is not in the run"),
    (["--format", "spine", "--out-as", "x.json"], "--out for spine is a folder, not a .json file"),
])
def test_bad_input_is_one_line(tiny_run, tmp_path, capsys, argv, message):
    out = ["--out", str(tmp_path / "e.glb")]
    if "--out-as" in argv:
        i = argv.index("--out-as")
        out = ["--out", str(tmp_path / argv[i + 1])]
        argv = argv[:i]
    assert main(["export", str(tiny_run["dir"]), *argv, *out, "--fit-mode", "none"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
    assert not (tmp_path / "e.glb").exists()


def test_a_corrupt_frame_is_a_clear_error(tiny_run, tmp_path, capsys):
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n not really")
    assert main(["export", str(tiny_run["dir"]), "--format", "gltf", "--out", str(tmp_path / "e.glb"),
                 "--frames", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "broken.png" in err, err


def test_force_replaces_only_an_earlier_export(tiny_run, tmp_path, capsys):
    run = str(tiny_run["dir"])
    out = tmp_path / "spine_out"
    args = ["export", run, "--format", "gltf", "--out", str(out), "--rest"]
    assert main(args) == 0
    assert main(args) == 2 and "use --force" in capsys.readouterr().err
    assert main(args + ["--force"]) == 0
    # a folder of the user's: never replaced, with or without --force
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    assert main(["export", run, "--format", "gltf", "--out", str(mine), "--rest", "--force"]) == 2
    assert "not written by `neuralpuppet export`" in capsys.readouterr().err
    assert (mine / "notes.txt").read_text() == "keep me"
    # a .glb that some other tool wrote, and the run itself
    other = tmp_path / "other.glb"
    other.write_bytes(b"glTF\x02\x00\x00\x00" + b"\x00" * 12 + b'{"asset":{"generator":"Blender"}}')
    assert main(["export", run, "--format", "gltf", "--out", str(other), "--rest", "--force"]) == 2
    assert other.read_bytes().endswith(b'"Blender"}}')
    capsys.readouterr()
    assert main(["export", run, "--format", "gltf", "--out", run, "--rest", "--force"]) == 2
    assert "an input of this export" in capsys.readouterr().err
    assert (tiny_run["dir"] / "checkpoint.pt").is_file()
    assert main(["export", run, "--format", "gltf", "--out", str(tiny_run["frames"].parent), "--frames",
                 str(tiny_run["frames"]), "--force"]) == 2
    assert "an input of this export" in capsys.readouterr().err
