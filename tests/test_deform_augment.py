"""Pose augmentation (neuralpuppet.deform.augment): rigid limb turns that keep the hinges
closed, checked against the limb search's single-part rotation, and its use in training."""

import numpy as np
import pytest
import torch

from neuralpuppet.deform.arap import arap_energy, joints_energy
from neuralpuppet.deform.augment import articulate, random_poses
from neuralpuppet.deform.losses import nmr_coordinates
from neuralpuppet.deform.search import rotate_about
from neuralpuppet.puppet.skeleton import kinematic_tree

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def model(tiny_model):
    return tiny_model


def _pairwise(u):
    """(B, n, n) distances between the points of (B, n, 2), by explicit differences."""
    return (u[:, :, None] - u[:, None]).norm(dim=-1)


def test_one_limb_angle_is_the_search_rotation_of_that_subtree(model):
    tree = kinematic_tree(model.puppet)
    v = model.rest_pose(2)
    n = len(tree.limbs)
    zero = articulate(v, tree, torch.zeros(2, n), torch.zeros(2), torch.zeros(2, 2))
    torch.testing.assert_close(zero, v)
    j = tree.limbs.index(model.puppet.part_names.index("arm_r_upper"))
    angles = torch.zeros(2, n)
    angles[:, j] = torch.tensor([0.7, -1.9])
    got = articulate(v, tree, angles, torch.zeros(2), torch.zeros(2, 2))
    k = tree.limbs[j]
    moving = torch.as_tensor(tree.moves[k])
    for b, a in enumerate((0.7, -1.9)):
        want = rotate_about(v[b:b + 1], moving, v[b:b + 1, tree.pivot[k]], a)
        torch.testing.assert_close(got[b:b + 1], want)
    # a global turn and shift: a rigid motion of the whole pose about its centroid
    shift = torch.tensor([[0.03, -0.02], [0.0, 0.01]])
    moved = articulate(v, tree, torch.zeros(2, n), torch.tensor([0.3, 0.0]), shift)
    torch.testing.assert_close(moved.mean(1), v.mean(1) + shift)
    torch.testing.assert_close(_pairwise(moved), _pairwise(v), atol=1e-5, rtol=0)


def test_random_poses_keep_parts_rigid_and_hinges_closed(model):
    P = model.puppet
    tree = kinematic_tree(P)
    v = model.rest_pose(6)
    g = torch.Generator().manual_seed(0)
    poses = random_poses(v, tree, 40.0, 10.0, 0.04, g)
    assert float((poses - v).abs().amax(dim=(1, 2)).min()) > 0.01  # every pose moved
    # each part's shape is unchanged (its pairwise distances), so ARAP against the rest is 0,
    # and the joints term of the rest pose (0) stays 0
    part = torch.as_tensor(P.vertex_part)
    for k in range(len(P.part_names)):
        sel = part == k
        torch.testing.assert_close(_pairwise(poses[:, sel]), _pairwise(v[:, sel]), atol=1e-5, rtol=0)
    assert float(arap_energy(model.arap, nmr_coordinates(poses), reduction="sum").max()) < 1e-6
    torch.testing.assert_close(joints_energy(nmr_coordinates(poses), model.joints),
                               joints_energy(nmr_coordinates(v), model.joints), atol=1e-7, rtol=0)
    # the same generator state draws the same poses (a resumed run draws what it would have)
    again = random_poses(v, tree, 40.0, 10.0, 0.04, torch.Generator().manual_seed(0))
    torch.testing.assert_close(again, poses, rtol=0, atol=0)
    # limb turns are bounded: no limb turned by more than 40 degrees relative to its parent
    rest_dir, pose_dir = [], []
    for k in tree.limbs:
        sel = np.nonzero(P.vertex_part == k)[0]
        far = sel[np.argmax(np.linalg.norm(P.vertices[sel] - P.vertices[tree.pivot[k]], axis=1))]
        rest_dir.append(v[:, far] - v[:, tree.pivot[k]])
        pose_dir.append(poses[:, far] - poses[:, tree.pivot[k]])
    ang = lambda e: torch.atan2(e[..., 1], e[..., 0])  # noqa: E731
    absolute = torch.stack([ang(p) - ang(r) for p, r in zip(pose_dir, rest_dir)], 1)  # (B, K-1)
    order = list(tree.limbs)
    for j, k in enumerate(order):
        par = tree.parent[k]
        rel = absolute[:, j] - (absolute[:, order.index(par)] if par in order else 0.0)
        rel = torch.remainder(rel + np.pi, 2 * np.pi) - np.pi
        bound = np.deg2rad(40.0) + (np.deg2rad(10.0) if par not in order else 0.0)
        assert float(rel.abs().max()) <= bound + 1e-4, P.part_names[k]


def test_free_parts_turn_and_move_in_new_poses(free_hand_model):
    model = free_hand_model
    P = model.puppet
    tree = kinematic_tree(P)
    hand = P.vertex_part == P.part_names.index("hand")
    v = model.rest_pose(6)
    g = torch.Generator().manual_seed(3)
    poses = random_poses(v, tree, 40.0, 0.0, 0.0, g, vertex_part=P.vertex_part, free_shift=0.1)
    moved = (poses[:, hand].mean(1) - v[:, hand].mean(1)).norm(dim=-1)  # (6,) how far the hand went
    assert float(moved.min()) > 1e-3 and float(moved.max()) <= 0.1 * np.sqrt(2) + 1e-6
    torch.testing.assert_close(_pairwise(poses[:, hand]), _pairwise(v[:, hand]), atol=1e-5, rtol=0)  # rigid
    body = P.vertex_part == P.part_names.index("body")
    torch.testing.assert_close(poses[:, body], v[:, body])  # no global motion asked: the root stays
