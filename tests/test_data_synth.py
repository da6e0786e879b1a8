"""neuralpuppet.data.synth: a procedural character whose ground truth is exact."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from neuralpuppet.data.frames import load_frames
from neuralpuppet.data.synth import (
    EFFECTS,
    SynthConfig,
    load_ground_truth,
    parse_effects,
    render_parts,
    synthesize,
    write_character,
)
from neuralpuppet.errors import InputError
from neuralpuppet.utils.io import read_image


@pytest.fixture(scope="module")
def tiny():
    """The unit-test fixture size: 32 x 32, 16 frames."""
    return synthesize(SynthConfig(frames=16, size=32, seed=0))


@pytest.fixture(scope="module")
def medium():
    return synthesize(SynthConfig(frames=12, size=96, seed=2, global_motion=True))


def test_shapes(tiny):
    N, S, K, P = 16, 32, len(tiny.part_names), len(tiny.keypoint_names)
    assert tiny.reference.shape == (S, S, 4) and tiny.reference.dtype == np.uint8
    assert tiny.sprites.shape == (K, S, S, 4) and tiny.part_masks.shape == (K, S, S)
    assert tiny.frames.shape == (N, S, S, 3) and tiny.alpha.shape == (N, S, S)
    assert tiny.labels.shape == (N, S, S) and tiny.labels.max() <= K
    assert tiny.affines.shape == (N, K, 2, 3)
    assert tiny.keypoints.shape == (N, P, 2) and tiny.keypoint_visible.shape == (N, P)
    assert set(tiny.motions) == {"walk", "wave", "random"}
    assert tiny.part_names.index("torso") > tiny.part_names.index("leg_l")  # legs behind the torso


def test_deterministic():
    a = synthesize(SynthConfig(frames=6, size=32, seed=5, effects=EFFECTS, background="clutter"))
    b = synthesize(SynthConfig(frames=6, size=32, seed=5, effects=EFFECTS, background="clutter"))
    c = synthesize(SynthConfig(frames=6, size=32, seed=6, effects=EFFECTS, background="clutter"))
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.affines, b.affines)
    assert not np.array_equal(a.frames, c.frames)


def test_keypoint_dot_lies_at_reported_position(medium):
    """Draw a dot at each keypoint in its part's sprite; rendered, it lands on the keypoint."""
    S = medium.config.size
    for p, (name, part) in enumerate(zip(medium.keypoint_names, medium.keypoint_parts)):
        sprites = np.zeros_like(medium.sprites)
        x, y = medium.keypoints_rest[p]
        dot = np.zeros((S * 8, S * 8), np.uint8)  # anti-aliased disc of radius 1.5 px, drawn at 8x
        centre = (int(round((x * 8 - 0.5) * 16)), int(round((y * 8 - 0.5) * 16)))  # 4 bits of sub-pixel shift
        cv2.circle(dot, centre, 12 * 16, 255, -1, cv2.LINE_AA, 4)
        a = cv2.resize(dot.astype(np.float32), (S, S), interpolation=cv2.INTER_AREA)
        sprites[part, ..., 0] = 255
        sprites[part, ..., 3] = np.rint(a).astype(np.uint8)
        rgba, _ = render_parts(sprites, medium.affines)
        for n in range(len(medium.affines)):
            w = rgba[n, ..., 3].astype(np.float64)
            ys, xs = np.mgrid[0:S, 0:S] + 0.5
            found = np.array([(w * xs).sum(), (w * ys).sum()]) / w.sum()
            np.testing.assert_allclose(found, medium.keypoints[n, p], atol=0.2, err_msg=f"{name} frame {n}")


def test_frames_are_warps_of_the_reference(tiny):
    """Without effects, a frame is exactly the sprites warped by the ground-truth affines."""
    rgba, labels = render_parts(tiny.sprites, tiny.affines)
    np.testing.assert_array_equal(labels, tiny.labels)
    np.testing.assert_allclose(rgba[..., 3].astype(int), tiny.alpha.astype(int), atol=1)
    # identity affines give the reference back
    ref, _ = render_parts(tiny.sprites, np.tile(np.eye(2, 3), (len(tiny.part_names), 1, 1)))
    np.testing.assert_allclose(ref[0].astype(int), tiny.reference.astype(int), atol=1)


def test_label_maps_are_warped_part_masks(medium):
    K = len(medium.part_names)
    for n in range(0, len(medium.affines), 3):
        for k in range(K):
            A = medium.affines[n, k]
            M = A.copy()
            M[:, 2] = A[:, :2] @ [0.5, 0.5] + A[:, 2] - 0.5
            warped = cv2.warpAffine(medium.sprites[k, ..., 3], M, (96, 96)) >= 128
            visible = medium.labels[n] == k + 1
            assert (visible & ~warped).sum() <= 2  # a visible label lies inside its warped part


def test_rigid_parts_and_squash():
    char = synthesize(SynthConfig(frames=20, size=64, seed=1, global_motion=False, effects={"squash"}))
    lin = char.affines[..., :2]  # (N, K, 2, 2)
    gram = np.einsum("nkji,nkjl->nkil", lin, lin)
    head = char.part_names.index("head")
    ears = [char.part_names.index(e) for e in ("ear_l", "ear_r")]
    rigid = [k for k in range(len(char.part_names)) if k != head and k not in ears]
    np.testing.assert_allclose(gram[:, rigid], np.broadcast_to(np.eye(2), gram[:, rigid].shape), atol=1e-9)
    squashed = np.array([f["head_squash"] for f in char.frame_info]) < 1
    assert squashed.any()
    det = np.linalg.det(lin[:, head])
    np.testing.assert_allclose(det[squashed], [f["head_squash"] for f, s in zip(char.frame_info, squashed) if s])


def test_hinges_at_overlap_centroids(tiny):
    """The puppet builder puts joints at overlap centroids; ours are within a pixel, at 32 px."""
    m = tiny.part_masks
    for k, parent in enumerate(tiny.parents):
        if parent < 0:
            continue
        ys, xs = np.nonzero(m[k] & m[parent])
        assert len(xs) >= 2, f"{tiny.part_names[k]} does not overlap its parent at 32 px"
        centroid = np.array([xs.mean() + 0.5, ys.mean() + 0.5])
        assert np.linalg.norm(centroid - tiny.hinges[k]) < 1.0, tiny.part_names[k]


def test_hinges_stay_joined(medium):
    """A child's hinge, moved with the child, is where the parent moves it."""
    for k, parent in enumerate(medium.parents):
        if parent < 0:
            continue
        h = np.append(medium.hinges[k], 1.0)
        np.testing.assert_allclose(medium.affines[:, k] @ h, medium.affines[:, parent] @ h, atol=1e-9)


def test_large_articulations():
    char = synthesize(SynthConfig(frames=40, size=128, seed=0))
    hand = char.keypoint_names.index("hand_r")
    moved = np.linalg.norm(char.keypoints[:, hand] - char.keypoints_rest[hand], axis=1)
    width = 0.058 * 128  # forearm width
    assert moved.max() > 3 * width


def test_effects_change_appearance_not_geometry():
    base = synthesize(SynthConfig(frames=8, size=48, seed=3))
    eff = synthesize(SynthConfig(frames=8, size=48, seed=3, effects={"shading", "outline", "redraw"}))
    np.testing.assert_array_equal(base.affines, eff.affines)
    np.testing.assert_array_equal(base.labels, eff.labels)  # outlines grow inwards
    assert np.abs(base.frames.astype(int) - eff.frames.astype(int)).mean() > 2


@pytest.mark.parametrize("bg", ["clutter", "photo"])
def test_backgrounds(bg):
    char = synthesize(SynthConfig(frames=4, size=48, seed=0, background=bg))
    outside = char.alpha == 0
    assert char.frames[outside].std() > 10  # not a flat colour
    assert not np.array_equal(char.frames[0][outside[0]], np.full((outside[0].sum(), 3), 255))


def test_speed():
    t = time.perf_counter()
    synthesize(SynthConfig(frames=100, size=128, seed=0))
    assert time.perf_counter() - t < 10.0  # hundreds of frames at 128 px in seconds (shared CPU)


def test_write_and_load(tmp_path, tiny):
    out = write_character(tiny, tmp_path / "char")
    names = sorted(p.name for p in (out / "parts").iterdir())
    assert names[0] == "00_tail.png" and len(names) == len(tiny.part_names)
    assert (out / "order.txt").read_text().split() == list(tiny.part_names)
    assert read_image(out / "reference.png").shape == (32, 32, 4)
    np.testing.assert_array_equal(read_image(out / "masks/frame_0003.png", "raw"), tiny.labels[3])
    gt = load_ground_truth(out)
    assert gt.part_names == tiny.part_names and len(gt) == 16
    np.testing.assert_allclose(gt.affines, tiny.affines)
    # map_points of the rest keypoints gives the per-frame keypoints
    for n in (0, 7):
        np.testing.assert_allclose(gt.map_points(n, gt.keypoints_rest, gt.keypoint_parts), gt.keypoints[n])
    # correspondences between two frames
    np.testing.assert_allclose(gt.map_between(2, 9, gt.keypoints[2], gt.keypoint_parts), gt.keypoints[9], atol=1e-9)
    # the frames load back (plain background: RGBA, masks from alpha) to the same pixels
    fs = load_frames(out / "frames", canvas_size=32, fit="frame", margin=0.0)
    assert set(fs.mask_sources) == {"alpha"}
    np.testing.assert_allclose(fs.images.astype(int), tiny.frames.astype(int), atol=2)
    with pytest.raises(InputError, match="exists"):
        write_character(tiny, out)


def test_ground_truth_through_the_canvas_transform(tmp_path, medium):
    """Frames fitted to another canvas: keypoints follow through transform.to_canvas."""
    out = write_character(medium, tmp_path / "char")
    fs = load_frames(out / "frames", canvas_size=64)
    gt = load_ground_truth(out)
    kp = fs.transform.to_canvas(gt.keypoints[0])
    assert (kp > 0).all() and (kp < 64).all()
    M = fs.transform.matrix()
    M[:, 2] += 0.5 * fs.transform.scale - 0.5  # continuous -> pixel-index coordinates, for cv2
    labels = cv2.warpAffine(gt.labels(0), M, (64, 64), flags=cv2.INTER_NEAREST)
    assert ((labels > 0) == (fs.masks[0] >= 128)).mean() > 0.97


def test_bad_config():
    with pytest.raises(InputError, match="unknown effect"):
        SynthConfig(effects={"sparkle"})
    with pytest.raises(InputError, match="background"):
        SynthConfig(background="space")
    with pytest.raises(InputError, match="size"):
        SynthConfig(size=8)
    with pytest.raises(InputError, match="unknown effect"):
        parse_effects("shading,glow")
    assert parse_effects("all") == frozenset(EFFECTS) and parse_effects("") == frozenset()


def test_shipped_demo_character():
    from neuralpuppet.data.assets import demo_character_dir

    folder = demo_character_dir()
    gt = load_ground_truth(folder)
    assert len(gt) == 48 and gt.image_size == (128, 128)
    assert (folder / "order.txt").read_text().split() == list(gt.part_names)
    assert len(list((folder / "parts").glob("*.png"))) == len(gt.part_names)
    size = sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())
    assert size < 1.5e6
    # the shipped files are what the generator makes today from the recorded command
    again = synthesize(SynthConfig(frames=48, size=128, seed=7, effects={"shading", "redraw"}))
    np.testing.assert_allclose(gt.affines, again.affines, atol=1e-9)
    diff = np.abs(read_image(folder / "reference.png").astype(int) - again.reference.astype(int))
    assert diff.mean() < 0.5  # anti-aliased drawing may differ by a level between OpenCV builds


@pytest.mark.parametrize("size", [32, 128])
def test_only_hinged_parts_overlap(size):
    """The puppet builder makes a joint wherever two masks overlap: only true hinges may."""
    char = synthesize(SynthConfig(frames=1, size=size))
    m = char.part_masks
    K = len(char.part_names)
    for i in range(K):
        for j in range(i + 1, K):
            hinged = char.parents[i] == j or char.parents[j] == i
            if not hinged:
                assert not (m[i] & m[j]).any(), f"{char.part_names[i]} overlaps {char.part_names[j]}"


def test_effects_can_follow_the_pose():
    # with effects_follow_pose the face, outline, squash and light are functions of the joint
    # angles (what a rendering of the pose shows): equal poses get equal effects
    cfg = SynthConfig(frames=24, size=32, seed=2, effects=frozenset(EFFECTS), effects_follow_pose=True)
    char = synthesize(cfg)
    info = char.frame_info
    heads = np.array([i["angles"]["head"] for i in info])
    faces = [i["face"] for i in info]
    assert all(f == ("shut" if h < -8 else "surprised" if h > 10 else "open") for f, h in zip(faces, heads))
    squash = np.array([i["head_squash"] for i in info])
    np.testing.assert_allclose(squash, 1 - 0.2 * np.clip(np.abs(heads) / 25, 0, 1), atol=1e-9)
    arm = np.array([i["angles"]["arm_r_upper"] for i in info])
    light = np.array([i["light"]["angle"] for i in info])
    np.testing.assert_allclose(light, np.pi / 2 + np.deg2rad(2 * arm), atol=1e-6)
    # the poses themselves do not change with the switch
    plain = synthesize(SynthConfig(frames=24, size=32, seed=2, effects=frozenset(EFFECTS)))
    assert [i["angles"] for i in plain.frame_info] == [i["angles"] for i in info]
    assert plain.config.to_dict()["effects_follow_pose"] is False and cfg.to_dict()["effects_follow_pose"] is True
