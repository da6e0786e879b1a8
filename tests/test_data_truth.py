"""Ground truth for any character (neuralpuppet.data.truth): point tracks, COCO keypoints, the
gbot-style mesh rig and the brawler-style cut-out rig, against hand-worked cases and against
the real characters' own fields."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from neuralpuppet.cli import main
from neuralpuppet.data.split import select_frames
from neuralpuppet.data.truth import (TRACKS_FORMAT, UnknownTruthFormat, label_at, load_truth, match_parts,
                                     rig_tracks, template_points)
from neuralpuppet.errors import InputError

FIXTURES = Path(__file__).parent / "fixtures"


def _write(path: Path, doc) -> Path:
    path.write_text(json.dumps(doc))
    return path


# ---- point tracks ------------------------------------------------------------------------------
def test_point_tracks_read_by_hand(tmp_path):
    doc = {"format": TRACKS_FORMAT, "version": 1, "points": ["nose", {"name": "hand", "part": "arm"}],
           "frames": {"a.png": {"nose": [10.5, 20.0], "hand": [3, 4, 0]}, "b.png": {"nose": None},
                      "c.png": {"hand": [7.25, 1.0]}}}
    t = load_truth(_write(tmp_path / "tracks.json", doc)).tracks
    assert t.names == ("nose", "hand") and t.parts == (None, "arm") and t.frames == ("a.png", "b.png", "c.png")
    np.testing.assert_array_equal(t.xy[0], [[10.5, 20.0], [3, 4]])
    np.testing.assert_array_equal(t.visible, [[True, False], [False, False], [False, True]])
    assert np.isnan(t.xy[1]).all() and np.isnan(t.xy[2, 0]).all()
    # positions come back for any order of frame names; unknown frames are all missing
    xy, vis = t.for_frames(["c.png", "zzz.png"])
    np.testing.assert_array_equal(xy[0, 1], [7.25, 1.0])
    assert not vis[1].any() and np.isnan(xy[1]).all()
    # the JSON it writes reads back the same
    again = load_truth(_write(tmp_path / "again.json", t.to_json())).tracks
    np.testing.assert_array_equal(np.nan_to_num(again.xy, nan=-1), np.nan_to_num(t.xy, nan=-1))
    np.testing.assert_array_equal(again.visible, t.visible)


@pytest.mark.parametrize("frames, needle", [
    ({"a.png": {"elbow": [1, 2]}}, "'elbow', which is not in 'points'"),
    ({"a.png": {"nose": [1]}}, "expected [x, y]"),
    ({"a.png": {"nose": [1, "x"]}}, "expected [x, y]"),
    ({"a.png": {"nose": [1, 2, 5]}}, "expected [x, y]"),
    ({"a.png": [1, 2]}, "expected an object"),
])
def test_point_tracks_bad_input(tmp_path, frames, needle):
    doc = {"format": TRACKS_FORMAT, "version": 1, "points": ["nose"], "frames": frames}
    with pytest.raises(InputError) as e:
        load_truth(_write(tmp_path / "t.json", doc))
    assert needle in str(e.value) and "t.json" in str(e.value)


def test_coco_keypoints(tmp_path):
    doc = {"images": [{"id": 7, "file_name": "shots/f0.png"}, {"id": 9, "file_name": "f1.png"}],
           "categories": [{"id": 1, "name": "character", "keypoints": ["head", "hand", "foot"]}],
           "annotations": [{"id": 1, "image_id": 7, "category_id": 1, "keypoints": [5, 6, 2, 7, 8, 1, 0, 0, 0]},
                           {"id": 2, "image_id": 9, "category_id": 1, "keypoints": [1, 2, 2, 3, 4, 2, 5, 6, 2]}]}
    t = load_truth(_write(tmp_path / "coco.json", doc)).tracks
    assert t.kind == "coco" and t.names == ("head", "hand", "foot") and t.frames == ("f0.png", "f1.png")
    np.testing.assert_array_equal(t.visible, [[True, False, False], [True, True, True]])
    np.testing.assert_array_equal(t.xy[0, 1], [7, 8])  # v = 1: position known, hidden
    assert np.isnan(t.xy[0, 2]).all()  # v = 0: not labelled
    doc["annotations"][0]["keypoints"] = [1, 2, 2]
    with pytest.raises(InputError, match="expected 9 keypoint numbers"):
        load_truth(_write(tmp_path / "coco.json", doc))


def test_unknown_format_is_its_own_error(tmp_path):
    with pytest.raises(UnknownTruthFormat):
        load_truth(_write(tmp_path / "x.json", {"hello": 1}))
    with pytest.raises(InputError, match="ground truth not found"):
        load_truth(tmp_path / "missing")


# ---- rigs, worked by hand ----------------------------------------------------------------------------
def _label_map(path: Path, W: int, H: int, boxes: dict[int, tuple]) -> None:
    lab = np.zeros((H, W), np.uint8)
    for label, (x0, y0, x1, y1) in boxes.items():
        lab[y0:y1, x0:x1] = label
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(lab).save(path)


def test_mesh_rig_by_hand(tmp_path):
    # one part: a 10 x 10 square of two triangles; in frame 1 it is moved by (+20, +5) and
    # its right side stretched to twice the width
    sq = [[0, 0], [10, 0], [10, 10], [0, 10]]
    moved = [[20, 5], [40, 5], [40, 15], [20, 15]]
    doc = {"size": [48, 24], "parts": [{"name": "box", "label": 1, "uv": sq, "triangles": [[0, 1, 2], [0, 2, 3]]}],
           "frames": [{"file": "rest_000.png", "vertices": {"box": sq}},
                      {"file": "move_000.png", "vertices": {"box": moved}}]}
    _label_map(tmp_path / "masks" / "rest_000.png", 48, 24, {1: (0, 0, 10, 10)})
    _label_map(tmp_path / "masks" / "move_000.png", 48, 24, {1: (20, 5, 30, 15)})  # left half only visible
    rig = load_truth(_write(tmp_path / "ground_truth.json", doc)).rig
    assert rig.kind == "mesh rig" and rig.reference_frame == "rest_000.png"
    tr = rig_tracks(rig, np.array([[2.5, 2.5], [7.5, 5.0]]), np.array([0, 0]))
    np.testing.assert_allclose(tr.xy[1], [[25.0, 7.5], [35.0, 10.0]])  # x -> 20 + 2x, y -> y + 5
    np.testing.assert_array_equal(tr.visible, [[True, True], [True, False]])
    # a point just outside the mesh is extrapolated by its nearest triangle and flagged outside
    local, inside = rig.to_part(0, np.array([[11.0, 5.0]]), np.array([0]))
    assert not inside[0]
    np.testing.assert_allclose(rig.from_part(1, local, np.array([0])), [[42.0, 10.0]])


def test_affine_rig_by_hand(tmp_path):
    # two parts; part "b" turned by 90 degrees about its image origin in frame 1, "a" missing there
    eye = [[1, 0, 0], [0, 1, 0]]
    rot = [[0, -1, 30], [1, 0, 2]]  # (x, y) -> (30 - y, 2 + x)
    parts = [{"name": "a", "label": 1, "uv": [[0, 0], [8, 0], [8, 8], [0, 8]], "triangles": [[0, 1, 2], [0, 2, 3]]},
             {"name": "b", "label": 2, "uv": [[0, 0], [6, 0], [6, 4], [0, 4]], "triangles": [[0, 1, 2], [0, 2, 3]]}]
    frames = [{"file": "rest_000.png", "draw_order": ["a", "b"], "affine": {"a": eye, "b": [[1, 0, 10], [0, 1, 0]]}},
              {"file": "spin_000.png", "draw_order": ["b"], "affine": {"b": rot}}]
    _label_map(tmp_path / "masks" / "rest_000.png", 40, 20, {1: (0, 0, 8, 8), 2: (10, 0, 16, 4)})
    _label_map(tmp_path / "masks" / "spin_000.png", 40, 20, {2: (26, 2, 30, 8)})
    doc = {"size": [40, 20], "rest_animation": "rest", "parts": parts, "frames": frames}
    rig = load_truth(_write(tmp_path / "ground_truth.json", doc)).rig
    assert rig.kind == "cut-out rig"
    np.testing.assert_array_equal(rig.present(1), [False, True])
    tr = rig_tracks(rig, np.array([[4.0, 4.0], [11.0, 1.0]]), np.array([0, 1]))
    # b's point (11, 1) is (1, 1) in b's image, which frame 1 maps to (30 - 1, 2 + 1)
    np.testing.assert_allclose(tr.xy[1, 1], [29.0, 3.0])
    assert np.isnan(tr.xy[1, 0]).all() and not tr.visible[1, 0] and tr.visible[1, 1]
    # points off the part's image are not on the part
    _, inside = rig.to_part(0, np.array([[17.0, 1.0]]), np.array([1]))
    assert not inside[0]
    # template points fall only on the parts, with the part under each
    pts, part = template_points(rig, 20)
    assert len(pts) > 5 and (label_at(rig.reference_labels(), pts) == part + 1).all()


# ---- the real characters ---------------------------------------------------------------------------
def test_gbot_rig_reproduces_its_own_meshes():
    """Carrying rest_000's mesh vertices through the rig gives every frame's vertices as listed,
    and points the rig calls visible lie on the character's drawn pixels."""
    truth = load_truth(FIXTURES / "gbot_mini")
    rig = truth.rig
    assert rig.kind == "mesh rig" and len(rig) == 6
    doc = json.loads((FIXTURES / "gbot_mini" / "ground_truth.json").read_text())
    ref = rig.index("rest_000.png")
    for k, name in enumerate(rig.part_names):
        v_rest = np.asarray(doc["frames"][ref]["vertices"][name])
        local, inside = rig.to_part(None, v_rest, np.full(len(v_rest), k))
        assert inside.all()
        for n, f in enumerate(doc["frames"]):
            np.testing.assert_allclose(rig.from_part(n, local, np.full(len(v_rest), k)), f["vertices"][name], atol=1e-6)
    tr = rig_tracks(rig, count=300)
    assert 250 <= len(tr.names) <= 350 and tr.visible[ref].all()
    on = []
    for n in range(len(rig)):
        alpha = np.asarray(Image.open(FIXTURES / "gbot_mini" / "frames" / rig.frame_names[n]).convert("RGBA"))[..., 3]
        pts = tr.xy[n][tr.visible[n]]
        on.append(alpha[np.floor(pts[:, 1]).astype(int), np.floor(pts[:, 0]).astype(int)] > 0)
    assert np.concatenate(on).mean() > 0.99


def test_brawler_rig_maps_corners_and_handles_the_head_swap():
    truth = load_truth(FIXTURES / "brawler_mini")
    rig = truth.rig
    assert rig.kind == "cut-out rig" and rig.reference_frame == "rest_000.png"
    doc = json.loads((FIXTURES / "brawler_mini" / "ground_truth.json").read_text())
    for k, p in enumerate(doc["parts"]):
        corners = np.asarray(p["uv"], float)
        for n, f in enumerate(doc["frames"]):
            np.testing.assert_allclose(rig.from_part(n, corners, np.full(4, k)), f["vertices"][p["name"]], atol=1e-3)
    tr = rig_tracks(rig, count=200)
    swap = rig.index("idle_005.png")  # the closed-mouth head: same part, same label
    head = np.asarray([p == "Brawler_flats_headopen" for p in tr.parts])
    assert tr.visible[swap, head].mean() > 0.9


def test_match_parts_and_select_frames():
    assert match_parts(["b", "a"], ["a", "b"]) == {"b": 1, "a": 0}
    with pytest.raises(InputError, match=r"its parts \(a, c\) are not the puppet's parts \(a, b\)"):
        match_parts(["a", "c"], ["a", "b"])
    names = ["run_000.png", "run_001.png", "jump_000.png", "idle_000.png"]
    np.testing.assert_array_equal(select_frames(names, "run_*, jump_000.png"), [0, 1, 2])
    np.testing.assert_array_equal(select_frames(names, "idle_000"), [3])
    with pytest.raises(InputError, match="'fly_\\*' matches none"):
        select_frames(names, "run_*,fly_*")


# ---- the command line ---------------------------------------------------------------------------------
def test_keypoints_convert_and_show(tmp_path, capsys):
    out = tmp_path / "tracks.json"
    assert main(["keypoints", "convert", str(FIXTURES / "brawler_mini"), "--out", str(out), "--points", "80"]) == 0
    tr = load_truth(out).tracks
    assert tr.kind == "cut-out rig" and 50 < len(tr.names) < 120 and tr.template is not None
    assert main(["keypoints", "convert", str(FIXTURES / "brawler_mini"), "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    sheet = tmp_path / "sheet.png"
    assert main(["keypoints", "show", str(out), "--frames", str(FIXTURES / "brawler_mini" / "frames"),
                 "--out", str(sheet), "--count", "2", "--size", "64"]) == 0
    assert Image.open(sheet).size[0] > 64
    assert main(["keypoints", "show", str(out), "--frames", str(tmp_path), "--out", str(sheet)]) == 2
    assert "frame of the ground truth not found" in capsys.readouterr().err


def test_reference_frame_can_be_moved(tmp_path):
    rig = load_truth(FIXTURES / "gbot_mini").rig
    moved = replace(rig, reference_frame="walk_010.png")
    tr = rig_tracks(moved, count=100)
    assert tr.visible[rig.index("walk_010.png")].all()
