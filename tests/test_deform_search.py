"""Limb search (neuralpuppet.deform.search): the tree of parts, rigid subtree rotations,
per-frame losses, and recovery of a limb rotated far from the fit."""

import numpy as np
import pytest
import torch

from neuralpuppet.deform.arap import arap_energy, joints_energy
from neuralpuppet.deform.fit import fit_frames
from neuralpuppet.deform.losses import nmr_coordinates
from neuralpuppet.deform.search import limb_search, rigidify, rotate_about
from neuralpuppet.puppet.skeleton import kinematic_tree

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def model(tiny_model):
    return tiny_model


def test_tree_hangs_every_part_from_the_torso(model):
    P = model.puppet
    tree = kinematic_tree(P)
    names = P.part_names
    assert names[tree.root] == "torso"
    assert sorted(tree.order) == list(range(len(names)))  # every part reached through joints
    parent = {names[k]: names[p] for k, p in tree.parent.items() if p is not None}
    assert parent["arm_r_lower"] == "arm_r_upper" and parent["arm_r_upper"] == "torso"
    assert parent["ear_l"] == "head"
    for k in tree.limbs:
        assert P.vertex_part[tree.pivot[k]] == k  # the pivot is the part's own hinge vertex
        # a joint ties the pivot to a vertex of the parent at the same rest position
        pairs = [(p, q) for p, q in P.joints if tree.pivot[k] in (p, q)]
        assert pairs and any(P.vertex_part[q if p == tree.pivot[k] else p] == tree.parent[k] for p, q in pairs)
    upper = names.index("arm_r_upper")
    moved = set(np.unique(P.vertex_part[tree.moves[upper]]))
    assert moved == {upper, names.index("arm_r_lower")}


def test_subtree_rotation_keeps_the_regularisers(model):
    # ARAP (Eq. 2) and the joints (Eq. 3) of a posed mesh do not change when a part turns with
    # everything below it about its hinge: the search may compare frames by image loss alone
    tree = kinematic_tree(model.puppet)
    g = torch.Generator().manual_seed(0)
    v = model.rest_pose() + 0.004 * torch.randn(model.rest_pose().shape, generator=g)
    k = model.puppet.part_names.index("arm_r_upper")
    moving = torch.as_tensor(tree.moves[k])
    r = rotate_about(v, moving, v[:, tree.pivot[k]], np.deg2rad(120.0))
    assert float((r - v).abs().max()) > 0.05  # it moved a lot
    for f in (lambda u: arap_energy(model.arap, nmr_coordinates(u), reduction="sum"),
              lambda u: joints_energy(nmr_coordinates(u), model.joints)):
        torch.testing.assert_close(f(r), f(v), rtol=1e-4, atol=1e-7)


def test_frame_losses_are_the_loss_of_each_frame_alone(model, tiny_run):
    from neuralpuppet.data.frames import load_frames, to_tensor

    x, m = to_tensor(load_frames(tiny_run["frames"], canvas_size=model.canvas_size))
    x, m = x[:3], m[:3]
    v = fit_frames(model, x, m, fit_mode="none").vertices
    got = model.frame_losses(v, x, m)
    want = torch.stack([model.loss(v[i:i + 1], x[i:i + 1], m[i:i + 1], progress=1.0).total for i in range(3)])
    torch.testing.assert_close(got, want.detach(), rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(got.mean(), model.loss(v, x, m, progress=1.0).total.detach(), rtol=1e-5, atol=1e-4)


def test_search_recovers_a_limb_turned_far_from_the_fit(model):
    # the target: the puppet itself with the front arm turned 120 degrees about the shoulder;
    # from the rest pose, the search must find that turn (it is one of the candidate angles)
    tree = kinematic_tree(model.puppet)
    k = model.puppet.part_names.index("arm_r_upper")
    rest = model.rest_pose()
    moving = torch.as_tensor(tree.moves[k])
    truth = rotate_about(rest, moving, rest[:, tree.pivot[k]], np.deg2rad(120.0))
    with torch.no_grad():
        out = model.renderer(truth, model.canvas_size, background=model.background)
    x, m = out.rgb, out.mask
    before = model.frame_losses(rest, x, m)
    v, cost = limb_search(model, rest, x, m)
    assert float(cost[0]) <= float(before[0])
    err = (v - truth).norm(dim=-1)[0] * model.canvas_size  # px
    assert float(err[moving].max()) < 0.5, float(err[moving].max())
    assert float(err.mean()) < 0.2


def test_fit_with_search_never_raises_the_loss(model, tiny_run):
    from neuralpuppet.data.frames import load_frames, to_tensor

    x, m = to_tensor(load_frames(tiny_run["frames"], canvas_size=model.canvas_size))
    x, m = x[:4], m[:4]
    net = fit_frames(model, x, m, fit_mode="none").vertices
    found = fit_frames(model, x, m, fit_steps=0, fit_mode="search").vertices
    assert found.shape == net.shape
    assert bool((model.frame_losses(found, x, m) <= model.frame_losses(net, x, m) + 1e-4).all())
    from neuralpuppet.deform.search import search_and_fit

    both = search_and_fit(model, net, x, m, fit_steps=0, rigid_start=True)
    assert bool((model.frame_losses(both, x, m) <= model.frame_losses(net, x, m) + 1e-4).all())
    refined = fit_frames(model, x, m, fit_steps=5, fit_mode="search").vertices
    assert torch.isfinite(refined).all()
    assert all(p.requires_grad for p in model.network.parameters())  # left as it was


def test_rigidify_returns_the_nearest_rigid_pose_of_each_part(model):
    rest = model.rest_pose()
    part = torch.as_tensor(model.puppet.vertex_part)
    g = torch.Generator().manual_seed(1)
    posed = rest.clone()
    for k in range(len(model.puppet.part_names)):  # a different rigid motion per part
        sel = part == k
        th = float(torch.rand((), generator=g)) * 2 - 1
        posed = rotate_about(posed, sel, rest[:, sel].mean(1), th) + 0.0
        posed[:, sel] += 0.05 * (torch.rand(2, generator=g) - 0.5)
    torch.testing.assert_close(rigidify(model, posed), posed, atol=1e-5, rtol=0)  # already rigid
    bent = posed + 0.01 * torch.randn(posed.shape, generator=g)
    fixed = rigidify(model, bent)
    e = arap_energy(model.arap, nmr_coordinates(fixed), reduction="sum")
    assert float(e) < 1e-8  # rigid within every part again
    assert float((fixed - posed).norm(dim=-1).mean()) < float((bent - posed).norm(dim=-1).mean())


def test_search_turns_the_whole_character(model):
    # a spin: the whole puppet turned by 90 degrees about the torso's centre
    tree = kinematic_tree(model.puppet)
    rest = model.rest_pose()
    part = torch.as_tensor(model.puppet.vertex_part)
    every = torch.ones(rest.shape[1], dtype=torch.bool)
    truth = rotate_about(rest, every, rest[:, part == tree.root].mean(1), np.deg2rad(90.0))
    with torch.no_grad():
        out = model.renderer(truth, model.canvas_size, background=model.background)
    v, cost = limb_search(model, rest, out.rgb, out.mask)
    err = (v - truth).norm(dim=-1)[0] * model.canvas_size
    assert float(err.max()) < 0.5, float(err.max())


def test_the_main_tree_moves_without_the_free_parts(free_hand_model):
    """A spin on planted feet: body and arm turned by 90 degrees and moved off their place, the
    free hand left where it was. Turning the whole character moves the hand too, and nothing
    shifts the body: the main tree is matched, shifted and turned on its own."""
    model = free_hand_model
    names = model.puppet.part_names
    tree = kinematic_tree(model.puppet)
    body, hand = names.index("body"), names.index("hand")
    main = torch.as_tensor(tree.moves[body])
    assert not bool(main[torch.as_tensor(tree.moves[hand])].any())
    rest = model.rest_pose()
    part = torch.as_tensor(model.puppet.vertex_part)
    truth = rotate_about(rest, main, rest[:, part == body].mean(1), np.deg2rad(90.0))
    truth[:, main] += torch.tensor([-5.0, 4.0]) / 64
    with torch.no_grad():
        out = model.renderer(truth, model.canvas_size, background=model.background)
    v, cost = limb_search(model, rest, out.rgb, out.mask)
    err = (v - truth).norm(dim=-1)[0] * model.canvas_size
    assert float(err.max()) < 0.75, float(err.max())


def test_free_parts_are_roots_and_the_search_moves_them(free_hand_model):
    model = free_hand_model
    names = model.puppet.part_names
    tree = kinematic_tree(model.puppet)
    assert names[tree.root] == "body" and [names[k] for k in tree.free] == ["hand"]
    assert [names[k] for k in tree.limbs] == ["arm"] and sorted(tree.order) == [0, 1, 2]
    rest = model.rest_pose()
    hand = torch.as_tensor(tree.moves[names.index("hand")])
    truth = rest.clone()
    d = 12.0 / np.sqrt(2)
    truth[:, hand] += torch.tensor([-d, d]) / 128  # thrown to the lower left, off the arm (a candidate shift)
    with torch.no_grad():
        out = model.renderer(truth, model.canvas_size, background=model.background)
    before = model.frame_losses(rest, out.rgb, out.mask)
    v, cost = limb_search(model, rest, out.rgb, out.mask)
    err = (v - truth).norm(dim=-1)[0] * model.canvas_size
    assert float(err[hand].max()) < 0.5, float(err[hand].max())
    assert float(cost[0]) < 0.02 * float(before[0])
    # thrown far beyond the grid of shifts (40 px at 128) and turned: the template match finds it
    far = rotate_about(rest, hand, rest[:, hand].mean(1), np.deg2rad(90.0))
    far[:, hand] += torch.tensor([-10.0, 40.0]) / 128
    with torch.no_grad():
        out = model.renderer(far, model.canvas_size, background=model.background)
    before = model.frame_losses(rest, out.rgb, out.mask)
    v, cost = limb_search(model, rest, out.rgb, out.mask)
    err = (v[:, hand].mean(1) - far[:, hand].mean(1)).norm() * model.canvas_size  # a flat square: turns look alike
    assert float(err) < 0.75, float(err)
    assert float(cost[0]) < 0.05 * float(before[0])
