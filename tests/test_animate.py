"""``neuralpuppet animate``: a trained puppet driven by motion capture (issue 35, section 3),
and the plain ARAP deformation by handles it is compared with.

Grouped as the house style asks: the ARAP solve first (1-, 2- and 4-triangle meshes moved by a
known rigid map, handles hit, its rotation fit against a brute-force search), then the command
(smoke, feature: warm start against cold start, bad input). The command runs on a synthetic
AnimatedDrawings character and clip (the helpers of ``test_mocap_synth``), moved by
``synth --drawing``, with a puppet built from its rest frame and a few training steps: the
poses are poor, what is checked is the plumbing and the measured properties.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from PIL import Image

from neuralpuppet.cli import main
from neuralpuppet.errors import InputError
from test_mocap_synth import BASE, _one_line_error, write_bvh, write_character, write_configs


# ---------------------------------------------------------------------------------------------
# ARAP with handles
# ---------------------------------------------------------------------------------------------
def _rigid(theta=0.6, t=(3.0, -2.0)):
    c, s = np.cos(theta), np.sin(theta)
    R = np.array([[c, -s], [s, c]])
    return lambda p: np.asarray(p, float) @ R.T + np.asarray(t)


MESHES = {
    1: (np.array([[0, 0], [2, 0], [0.5, 1.5]]), np.array([[0, 1, 2]])),
    2: (np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]]), np.array([[0, 1, 2], [0, 2, 3]])),
    4: (np.array([[0, 0], [2, 0], [2, 2], [0, 2], [1.1, 0.9]]), np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])),
}


@pytest.mark.parametrize("n", [1, 2, 4])
def test_arap_rigid_map_reproduced_exactly(n):
    """Handles moved by one rigid map: the whole mesh follows it exactly, handles hit."""
    from neuralpuppet.deform.arap_handles import arap_deform, arap_energy_np, arap_handles

    v, f = MESHES[n]
    move = _rigid()
    # two handles: one on a vertex, one inside a face (barycentric)
    hf = np.array([0, len(f) - 1])
    hb = np.array([[1.0, 0, 0], [0.2, 0.3, 0.5]])
    pts = np.stack([(hb[k][:, None] * v[f[hf[k]]]).sum(0) for k in range(2)])
    s = arap_handles(v, f, hf, hb)
    x, _ = arap_deform(s, move(pts), iterations=200, tolerance=1e-13)
    np.testing.assert_allclose(x, move(v), atol=1e-8)
    assert arap_energy_np(s, x) < 1e-12


def test_arap_hits_handles_and_lowers_energy():
    """A non-rigid pull: every handle on its target to rounding, the energy never rises."""
    from neuralpuppet.deform.arap_handles import arap_deform, arap_energy_np, arap_handles

    g = np.stack(np.meshgrid(np.arange(5.0), np.arange(3.0)), -1).reshape(-1, 2)
    f = []
    for r in range(2):
        for c in range(4):
            a = r * 5 + c
            f += [[a, a + 1, a + 6], [a, a + 6, a + 5]]
    f = np.array(f)
    hf, hb = np.array([0, 7, 15]), np.array([[1.0, 0, 0], [0, 1.0, 0], [1 / 3, 1 / 3, 1 / 3]])
    s = arap_handles(g, f, hf, hb)
    t = np.array([[0.0, 0.0], [4.5, 1.5], [2.0, 2.5]])
    x, e = None, []
    for _ in range(6):
        x, _ = arap_deform(s, t, init=x, iterations=1)
        e.append(arap_energy_np(s, x))
        hit = np.stack([(hb[k][:, None] * x[f[hf[k]]]).sum(0) for k in range(3)])
        np.testing.assert_allclose(hit, t, atol=1e-9)
    assert all(b <= a + 1e-9 for a, b in zip(e, e[1:])), e


def test_arap_rotation_fit_against_brute_force():
    """The closed-form R_i against a search over 7200 angles of the one-ring energy."""
    from neuralpuppet.deform.arap_handles import arap_handles, fit_rotations

    v, f = MESHES[4]
    s = arap_handles(v, f, np.array([0]), np.array([[1.0, 0, 0]]))
    x = v + np.random.default_rng(0).normal(0, 0.3, v.shape)
    rot = fit_rotations(s, x)
    ang = np.linspace(-np.pi, np.pi, 7200, endpoint=False)
    for i in range(len(v)):
        best, arg = np.inf, 0.0
        for a in ang:
            c, sn = np.cos(a), np.sin(a)
            e = 0.0
            for (p, q), w in zip(s.edges, s.weight):
                if i not in (p, q):
                    continue
                j = q if p == i else p
                r = v[i] - v[j]
                d = (x[i] - x[j]) - np.array([c * r[0] - sn * r[1], sn * r[0] + c * r[1]])
                e += w * d @ d
            if e < best:
                best, arg = e, a
        got = np.arctan2(rot[i, 1], rot[i, 0])
        assert abs((got - arg + np.pi) % (2 * np.pi) - np.pi) < 2e-3


def test_arap_bad_input():
    from neuralpuppet.deform.arap_handles import arap_deform, arap_handles

    v, f = MESHES[2]
    with pytest.raises(InputError, match="at least one handle"):
        arap_handles(v, f, np.zeros(0, int), np.zeros((0, 3)))
    two = np.concatenate([v, v + 5]), np.concatenate([f, f + 4])
    with pytest.raises(InputError, match="every piece needs a handle"):
        arap_handles(*two, np.array([0]), np.array([[1.0, 0, 0]]))
    s = arap_handles(v, f, np.array([0]), np.array([[1.0, 0, 0]]))
    with pytest.raises(InputError, match="1 handles"):
        arap_deform(s, np.zeros((2, 2)))


# ---------------------------------------------------------------------------------------------
# the command
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def mocap_run(tmp_path_factory, one_thread):
    """A synthetic drawing moved by a synthetic clip, its puppet, and a run of a few steps."""
    root = tmp_path_factory.mktemp("animate")
    char = write_character(root / "char", BASE)
    bvh = write_bvh(root / "clip.bvh", frames=12)
    rcfg, mcfg = write_configs(root)
    synth = root / "synth"
    assert main(["synth", "--drawing", str(char), "--bvh", str(bvh), "--retarget", str(rcfg), "--motion", str(mcfg),
                 "--max-size", "256", "--out", str(synth)]) == 0
    gt = json.loads((synth / "ground_truth.json").read_text())
    order = ",".join(p["name"] for p in sorted(gt["parts"], key=lambda p: int(p["label"])))
    assert main(["puppet", "build", "--image", str(synth / "frames" / "rest_000.png"), "--parts",
                 str(synth / "masks" / "rest_000.png"), "--order", order, "--canvas-size", "32",
                 "--out", str(root / "puppet")]) == 0
    assert main(["train", "--puppet", str(root / "puppet"), "--frames", str(synth / "frames"), "--out",
                 str(root / "run"), "--size", "32", "--steps", "6", "--batch-size", "4", "--search-at", "none",
                 "--pose-augment", "0", "--keep-joints", "--preview-every", "6", "--quiet"]) == 0
    base = ["animate", str(root / "run"), "--bvh", str(bvh), "--retarget", str(rcfg), "--motion", str(mcfg),
            "--drawing", str(char)]
    return {"root": root, "char": char, "bvh": bvh, "retarget": rcfg, "motion": mcfg, "synth": synth,
            "run": root / "run", "argv": base}


def test_parser_without_running():
    import argparse

    from neuralpuppet.cli import animate

    sub = argparse.ArgumentParser().add_subparsers()
    p = animate.add_parser(sub)
    a = p.parse_args(["RUN", "--bvh", "c.bvh", "--retarget", "r.yaml", "--drawing", "D", "--out", "O",
                      "--engine", "spine", "--cold-start"])
    assert a.engine == "spine" and a.cold_start and a.steps == 20 and a.frames is None and a.func is animate.run
    assert (a.alpha_reg, a.alpha_joints) == (25.0, 50.0)  # the paper's, as `deform`


def test_smoke_outputs_and_frame_count(mocap_run, tmp_path):
    from neuralpuppet.apps.export import ffmpeg_available

    out = tmp_path / "a"
    assert main([*mocap_run["argv"], "--frames", "5", "--steps", "4", "--engine", "gltf", "--out", str(out)]) == 0
    frames = sorted((out / "frames").glob("*.png"))
    assert len(frames) == 5
    assert Image.open(frames[0]).mode == "RGBA"
    assert Image.open(out / "animate.gif").n_frames == 5
    assert len(json.loads((out / "sprites.json").read_text())["frames"]) == 5
    assert (out / "compare.png").is_file() and (out / "animate.mp4").is_file() == ffmpeg_available()
    doc = json.loads((out / "animate.json").read_text())
    assert doc["frames"] == 5 and len(doc["per_frame"]) == 5
    assert {"ours", "arap", "targets"} <= set(doc["stats"])
    assert doc["stats"]["arap"]["mean_distance_frame_px"] < 1e-3  # hard handles
    assert list((out / "engine").glob("*.glb"))
    # --force replaces an earlier animation, and only that
    assert main([*mocap_run["argv"], "--frames", "3", "--steps", "2", "--format", "png", "--no-baseline",
                 "--out", str(out), "--force"]) == 0
    assert len(list((out / "frames").glob("*.png"))) == 3


def test_warm_start_lowers_jitter(mocap_run):
    """Measured: the same clip posed from the previous frame's latent and from E(reference) each frame."""
    import torch

    from neuralpuppet.apps.animate import (find_ground_truth, jitter, joint_controls, pose_sequence, read_framing,
                                           retarget_clip, to_canvas)
    from neuralpuppet.apps.images import load_run_image
    from neuralpuppet.deform.stage import load_deformation_model

    model = load_deformation_model(mocap_run["run"])
    clip = retarget_clip(mocap_run["char"], mocap_run["bvh"], mocap_run["retarget"], mocap_run["motion"], 8)
    framing = read_framing(find_ground_truth(mocap_run["run"]))
    S = model.canvas_size
    controls = joint_controls(model, to_canvas(model, framing, clip.rest_texture), clip.joint_names)
    targets = torch.as_tensor(to_canvas(model, framing, clip.joints_texture) / S, dtype=torch.float32)
    with torch.no_grad():
        z0 = model.network.encode(load_run_image(model, framing.frames_dir / "rest_000.png").image)
    runs = {w: pose_sequence(model, z0, controls, targets, steps=4, warm_start=w) for w in (True, False)}
    j = {w: jitter(r.vertices.numpy() * S) for w, r in runs.items()}
    assert j[True] < j[False], j


def test_bad_input_one_line(mocap_run, tmp_path, capsys):
    argv, root = mocap_run["argv"], mocap_run["root"]
    out = ["--out", str(tmp_path / "o")]
    _one_line_error([*argv[:3], str(root / "nope.bvh"), *argv[4:], *out], capsys, "--bvh", "not found")
    _one_line_error([*argv, "--steps", "0", *out], capsys, "--steps")
    _one_line_error([*argv, "--alpha-reg", "-1", *out], capsys, "--alpha-reg")
    _one_line_error([*argv, "--format", "png,avi", *out], capsys, "--format")
    _one_line_error([*argv[:-1], str(root / "missing_char"), *out], capsys, "--drawing", "not a folder")
    # another drawing: its skeleton is not the one the run's frames were made from
    moved = {n: (x + 3, y, p) for n, (x, y, p) in BASE.items()}
    other = write_character(tmp_path / "other", moved, size=(126, 156))
    _one_line_error([*argv[:-1], str(other), *out], capsys, "not the one the run's frames were made from")
    # a framing that puts the joints off the puppet (a run of another character's frames)
    gt = json.loads((mocap_run["synth"] / "ground_truth.json").read_text())
    gt["origin"] = [gt["origin"][0] - 200.0, gt["origin"][1]]
    (tmp_path / "gt").mkdir()
    shutil.copytree(mocap_run["synth"] / "frames", tmp_path / "gt" / "frames")
    (tmp_path / "gt" / "ground_truth.json").write_text(json.dumps(gt))
    _one_line_error([*argv, "--ground-truth", str(tmp_path / "gt" / "ground_truth.json"), *out], capsys,
                    "outside the run's puppet")
    _one_line_error([*argv, "--ground-truth", str(tmp_path / "none.json"), *out], capsys, "not found")
