"""Look-alike parts (neuralpuppet.puppet.skeleton, neuralpuppet.deform.look_alike): which pairs are found, the traded pose as a
known rigid map, and a pair fitted the wrong way round put right where the limb search alone
cannot."""

import warnings

import cv2
import numpy as np
import pytest
import torch

from neuralpuppet.deform.search import rotate_about, search_and_fit
from neuralpuppet.deform.look_alike import trade_places
from neuralpuppet.puppet.skeleton import kinematic_tree, look_alike_pairs

pytestmark = pytest.mark.usefixtures("one_thread")

S = 64
HIP = (32.0, 27.0)  # both legs hang from one hip, as gbot's do seen side-on


def _bar(angle_deg: float) -> np.ndarray:
    """A 5 x 22 px leg hanging from HIP, turned ``angle_deg`` from straight down."""
    t = np.deg2rad(angle_deg)
    down, side = np.array([np.sin(t), np.cos(t)]), np.array([np.cos(t), -np.sin(t)])
    h = np.array(HIP) - 2.0 * down
    corners = [h - 2.5 * side, h + 2.5 * side, h + 2.5 * side + 22 * down, h - 2.5 * side + 22 * down]
    m = np.zeros((S, S), np.uint8)
    cv2.fillPoly(m, [np.round(np.array(corners) * 4).astype(np.int32)], 1, shift=2)
    return m.astype(bool)


def _legs_model(back=(150, 150, 170), front=(190, 190, 205)):
    """A body with two legs of one shape hung from one hip, 20 degrees either way; the legs are
    shaded alike unless told otherwise (gbot's far leg is the darker)."""
    from neuralpuppet.data.frames import CanvasTransform
    from neuralpuppet.deform.losses import LossWeights
    from neuralpuppet.deform.model import DeformConfig
    from neuralpuppet.deform.stage import build_model
    from neuralpuppet.puppet.build import BuildSettings, build_puppet_from_masks

    ref = np.zeros((S, S, 4), np.uint8)
    body = np.zeros((S, S), bool)
    body[8:30, 22:42] = True
    layers = [("leg_back", _bar(-20.0), back), ("body", body, (90, 60, 60)), ("leg_front", _bar(20.0), front)]
    for _, m, colour in layers:
        ref[m] = (*colour, 255)
    ref[12:16, 26:30, :3] = 255  # some texture inside the body
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        puppet = build_puppet_from_masks(ref, [(n, m) for n, m, _ in layers], BuildSettings(target_edge_px=4.0))
    return build_model(puppet, CanvasTransform(1.0, (0.0, 0.0), S), (S, S),
                       DeformConfig(canvas_size=S, latent_dim=8, encoder_base_channels=8, decoder_hidden=(32,)),
                       LossWeights(pyramid_levels=0))


@pytest.fixture(scope="module")
def legs_model():
    return _legs_model()


def test_look_alike_pairs_are_parts_drawn_alike(legs_model):
    P = legs_model.puppet
    pairs = look_alike_pairs(P)
    assert [(P.part_names[a], P.part_names[b]) for a, b, _ in pairs] == [("leg_back", "leg_front")]
    # the back leg (foot to the left) turned 40 degrees anticlockwise on screen lies on the front one
    assert abs(np.rad2deg(pairs[0][2]) + 40.0) <= 5.0
    # the same legs, one red and one blue: not a pair (each has its own look)
    other = _legs_model(back=(200, 40, 40), front=(40, 40, 200)).puppet
    assert look_alike_pairs(other) == []


def test_trade_places_is_the_other_parts_rigid_pose(legs_model):
    model = legs_model
    P = model.puppet
    tree = kinematic_tree(P)
    a, b = P.part_names.index("leg_back"), P.part_names.index("leg_front")
    vp = torch.as_tensor(P.vertex_part)
    rest = model.rest_pose()
    # a fit with each leg moved rigidly by a known map (and the body left as it is)
    v = rotate_about(rest, vp == a, rest[0, vp == a].mean(0)[None], np.deg2rad(10.0))
    v[:, vp == a] += torch.tensor([0.02, -0.01])
    v = rotate_about(v, vp == b, rest[0, vp == b].mean(0)[None], np.deg2rad(-35.0))
    v[:, vp == b] += torch.tensor([-0.03, 0.015])
    out = trade_places(model, v, a, b, tree)
    for k, other, turn in ((a, b, -35.0), (b, a, 10.0)):
        own = vp == k
        # k now sits where the other is fitted (centroids), in its own rest shape turned as the other is
        torch.testing.assert_close(out[0, own].mean(0), v[0, vp == other].mean(0), atol=1e-6, rtol=0)
        r = rest[0, own] - rest[0, own].mean(0)
        t = np.deg2rad(turn)
        want = out[0, own].mean(0) + torch.stack([np.cos(t) * r[:, 0] - np.sin(t) * r[:, 1],
                                                  np.sin(t) * r[:, 0] + np.cos(t) * r[:, 1]], -1)
        torch.testing.assert_close(out[0, own], want.to(out), atol=1e-5, rtol=0)
    torch.testing.assert_close(out[0, vp == P.part_names.index("body")], v[0, vp == P.part_names.index("body")])


def test_search_puts_legs_fitted_the_wrong_way_round_right(legs_model):
    # the frame: each leg turned 40 degrees about the hip onto the other's place (the legs have
    # passed through each other, as gbot's do in a stride); the fit: the rest pose, each leg on the
    # other's drawing. Turning a leg onto the other leg's place cannot lower the loss while the
    # other still covers it, so the limb search alone keeps them the wrong way round.
    model = legs_model
    P = model.puppet
    tree = kinematic_tree(P)
    a, b = P.part_names.index("leg_back"), P.part_names.index("leg_front")
    rest = model.rest_pose()
    truth = rotate_about(rest, torch.as_tensor(tree.moves[a]), rest[:, tree.pivot[a]], np.deg2rad(-40.0))
    truth = rotate_about(truth, torch.as_tensor(tree.moves[b]), truth[:, tree.pivot[b]], np.deg2rad(40.0))
    with torch.no_grad():
        out = model.renderer(truth, model.canvas_size, background=model.background)
    x, m = out.rgb, out.mask
    legs = torch.as_tensor(np.isin(P.vertex_part, [a, b]))

    def leg_error(v):
        return float(((v - truth).norm(dim=-1)[0] * S)[legs].mean())

    alone = search_and_fit(model, rest, x, m, fit_steps=10, look_alikes=False)
    traded = search_and_fit(model, rest, x, m, fit_steps=10)
    assert leg_error(alone) > 4.0, leg_error(alone)  # still the wrong way round
    assert leg_error(traded) < 1.0, leg_error(traded)
    assert float(model.frame_losses(traded, x, m)[0]) < float(model.frame_losses(alone, x, m)[0])


def test_a_part_and_the_part_hung_below_it_are_never_a_pair(tiny_model):

    P = tiny_model.puppet
    tree = kinematic_tree(P)

    def names(pairs):
        return {frozenset((P.part_names[a], P.part_names[b])) for a, b, _ in pairs}

    alike = names(look_alike_pairs(P))
    kept = names(look_alike_pairs(P, tree))
    assert frozenset(("arm_l_upper", "arm_l_lower")) in alike  # drawn alike ...
    assert frozenset(("arm_l_upper", "arm_l_lower")) not in kept  # ... but one hangs from the other
    assert frozenset(("leg_l", "leg_r")) in kept
    for a, b, _ in look_alike_pairs(P, tree):
        assert not tree.moves[a][P.vertex_part == b].any() and not tree.moves[b][P.vertex_part == a].any()


def test_the_models_pairs_follow_its_joints(tiny_run):
    # found once per model, and found again when the frames release a joint: the forearm let go
    # of the upper arm no longer hangs from it, so the two may trade places
    from neuralpuppet.deform.stage import load_deformation_model

    model = load_deformation_model(tiny_run["dir"])
    P = model.puppet

    def names(pairs):
        return {frozenset((P.part_names[a], P.part_names[b])) for a, b, _ in pairs}

    assert model.look_alike_pairs() == look_alike_pairs(P, model.kinematic_tree())
    assert model.look_alike_pairs() is model.look_alike_pairs()  # cached
    elbow = frozenset(("arm_l_upper", "arm_l_lower"))
    assert elbow not in names(model.look_alike_pairs())
    joint = next(j for j, (p, q) in enumerate(P.joints)
                 if frozenset((P.part_names[P.vertex_part[p]], P.part_names[P.vertex_part[q]])) == elbow)
    model.release((joint,))
    assert elbow in names(model.look_alike_pairs())
    assert model.look_alike_pairs() == look_alike_pairs(P, model.kinematic_tree())
