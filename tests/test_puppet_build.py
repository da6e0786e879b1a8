"""puppet.build: geometry of the packed mesh, joints, atlas/UVs, inpainting, save/load, speed."""

from __future__ import annotations

import json
import time
import warnings

import numpy as np
import pytest

from neuralpuppet.errors import InputError, PuppetError
from neuralpuppet.geometry.mesh import connected_components, mask_quality, signed_areas
from neuralpuppet.geometry.triangulate import triangle_available
from neuralpuppet.puppet import load_puppet, save_puppet
from neuralpuppet.puppet.build import BuildSettings, PuppetWarning, build_puppet_from_masks, read_joints_file
from neuralpuppet.puppet.examples import toy_character
from neuralpuppet.puppet.info import describe, part_masks


@pytest.fixture(scope="module")
def toy():
    return toy_character(128)


@pytest.fixture(scope="module")
def puppet(toy):
    ref, parts, _ = toy
    return build_puppet_from_masks(ref, parts)


def _part_mesh(p, k):
    sel = np.flatnonzero(p.vertex_part == k)
    remap = np.full(p.num_vertices, -1)
    remap[sel] = np.arange(len(sel))
    return p.vertices[sel], remap[p.faces[p.face_part == k]]


def test_geometry_per_part(toy, puppet):
    _, parts, _ = toy
    assert puppet.part_names == tuple(n for n, _ in parts)
    assert (signed_areas(puppet.vertices, puppet.faces) > 0).all()
    n, labels = connected_components(puppet.num_vertices, puppet.faces)
    assert n == len(parts)  # each part is exactly one connected component
    for k, (_, mask) in enumerate(parts):
        v, f = _part_mesh(puppet, k)
        assert len(set(labels[puppet.vertex_part == k])) == 1
        q = mask_quality(v, f, mask)
        assert q["min_angle_deg"] >= 20.0
        assert q["coverage"] >= 0.98
        assert q["outside_max_px"] <= 1.0
        assert q["overlap"] < 1e-9
    assert 150 <= puppet.num_vertices <= 1000  # "a few hundred" for a 128 px character


def test_joints_are_vertex_pairs_at_overlap_centroids(toy, puppet):
    _, parts, _ = toy
    masks = [m for _, m in parts]
    overlapping = {(a, b) for a in range(len(masks)) for b in range(a + 1, len(masks)) if (masks[a] & masks[b]).sum() >= 2}
    got = set()
    for p, q in puppet.joints:
        a, b = puppet.vertex_part[p], puppet.vertex_part[q]
        assert a != b
        assert np.array_equal(puppet.vertices[p], puppet.vertices[q])  # identical at rest
        assert p in puppet.faces and q in puppet.faces  # real mesh vertices
        ys, xs = np.nonzero(masks[a] & masks[b])
        centroid = np.array([xs.mean() + 0.5, ys.mean() + 0.5])
        assert np.hypot(*(puppet.vertices[p] - centroid)) <= 1.0
        got.add((min(a, b), max(a, b)))
    # a tree over the overlapping parts (one fewer joint than parts), the rest suggested
    suggested = {tuple(sorted(puppet.part_names.index(n) for n in j["parts"])) for j in puppet.meta["suggested_joints"]}
    assert got <= overlapping and got | suggested == overlapping and not got & suggested
    assert len(got) == len({k for pair in overlapping for k in pair}) - 1


def test_atlas_and_uvs(toy, puppet):
    ref, parts, _ = toy
    Ha, Wa = puppet.atlas.shape[:2]
    assert (puppet.uvs >= 0).all() and (puppet.uvs <= 1).all()
    # the masks come back exactly from the atlas alpha
    masks = part_masks(puppet)
    for k, (_, m) in enumerate(parts):
        assert np.array_equal(masks[k], m)
    # a vertex's UV looks up the same colour as the reference at visible pixels
    front = np.zeros(ref.shape[:2], bool)
    vis = []
    for k in reversed(range(len(parts))):
        vis.insert(0, parts[k][1] & ~front)
        front |= parts[k][1]
    checked = 0
    for i, (x, y) in enumerate(puppet.vertices):
        k = puppet.vertex_part[i]
        r, c = int(y), int(x)
        if not (0 <= r < 128 and 0 <= c < 128) or not vis[k][max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2].all():
            continue
        u, v = puppet.uvs[i]
        ar, ac = int(v * Ha), int(u * Wa)  # texel containing the UV (pixel-centre convention)
        assert np.array_equal(puppet.atlas[ar, ac, :3], ref[r, c, :3])
        assert puppet.atlas[ar, ac, 3] == 255
        checked += 1
    assert checked > 50


def test_atlas_padding_never_bleeds(toy, puppet):
    _, parts, textures = toy
    for t in puppet.meta["atlas_tiles"]:
        tile = puppet.atlas[t["ay"] : t["ay"] + t["height"], t["ax"] : t["ax"] + t["width"]]
        k = t["part"]
        own = {tuple(c) for c in textures[k][parts[k][1], :3]}
        colours = {tuple(c) for c in tile[..., :3].reshape(-1, 3)}
        # the tile's padding only repeats colours of the part itself (its inpainted texture
        # is smooth, so allow colours that are not in the reference when hidden areas exist)
        border = np.concatenate([tile[0, :, :3], tile[-1, :, :3], tile[:, 0, :3], tile[:, -1, :3]])
        assert all(tuple(c) in colours for c in border)
        assert len(own & colours) > 0
        assert (tile[..., 3][tile[..., 3] > 0] == 255).all()  # alpha is the mask


def test_inpainting_uses_the_parts_own_colours():
    H = W = 48
    back = np.zeros((H, W), bool)
    back[10:38, 6:42] = True
    front = np.zeros((H, W), bool)
    front[18:30, 18:30] = True  # hides the middle of the back part
    ref = np.zeros((H, W, 4), np.uint8)
    ref[back] = (220, 30, 30, 255)
    ref[front] = (20, 40, 230, 255)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # overlapping parts: no warning expected
        p = build_puppet_from_masks(ref, [("back", back), ("front", front)])
    masks = part_masks(p)
    tiles = p.meta["atlas_tiles"]
    t = tiles[0]
    tile = p.atlas[t["ay"] : t["ay"] + t["height"], t["ax"] : t["ax"] + t["width"]].astype(int)
    hidden = (back & front)[t["y0"] : t["y0"] + t["height"], t["x0"] : t["x0"] + t["width"]]
    colours = tile[hidden][:, :3]
    assert np.abs(colours - [220, 30, 30]).max() <= 2  # red like the back part, not blue
    assert masks[0].sum() == back.sum()


def _label_map_source(ref, parts):
    from neuralpuppet.puppet.sources import PartLayer, PartSource

    return PartSource("labelmap", "", ref, [PartLayer(n, m, None, f"label {k + 1}") for k, (n, m) in enumerate(parts)],
                      modal=True)


def _body_and_hand(H=128):
    """A square body with a disc-shaped hand drawn over its right edge, as a label map shows
    them: the body's visible mask has a hand-shaped bite."""
    yy, xx = np.mgrid[:H, :H]
    square = (yy >= 30) & (yy < 90) & (xx >= 30) & (xx < 90)
    disc = (yy - 60) ** 2 + (xx - 88) ** 2 <= 14 ** 2
    ref = np.zeros((H, H, 4), np.uint8)
    ref[square] = (30, 40, 90, 255)
    ref[disc] = (220, 30, 30, 255)
    return ref, square, disc


def test_label_map_parts_continue_under_the_parts_in_front():
    from neuralpuppet.puppet.build import build_puppet

    ref, square, disc = _body_and_hand()
    src = _label_map_source(ref, [("body", square & ~disc), ("hand", disc)])
    # the reach is in canvas pixels: this 72 px character fills the 128 px canvas, so 16 canvas px
    # are 10 of its pixels, less than the 14 px deep bite
    assert 0 < build_puppet(src).meta["completed_under_px"]["body"] < int((square & disc).sum()) - 20
    p = build_puppet(src, BuildSettings(complete_max_px=40.0))
    masks = part_masks(p)
    # the body's bite is filled where it lies under the hand, and nowhere over the background
    assert masks[0][square & disc].mean() > 0.97
    assert not (masks[0] & ~(square | disc)).any()
    assert not (masks[0] & disc)[:, 93:].any()  # beyond the body's hull only the 3 px grow_under rim
    assert p.meta["completed_under_px"]["body"] == pytest.approx(int((square & disc).sum()), abs=10)
    # its texture there is the body's own colour, not the hand's
    t = p.meta["atlas_tiles"][0]
    tile = p.atlas[t["ay"]: t["ay"] + t["height"], t["ax"]: t["ax"] + t["width"]].astype(int)
    hidden = (square & disc)[t["y0"]: t["y0"] + t["height"], t["x0"]: t["x0"] + t["width"]]
    assert np.abs(tile[hidden][:, :3] - [30, 40, 90]).max() <= 2
    # so the hinge sits at the centroid of the whole overlap (the bite and the 3 px rim), inside the
    # body, not on its outline as with the rim alone
    ys, xs = np.nonzero(masks[0] & disc)
    (a, b), = np.asarray(p.joints)
    assert np.allclose(p.vertices[a], [xs.mean() + 0.5, ys.mean() + 0.5], atol=1.0)
    assert p.vertices[a][0] < 86
    # the label map as it is, when asked (the paper's masks)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the thin rim's centroid lies outside it: moved, with a warning
        q = build_puppet(src, BuildSettings(complete_under=False))
    rim = int(part_masks(q)[0].sum()) - int((square & ~disc).sum())
    assert 0 < rim < 0.6 * (square & disc).sum()  # the 3 px grow_under rim only
    assert q.meta["completed_under_px"] == {}


def test_a_part_continues_only_under_the_parts_hung_from_it():
    from neuralpuppet.puppet.build import build_puppet, hung_in_front, kinematic_parents

    ref, square, disc = _body_and_hand()
    yy, xx = np.mgrid[:128, :128]
    arm = (yy >= 50) & (yy < 66) & (xx >= 8) & (xx < 44)  # drawn behind the body, its end under it
    ref[arm & ~square] = (200, 200, 200, 255)
    parts = [("arm", arm & ~square), ("body", square & ~disc), ("hand", disc)]  # back to front
    tree = kinematic_parents([(0, 1, None, 40), (1, 2, None, 300)], [m for _, m in parts])
    assert {k: u for k, (u, _) in tree.items()} == {0: 1, 2: 1}  # the body, overlapping both, is the root
    assert hung_in_front(tree, 3) == [set(), {2}, set()]  # the hand hangs from it in front, the arm behind
    p = build_puppet(_label_map_source(ref, parts), BuildSettings(complete_max_px=40.0))
    assert set(p.meta["completed_under_px"]) == {"body"}  # the arm keeps the label map's outline
    masks = part_masks(p)
    assert not masks[0][:, 33:].any()  # at most the 3 px rim under the body
    assert masks[1][square & disc].mean() > 0.97


def test_completion_reach_islands_and_pieces():
    from scipy import ndimage

    from neuralpuppet.puppet.build import complete_under_front

    H = 96
    yy, xx = np.mgrid[:H, :H]
    # a C-shaped back part whose hull covers a front part it does not touch, and a bite
    back = (yy >= 10) & (yy < 80) & (xx >= 10) & (xx < 80) & ~((yy >= 25) & (yy < 65) & (xx >= 25))
    island = (yy >= 35) & (yy < 55) & (xx >= 40) & (xx < 60)  # inside the C's hull, apart from it
    bite = (yy >= 0) & (yy < 20) & (xx >= 40) & (xx < 50)  # over the C's top edge
    front = island | bite
    out, added = complete_under_front([back & ~front, front], reach_px=50)
    assert out[0][bite & back].all()  # the bite is filled (inside the hull, reached from the part)
    assert not out[0][island].any()  # the island is not: the part does not reach it
    assert not (out[0] & ~(back | front)).any()  # never over the background
    assert np.array_equal(out[1], front) and added[1] == 0  # the front-most part has nothing in front
    short, _ = complete_under_front([back & ~front, front], reach_px=3)
    filled = short[0] & bite & back
    assert 0 < filled.sum() < (bite & back).sum()  # at most 3 px in
    steps = ndimage.distance_transform_cdt(~(back & ~front), metric="taxicab")  # steps from the visible part
    assert (steps[filled] <= 3).all() and (steps[bite & back] <= 3).sum() == filled.sum()
    # a part in two pieces is completed piece by piece: the pieces stay apart
    left = (yy >= 30) & (yy < 60) & (xx >= 5) & (xx < 25)
    right = (yy >= 30) & (yy < 60) & (xx >= 70) & (xx < 90)
    over = (yy >= 35) & (yy < 55) & (xx >= 20) & (xx < 75)
    two, _ = complete_under_front([(left | right) & ~over, over], reach_px=50)
    assert not two[0][:, 30:65].any()


def test_layered_textures_are_used(toy):
    ref, parts, textures = toy
    p = build_puppet_from_masks(ref, parts, textures=textures)
    k = p.part_names.index("torso")
    t = p.meta["atlas_tiles"][k]
    tile = p.atlas[t["ay"] : t["ay"] + t["height"], t["ax"] : t["ax"] + t["width"]]
    crop = textures[k][max(t["y0"], 0) : t["y0"] + t["height"], max(t["x0"], 0) : t["x0"] + t["width"]]
    m = crop[..., 3] > 0
    sub = tile[max(-t["y0"], 0) :, max(-t["x0"], 0) :][: crop.shape[0], : crop.shape[1]]
    assert np.array_equal(sub[m], crop[m])  # hidden torso texture comes from the layer


def test_save_load_round_trip(tmp_path, puppet):
    save_puppet(puppet, tmp_path / "p")
    q = load_puppet(tmp_path / "p")
    assert q.content_hash() == puppet.content_hash()
    for name in ("vertices", "faces", "uvs", "vertex_part", "joints", "atlas", "reference"):
        assert np.array_equal(getattr(q, name), getattr(puppet, name)), name
    assert q.meta == json.loads(json.dumps(puppet.meta))
    assert describe(q)["coverage"] >= 0.98


def test_subdivision(toy, puppet):
    ref, parts, _ = toy
    p2 = build_puppet_from_masks(ref, parts, BuildSettings(subdivide=1))
    assert p2.num_faces == 4 * puppet.num_faces
    assert np.isclose(p2.meta["quality"]["min_angle_deg"], puppet.meta["quality"]["min_angle_deg"])
    assert np.array_equal(p2.vertices[p2.joints[:, 0]], puppet.vertices[puppet.joints[:, 0]])
    assert connected_components(p2.num_vertices, p2.faces)[0] == len(parts)


def test_target_vertices(toy):
    ref, parts, _ = toy
    p = build_puppet_from_masks(ref, parts, BuildSettings(target_vertices=1500))
    assert 1100 <= p.num_vertices <= 1900


def test_build_time_128px_8_parts(toy):
    ref, parts, _ = toy
    build_puppet_from_masks(ref, parts)  # warm-up (imports, caches)
    t = time.perf_counter()
    build_puppet_from_masks(ref, parts)
    dt = time.perf_counter() - t
    print(f"build 128x128, 8 parts: {dt:.3f} s")
    assert dt < 2.0


@pytest.mark.skipif(not triangle_available(), reason="triangle not installed")
def test_triangle_backend(toy):
    ref, parts, _ = toy
    p = build_puppet_from_masks(ref, parts, BuildSettings(triangulator="triangle"))
    assert p.meta["triangulator"] == "triangle"
    assert p.meta["quality"]["min_angle_deg"] >= 20
    assert connected_components(p.num_vertices, p.faces)[0] == len(parts)
    assert all(q["coverage"] >= 0.98 for q in p.meta["quality"]["parts"])


# ---- warnings and bad input ------------------------------------------------------------------


def _rect(H, W, y0, y1, x0, x1):
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


REF = np.full((40, 40, 4), 255, np.uint8)


def test_part_without_overlap_is_a_warning():
    parts = [("a", _rect(40, 40, 2, 20, 2, 20)), ("b", _rect(40, 40, 10, 30, 15, 35)), ("lonely", _rect(40, 40, 32, 38, 2, 10))]
    with pytest.warns(PuppetWarning, match="'lonely' overlaps no other part"):
        p = build_puppet_from_masks(REF, parts)
    assert len(p.joints) == 1
    assert any("lonely" in w for w in p.meta["warnings"])


def test_specks_dropped_with_warning():
    m = _rect(40, 40, 5, 30, 5, 30)
    m[36, 36] = True
    with pytest.warns(PuppetWarning, match="speck"):
        p = build_puppet_from_masks(REF, [("body", m)])
    assert p.meta["quality"]["parts"][0]["coverage"] >= 0.98


def test_part_in_two_pieces_moves_as_one():
    """Two eyes on one layer: one part, one mesh a piece, tied together by ARAP."""
    import torch

    from neuralpuppet.deform.arap import ArapTerms, arap_energy, tie_edges

    m = _rect(40, 40, 2, 15, 2, 15) | _rect(40, 40, 25, 38, 25, 38)
    with pytest.warns(PuppetWarning, match="'eyes' is in 2 separate pieces.*move as one part"):
        p = build_puppet_from_masks(REF, [("eyes", m)], BuildSettings(target_edge_px=4.0))
    assert (p.vertex_part == 0).all()
    n, comp = connected_components(p.num_vertices, p.faces)
    assert n == 2
    ties = tie_edges(p.vertices, p.faces, p.vertex_part)
    assert len(ties) == 3 and all(comp[a] != comp[b] for a, b in ties)
    tied = ArapTerms.from_mesh(p.vertices, p.faces, vertex_part=p.vertex_part, dtype=torch.float64)
    free = ArapTerms.from_mesh(p.vertices, p.faces, dtype=torch.float64)
    v = torch.as_tensor(p.vertices)[None].clone()
    apart = v.clone()
    apart[0, torch.as_tensor(comp == comp[0])] += torch.tensor([6.0, -4.0])  # one piece moves away from the other
    th = 0.4
    R = torch.tensor([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]], dtype=torch.float64)
    turned = v @ R.T + 3.0  # the whole part turned and moved rigidly
    assert float(arap_energy(free, apart)) < 1e-9  # untied, the pieces drift apart for free
    assert float(arap_energy(tied, apart)) > 0.1  # tied: moving one piece away costs energy
    assert float(arap_energy(tied, turned)) < 1e-9


def test_joints_form_a_tree_and_other_overlaps_are_suggested():
    # a torso, two arms that hang over a leg: every overlap would glue the arm to the leg
    torso = _rect(40, 40, 10, 30, 14, 26)
    arm = _rect(40, 40, 12, 34, 24, 30)  # overlaps the torso and the leg
    leg = _rect(40, 40, 28, 39, 20, 28)  # overlaps the torso and the arm
    parts = [("leg", leg), ("torso", torso), ("arm", arm)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tree = build_puppet_from_masks(REF, parts, BuildSettings(target_edge_px=4.0))
        every = build_puppet_from_masks(REF, parts, BuildSettings(target_edge_px=4.0, joint_rule="overlaps"))
    pairs = lambda p: sorted(tuple(sorted(p.part_names[p.vertex_part[i]] for i in j)) for j in p.joints)
    assert pairs(tree) == [("arm", "torso"), ("leg", "torso")]
    assert [j["parts"] for j in tree.meta["suggested_joints"]] == [["leg", "arm"]]
    assert pairs(every) == [("arm", "leg"), ("arm", "torso"), ("leg", "torso")]
    assert every.meta["suggested_joints"] == []


def test_mesh_density_follows_the_training_canvas():
    """The same drawing at 1x and 3x the resolution gets about the same mesh by default."""
    def puppet(scale, **kw):
        H = 40 * scale
        ref = np.full((H, H, 4), 255, np.uint8)
        body = _rect(H, H, 4 * scale, 36 * scale, 8 * scale, 30 * scale)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return build_puppet_from_masks(ref, [("body", body)], BuildSettings(canvas_size=64, **kw))
    small, big = puppet(1), puppet(3)
    assert 0.6 < big.num_vertices / small.num_vertices < 1.5
    # an edge length in reference pixels gives the finer drawing many times the vertices
    assert puppet(3, target_edge_px=3.0).num_vertices > 5 * puppet(1, target_edge_px=3.0).num_vertices
    assert big.meta["target_edge_px"] == pytest.approx(3 * small.meta["target_edge_px"], rel=0.02)
    # in canvas pixels the edge is the asked 8: the 32 px box fills 90 % of the 64 px canvas
    assert small.meta["target_edge_px"] * small.meta["canvas_px_per_reference_px"] == pytest.approx(8.0)
    assert small.meta["canvas_px_per_reference_px"] == pytest.approx(0.9 * 64 / 32, rel=1e-6)  # rows 4..35


def test_empty_part_is_an_error():
    with pytest.raises(PuppetError, match="'ghost' is empty"):
        build_puppet_from_masks(REF, [("body", _rect(40, 40, 5, 30, 5, 30)), ("ghost", np.zeros((40, 40), bool))])


def test_mask_size_mismatch_and_duplicate_names():
    with pytest.raises(InputError, match="30x20 but the image is 40x40"):
        build_puppet_from_masks(REF, [("a", np.ones((20, 30), bool))])
    m = _rect(40, 40, 5, 30, 5, 30)
    with pytest.raises(InputError, match="used twice"):
        build_puppet_from_masks(REF, [("a", m), ("a", m)])
    with pytest.raises(InputError, match="--subdivide"):
        build_puppet_from_masks(REF, [("a", m)], BuildSettings(subdivide=9))


def test_joints_file_add_move_remove(tmp_path):
    parts = [("a", _rect(40, 40, 2, 22, 2, 22)), ("b", _rect(40, 40, 12, 32, 12, 32)), ("c", _rect(40, 40, 18, 38, 16, 38))]
    every = BuildSettings(joint_rule="overlaps")
    base = build_puppet_from_masks(REF, parts, every)
    assert len(base.joints) == 3
    # the tree rule makes two of the three overlaps hinges; the joints file edits either
    tree = build_puppet_from_masks(REF, parts)
    assert len(tree.joints) == 2 and len(tree.meta["suggested_joints"]) == 1
    f = tmp_path / "joints.json"
    f.write_text(json.dumps({"joints": [
        {"parts": ["a", "b"], "at": [14.5, 14.5]},
        {"parts": ["b", "c"], "remove": True},
    ]}))
    p = build_puppet_from_masks(REF, parts, every, joints=read_joints_file(f))
    pairs = {tuple(sorted((p.part_names[p.vertex_part[i]], p.part_names[p.vertex_part[j]]))): p.vertices[i] for i, j in p.joints}
    assert set(pairs) == {("a", "b"), ("a", "c")}
    assert np.allclose(pairs[("a", "b")], [14.5, 14.5])
    f.write_text(json.dumps({"auto": False, "joints": [{"parts": ["c", "a"], "at": [19.0, 20.0]}]}))
    with pytest.warns(PuppetWarning, match="'b' has no joint left"):
        p = build_puppet_from_masks(REF, parts, every, joints=read_joints_file(f))
    assert len(p.joints) == 1
    # with the tree rule: the suggested joint can be added, and removing it when not made is no error
    sugg = tree.meta["suggested_joints"][0]
    f.write_text(json.dumps({"joints": [{"parts": sugg["parts"], "at": sugg["at"]}]}))
    assert len(build_puppet_from_masks(REF, parts, joints=read_joints_file(f)).joints) == 3
    f.write_text(json.dumps({"joints": [{"parts": sugg["parts"], "remove": True}]}))
    assert len(build_puppet_from_masks(REF, parts, joints=read_joints_file(f)).joints) == 2


@pytest.mark.parametrize(
    "doc, match",
    [
        ({"joints": [{"parts": ["a", "zz"], "at": [5, 5]}]}, "no part named 'zz'"),
        ({"joints": [{"parts": ["a", "b"], "at": [39, 1]}]}, "outside part"),
        ({"joints": [{"parts": ["a", "c"], "remove": True}]}, "no joint between"),
        ({"joints": [{"parts": ["a", "b"], "pos": [5, 5]}]}, "unknown key 'pos'"),
        ({"joints": [{"parts": ["a"], "at": [5, 5]}]}, "two different part names"),
    ],
)
def test_joints_file_errors(tmp_path, doc, match):
    parts = [("a", _rect(40, 40, 2, 22, 2, 22)), ("b", _rect(40, 40, 12, 32, 12, 32)), ("c", _rect(40, 40, 34, 38, 34, 38))]
    f = tmp_path / "joints.json"
    f.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=match), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        build_puppet_from_masks(REF, parts, BuildSettings(joint_rule="overlaps"), joints=read_joints_file(f))


@pytest.mark.parametrize("reach", [0.0, -4.0, 200.0, float("nan")])
def test_completion_reach_out_of_range_is_a_clear_error(reach):
    with pytest.raises(InputError, match="--complete-max must lie in"):
        BuildSettings(complete_max_px=reach).validate()
