"""Joints the frames release (neuralpuppet.deform.joints): the gap measure, the rule, the
model and tree without the released joint, and the decision surviving a reload."""

import json

import numpy as np
import pytest
import torch

from neuralpuppet.deform.joints import joint_gaps, review_joints
from neuralpuppet.deform.losses import REFERENCE_SIDE


def test_joint_gaps_and_the_rule_by_hand():
    v = torch.zeros(3, 4, 2)
    v[:, 1] = torch.tensor([[1.0, 0.0], [0.0, 2.0], [3.0, 4.0]]) / REFERENCE_SIDE  # vertex 1 moves away from 0
    gaps = joint_gaps(v, torch.tensor([[0, 1], [2, 3]]))
    np.testing.assert_allclose(gaps.numpy(), [[1.0, 2.0, 5.0], [0.0, 0.0, 0.0]], atol=1e-5)
    r = review_joints(gaps.numpy(), gap_px=3.0, fraction=0.2)  # joint 0 apart in 1 of 3 frames (33 %)
    assert r.released == (0,)
    assert review_joints(gaps.numpy(), gap_px=3.0, fraction=0.5).released == ()
    assert review_joints(gaps.numpy(), gap_px=6.0, fraction=0.0).released == ()


def test_a_released_joint_frees_its_part(tiny_run):
    from neuralpuppet.deform.train import load_deformation_model

    model = load_deformation_model(tiny_run["dir"])
    P = model.puppet
    names = P.part_names
    j = next(i for i, (p, q) in enumerate(P.joints)
             if {names[P.vertex_part[p]], names[P.vertex_part[q]]} == {"torso", "tail"})
    assert names.index("tail") in model.kinematic_tree().limbs
    model.release([j])
    assert len(model.joints) == len(P.joints) - 1
    tree = model.kinematic_tree()
    assert [names[k] for k in tree.free] == ["tail"] and names[tree.root] == "torso"


def test_released_joints_are_kept_by_the_run(tmp_path, tiny_run):
    """A run whose checkpoint records released joints loads with them released."""
    import shutil

    from neuralpuppet.deform.train import load_deformation_model

    run = tmp_path / "run"
    shutil.copytree(tiny_run["dir"], run)
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    extra = json.loads(state["extra"])
    extra["released_joints"] = [0]
    state["extra"] = json.dumps(extra)
    torch.save(state, run / "checkpoint.pt")
    model = load_deformation_model(run)
    assert model.released == (0,) and len(model.joints) == len(model.puppet.joints) - 1


def test_training_reviews_the_joints_once_and_writes_the_decision(tmp_path, tiny_run):
    from neuralpuppet.data.frames import load_frames
    from neuralpuppet.data.synth import SynthConfig, synthesize
    from neuralpuppet.deform.model import DeformConfig
    from neuralpuppet.deform.train import TrainConfig, train_deformation
    from neuralpuppet.puppet.build import BuildSettings

    char = synthesize(SynthConfig(frames=8, size=32, seed=3))
    puppet = char.build_puppet(BuildSettings(target_edge_px=4.0))
    frames = load_frames(tiny_run["frames"], canvas_size=32)
    # a threshold of 0 px and 0 % releases every joint that shows any gap at all
    tc = TrainConfig(steps=6, batch_size=4, warmup_steps=1, preview_every=100, checkpoint_every=100, seed=0,
                     search_at=(), pose_augment=0, release_at=0.5, release_gap_px=1e-6, release_fraction=0.0)
    mc = DeformConfig(canvas_size=32, latent_dim=8, encoder_base_channels=8, decoder_hidden=(32,))
    res = train_deformation(puppet, frames, tmp_path / "run", mc, tc, progress=False)
    doc = json.loads((tmp_path / "run" / "joints.json").read_text())
    assert len(doc["joints"]) == len(puppet.joints)
    released = [i for i, j in enumerate(doc["joints"]) if j["released"]]
    assert res.model.released == tuple(released) and released  # an untrained network leaves gaps
    assert sum("released_joints" in h for h in res.history) == 1  # reviewed once, at step 3
