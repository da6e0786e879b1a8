"""The correspondence protocol (neuralpuppet.eval.correspondence) on hand-worked cases, and the
whole ground-truth path (truth -> track sets -> template location -> carried points) against a
character's exact rig."""

import numpy as np
import pytest

from neuralpuppet.errors import InputError
from neuralpuppet.eval import correspondence as C

NAN = np.nan


@pytest.fixture
def tracks():
    # 2 frames, 4 points; the template is where each point is in the reference
    xy = np.array([[[1, 0], [10, 2], [0, 10], [20, 20]],
                   [[5, 5], [12, 0], [3, 10], [NAN, NAN]]], float)
    vis = np.array([[True, True, False, True], [True, False, True, False]])
    tmpl = np.array([[0, 0], [10, 0], [0, 10], [20, 20]], float)
    return C.TrackSet(("p0", "p1", "p2", "p3"), xy, vis, tmpl, np.array([0, 0, 1, 1]), "hand")


def test_reference_pck_by_hand(tracks):
    sets = C.reference_sets(tracks)
    assert [s.index.tolist() for s in sets] == [[0, 1, 3], [0, 2]]
    # the point stays put: errors 1, 2, 0 in frame 0 and sqrt(50), 3 in frame 1
    r = C.reference_pck(sets, lambda s: s.template, L=40.0)
    # alpha 0.1 -> 4 px: frame 0 3/3, frame 1 1/2;  0.05 -> 2 px: 3/3, 0/2;  0.025 -> 1 px: 2/3, 0/2
    assert r["pck@0.1"] == pytest.approx((1 + 0.5) / 2) and r["pooled_pck@0.1"] == pytest.approx(4 / 5)
    assert r["pck@0.05"] == pytest.approx(0.5) and r["pooled_pck@0.05"] == pytest.approx(3 / 5)
    assert r["pck@0.025"] == pytest.approx((2 / 3) / 2) and r["pooled_pck@0.025"] == pytest.approx(2 / 5)
    assert r["mean_error_px"] == pytest.approx((1 + 2 + 0 + np.sqrt(50) + 3) / 5)
    assert r["mean_error_pct"] == pytest.approx(100 * r["mean_error_px"] / 40)
    assert r["points"] == 5 and r["groups"] == 2
    # each frame's own figures, which average to the table's
    assert r["per_frame"] == [{"frame": 0, "pck@0.1": 1.0, "pck@0.05": 1.0, "pck@0.025": pytest.approx(2 / 3)},
                              {"frame": 1, "pck@0.1": 0.5, "pck@0.05": 0.0, "pck@0.025": 0.0}]


def test_pair_pck_by_hand_and_nan_counts_wrong(tracks):
    pairs = C.pair_sets(tracks, [(0, 1), (1, 0)])
    assert [p.index.tolist() for p in pairs] == [[0], [0]]  # only p0 is visible in both
    shift = lambda a, b, p: p + np.array([4.0, 5.0])  # (1, 0) -> (5, 5) exact; (5, 5) -> (9, 10), 12.8 px off
    r = C.pair_pck(pairs, shift, L=40.0)
    assert r["pck@0.1"] == pytest.approx(0.5) and r["mean_error_px"] == pytest.approx((0 + np.hypot(8, 10)) / 2)
    lost = C.pair_pck(pairs, lambda a, b, p: np.full_like(p, np.nan), L=40.0)
    assert lost["pck@0.1"] == 0.0 and lost["uncarried"] == 2 and lost["mean_error_px"] is None


def test_no_template_no_reference_figure_and_empty_sets(tracks):
    no_t = C.TrackSet(tracks.names, tracks.xy, tracks.visible, None, tracks.parts)
    assert C.reference_sets(no_t) == []
    empty = C.score([np.zeros(0)], 10.0)
    assert empty["pck@0.05"] is None and empty["points"] == 0
    with pytest.raises(InputError):
        C.TrackSet(("a",), np.zeros((1, 2, 2)), np.zeros((1, 2), bool), None, np.zeros(2))


def test_select_pairs_and_lengths():
    assert C.select_pairs(3) == [(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)]
    p = C.select_pairs(10, limit=7, seed=4)
    assert len(p) == 7 == len(set(p)) and all(a != b for a, b in p) and p == C.select_pairs(10, limit=7, seed=4)
    masks = np.zeros((2, 20, 20), np.uint8)
    masks[0, 2:5, 3:9] = 255
    masks[1, 10:18, 4:6] = 255  # union box rows 2..17 (16), cols 3..8 (6)
    assert C.character_box_side(masks) == 16.0
    with pytest.raises(InputError):
        C.character_box_side(np.zeros((1, 4, 4), np.uint8))


def test_locate_template_uses_the_points_part():
    from neuralpuppet.eval.evaluate import locate_template

    # two overlapping squares (parts 0 and 1); part 1 is on top where they overlap
    v = np.array([[0, 0], [10, 0], [10, 10], [0, 10], [5, 0], [15, 0], [15, 10], [5, 10]], float)
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    fp = np.array([0, 0, 1, 1])
    pts = np.array([[7.0, 5.0], [7.0, 5.0], [7.0, 5.0]])
    face, bary = locate_template(v, f, fp, pts, np.array([0, 1, -1]))
    assert fp[face].tolist() == [0, 1, 1]  # known part: its own triangles; unknown: the top-most
    for k in range(3):
        np.testing.assert_allclose(bary[k] @ v[f[face[k]]], pts[k])


def test_truth_track_sets_through_the_rig_are_exact(tiny_run):
    """Template points of a synth character, located on the puppet's rest mesh and carried by the
    puppet's vertices moved with the true part maps, land exactly on the rig's own answer, from
    the reference and between two different frames."""
    from neuralpuppet.data.split import read_manifest
    from neuralpuppet.data.truth import load_truth
    from neuralpuppet.geometry.locate import correspond
    from neuralpuppet.deform.stage import load_deformation_model
    from neuralpuppet.eval.evaluate import locate_template, truth_track_sets
    from neuralpuppet.eval.template import gt_vertices
    from neuralpuppet.geometry.locate import carry_points

    model = load_deformation_model(tiny_run["dir"])
    manifest = read_manifest(tiny_run["dir"])
    truth = load_truth(tiny_run["frames"].parent)
    names = [manifest.names[i] for i in manifest.test]
    sets, notes = truth_track_sets(truth, manifest, model.puppet, names, [], count=120)
    assert [n.split(" ")[0] for n, _ in sets] == ["template", "named"]
    ts = sets[0][1]
    assert ts.has_template and (ts.parts >= 0).all()
    gt = truth.rig
    ids = [gt.index(n) for n in names]
    S = model.canvas_size
    rest = model.rest_pose(1)[0].numpy().astype(np.float64) * S
    true_v = gt_vertices(model.puppet.vertices, model.puppet.vertex_part, gt.affines[ids], manifest.transform)
    face, bary = locate_template(rest, model.puppet.faces, model.puppet.face_part, ts.template, ts.parts)
    r = C.reference_pck(C.reference_sets(ts), lambda s: carry_points(face[s.index], bary[s.index],
                                                                     model.puppet.faces, true_v[s.frame]), L=S)
    assert r["points"] > 100 and r["mean_error_px"] < 1e-6 and r["pck@0.025"] == 1.0
    # the point staying put is far worse on the same points
    still = C.reference_pck(C.reference_sets(ts), lambda s: s.template, L=S)
    assert still["mean_error_px"] > 0.5
    # between frames: located on A's true mesh (top-most triangle), carried to B's
    pairs = C.pair_sets(ts, C.select_pairs(len(names), 6))
    p = C.pair_pck(pairs, lambda a, b, q: correspond(true_v[a], true_v[b], model.puppet.faces,
                                                     model.puppet.face_part, q), L=S)
    assert p["pooled_pck@0.05"] > 0.97 and p["pck@0.1"] > 0.99


def test_points_just_outside_the_fitted_mesh_are_carried_by_the_nearest_triangle():
    """A point within ``snap`` of A's mesh is carried by its nearest triangle's affine map (so a
    known affine motion carries it exactly); farther out, or with no snap, it is not carried."""
    from neuralpuppet.geometry.locate import correspond

    va = np.array([[10.0, 10.0], [30.0, 10.0], [10.0, 30.0], [30.0, 30.0]])
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    M, t = np.array([[0.8, -0.6], [0.6, 0.8]]) * 1.2, np.array([5.0, -3.0])
    vb = va @ M.T + t
    pts = np.array([[20.0, 20.0],   # inside
                    [31.5, 20.0],   # 1.5 outside the right edge
                    [20.0, 8.2],    # 1.8 above the top edge
                    [36.0, 20.0]])  # 6 outside
    strict = correspond(va, vb, faces, np.zeros(2, np.int64), pts)
    assert np.allclose(strict[0], pts[0] @ M.T + t) and np.isnan(strict[1:]).all()
    snapped = correspond(va, vb, faces, np.zeros(2, np.int64), pts, snap=2.0)
    assert np.allclose(snapped[:3], pts[:3] @ M.T + t) and np.isnan(snapped[3]).all()
    assert np.isnan(correspond(va, vb, faces, np.zeros(2, np.int64), pts, snap=1.6)[2]).all()
