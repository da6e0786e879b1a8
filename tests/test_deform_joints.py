"""Joints the frames release (neuralpuppet.deform.joints): the gap measure, the rule, the
model and tree without the released joint, and the decision surviving a reload."""

import json

import numpy as np
import torch

from neuralpuppet.deform.joints import decide, joint_gaps
from neuralpuppet.deform.losses import REFERENCE_SIDE


def test_joint_gaps_and_the_rule_by_hand():
    v = torch.zeros(3, 4, 2)
    v[:, 1] = torch.tensor([[1.0, 0.0], [0.0, 2.0], [3.0, 4.0]]) / REFERENCE_SIDE  # vertex 1 moves away from 0
    gaps = joint_gaps(v, torch.tensor([[0, 1], [2, 3]]))
    np.testing.assert_allclose(gaps.numpy(), [[1.0, 2.0, 5.0], [0.0, 0.0, 0.0]], atol=1e-5)
    apart = np.array([[False, False, True], [True, True, False]])
    assert decide(apart, 0.5, 1) == (1,) and decide(apart, 0.2, 1) == (0, 1) and decide(apart, 0.7, 1) == ()
    assert decide(apart, 0.2, min_frames=2) == (1,)  # one frame is not enough to release a joint


def _hinged_hand_model():
    """A 64 px puppet: body, an arm hinged to it, a hand overlapping the arm's tip (so hinged to it)."""
    import warnings

    from neuralpuppet.data.frames import CanvasTransform
    from neuralpuppet.deform.losses import LossWeights
    from neuralpuppet.deform.model import DeformConfig
    from neuralpuppet.deform.stage import build_model
    from neuralpuppet.puppet.build import BuildSettings, build_puppet_from_masks

    S = 64
    ref = np.zeros((S, S, 4), np.uint8)
    parts = []
    for name, (y0, y1, x0, x1), colour in (("body", (14, 44, 18, 36), (200, 60, 60)),
                                           ("arm", (20, 26, 34, 48), (60, 160, 60)),
                                           ("hand", (18, 30, 46, 56), (60, 60, 200))):
        m = np.zeros((S, S), bool)
        m[y0:y1, x0:x1] = True
        ref[m] = (*colour, 255)
        parts.append((name, m))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        puppet = build_puppet_from_masks(ref, parts, BuildSettings(target_edge_px=4.0))
    return build_model(puppet, CanvasTransform(1.0, (0.0, 0.0), S), (S, S),
                       DeformConfig(canvas_size=S, latent_dim=8, encoder_base_channels=8, decoder_hidden=(32,)),
                       LossWeights(pyramid_levels=0))


def test_the_frames_release_a_hand_thrown_off_the_arm():
    """Frames that show the hand away from the arm release its joint; frames that show it at
    the hinge (even turned about it) keep it."""
    from neuralpuppet.deform.joints import review_joints
    from neuralpuppet.deform.search import rotate_about
    from neuralpuppet.puppet.skeleton import kinematic_tree

    model = _hinged_hand_model()
    P = model.puppet
    tree = kinematic_tree(P)
    hand, arm = P.part_names.index("hand"), P.part_names.index("arm")
    assert tree.parent[hand] == arm and len(P.joints) == 2
    j = next(i for i, (p, q) in enumerate(P.joints) if hand in (P.vertex_part[p], P.vertex_part[q]))
    rest = model.rest_pose(3)
    moves = torch.as_tensor(tree.moves[hand])
    thrown = rest.clone()
    thrown[:, moves] += torch.tensor([0.0, 24.0]) / 128  # the hand far below the arm
    turned = rotate_about(rest, moves, rest[:, tree.pivot[hand]], np.deg2rad(60.0))  # a wrist turn: still hinged
    with torch.no_grad():
        x_far = model.renderer(thrown, 64, background=model.background)
        x_turn = model.renderer(turned, 64, background=model.background)
    far = review_joints(model, rest, x_far.rgb, x_far.mask)
    kept = review_joints(model, rest, x_turn.rgb, x_turn.mask)
    assert far.released == (j,) and far.apart[j].all() and (far.gaps[j] > 10).all()
    assert kept.released == () and not kept.apart.any()


def test_a_fit_that_holds_the_hinge_open_is_compared_with_the_hinge_closed():
    """The joints term is soft: a fit may already put the hand where it is drawn, the hinge held
    open. The hinged alternative is then the hand put back on the hinge (and turned about it), so
    the frames still show the parts apart; a fit whose hinge is open by a pixel is not."""
    from neuralpuppet.deform.joints import review_joints
    from neuralpuppet.puppet.skeleton import kinematic_tree

    model = _hinged_hand_model()
    P = model.puppet
    tree = kinematic_tree(P)
    hand = P.part_names.index("hand")
    j = next(i for i, (p, q) in enumerate(P.joints) if hand in (P.vertex_part[p], P.vertex_part[q]))
    rest = model.rest_pose(3)
    moves = torch.as_tensor(tree.moves[hand])
    thrown = rest.clone()
    thrown[:, moves] += torch.tensor([0.0, 24.0]) / 128
    with torch.no_grad():
        x_far = model.renderer(thrown, 64, background=model.background)
        x_rest = model.renderer(rest, 64, background=model.background)
    held_open = review_joints(model, thrown, x_far.rgb, x_far.mask)  # the fit is the drawing itself
    assert held_open.released == (j,) and (held_open.gaps[j] > 10).all() and (held_open.gains[j] > 0.5).all()
    jitter = rest.clone()
    jitter[:, moves] += torch.tensor([1.0, 0.0]) / 128  # a fit's one-pixel slack at the hinge
    kept = review_joints(model, jitter, x_rest.rgb, x_rest.mask)
    assert kept.released == () and not kept.apart.any()


def test_a_released_joint_frees_its_part(tiny_run):
    from neuralpuppet.deform.stage import load_deformation_model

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

    from neuralpuppet.deform.stage import load_deformation_model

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
                     search_min_steps=1,
                     search_at=(), pose_augment=0, release_at=0.5, release_gap_px=1e-6, release_fraction=0.0)
    mc = DeformConfig(canvas_size=32, latent_dim=8, encoder_base_channels=8, decoder_hidden=(32,))
    res = train_deformation(puppet, frames, tmp_path / "run", mc, tc, progress=False)
    doc = json.loads((tmp_path / "run" / "joints.json").read_text())
    assert len(doc["joints"]) == len(puppet.joints)
    released = [i for i, j in enumerate(doc["joints"]) if j["released"]]
    assert res.model.released == tuple(released)  # the file says what the model does
    assert all(0.0 <= j["frames_apart"] <= 1.0 for j in doc["joints"])
    assert [h["step"] for h in res.history if "released_joints" in h] == [4]  # reviewed once, at step 3 (0-based)
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert json.loads(state["extra"])["joints_reviewed"] is True
