"""Characters in the wild: masked losses (Eq. 10, 11), crops, boxes, tracking, the CLI."""

import json
import warnings

import numpy as np
import pytest
import torch

from neuralpuppet.deform.losses import (REFERENCE_PIXELS, LossWeights, area_loss, coverage_area,
                                        masked_reconstruction_loss)
from neuralpuppet.data.frames import CanvasTransform
from neuralpuppet.errors import InputError
from neuralpuppet.wild.crops import (TrackingLostError, TrackingWarning, WildCrops, check_boxes, composite_into,
                                     crop_frame, crop_transforms, parse_box, read_boxes, track_boxes)

torch.set_num_threads(1)


# ---- Eq. 10 ----------------------------------------------------------------------------------
def test_masked_reconstruction_matches_hand_computation():
    g = torch.Generator().manual_seed(0)
    B, C, H, W = 2, 3, 4, 4
    r = torch.rand(B, C, H, W, generator=g)
    m = torch.rand(B, 1, H, W, generator=g)
    x = torch.rand(B, C, H, W, generator=g)
    rest_area = 300.0
    got = masked_reconstruction_loss(r, m, x, rest_area)
    want = 0.0
    for b in range(B):  # rest_area * ||x * m - r||^2 / sum m, by loops
        num = sum(float((x[b, c, i, j] * m[b, 0, i, j] - r[b, c, i, j]) ** 2)
                  for c in range(C) for i in range(H) for j in range(W))
        den = sum(float(m[b, 0, i, j]) for i in range(H) for j in range(W))
        want += rest_area * num / den / B
    assert got.item() == pytest.approx(want, rel=1e-5)
    # equal to the paper's ratio times A_init exactly
    ratio = ((x * m - r) ** 2).sum(dim=(1, 2, 3)) / m.sum(dim=(1, 2, 3))
    assert got.item() == pytest.approx(float((rest_area * ratio).mean()), rel=1e-5)


def test_masked_reconstruction_ignores_the_background_and_does_not_depend_on_resolution():
    r = torch.zeros(1, 3, 8, 8)
    m = torch.zeros(1, 1, 8, 8)
    m[..., 2:6, 2:6] = 1
    r[:, :, 2:6, 2:6] = 0.5
    x = torch.rand(1, 3, 8, 8)
    x[:, :, 2:6, 2:6] = 0.5  # the character matches, the background is noise
    assert masked_reconstruction_loss(r, m, x, 100.0).item() == pytest.approx(0.0, abs=1e-10)
    x2 = x.clone()
    x2[:, :, 2:6, 2:6] = 0.7
    a = masked_reconstruction_loss(r, m, x2, 100.0)
    up = lambda t: torch.nn.functional.interpolate(t, scale_factor=2, mode="nearest")  # noqa: E731
    b = masked_reconstruction_loss(up(r), up(m), up(x2), 100.0)
    assert a.item() == pytest.approx(b.item(), rel=1e-5)
    # per character pixel: 0.2^2 * 3 channels, times A_init
    assert a.item() == pytest.approx(100.0 * 3 * 0.04, rel=1e-5)


def test_masked_reconstruction_gradcheck():
    g = torch.Generator().manual_seed(1)
    r = torch.rand(2, 3, 4, 4, generator=g, dtype=torch.float64, requires_grad=True)
    m = (0.2 + 0.8 * torch.rand(2, 1, 4, 4, generator=g, dtype=torch.float64)).requires_grad_(True)
    x = torch.rand(2, 3, 4, 4, generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda r, m: masked_reconstruction_loss(r, m, x, 50.0), (r, m))
    # with a pyramid level (the blur and pooling path)
    r8 = torch.rand(1, 3, 16, 16, generator=g, dtype=torch.float64, requires_grad=True)
    m8 = (0.2 + 0.8 * torch.rand(1, 1, 16, 16, generator=g, dtype=torch.float64)).requires_grad_(True)
    x8 = torch.rand(1, 3, 16, 16, generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda r, m: masked_reconstruction_loss(r, m, x8, 50.0, [0.5, 0.5]), (r8, m8))


# ---- Eq. 11 ----------------------------------------------------------------------------------
def test_area_loss_value_units_and_gradcheck():
    m = torch.zeros(1, 1, 64, 64, dtype=torch.float64)
    m[..., :32, :] = 1  # half the canvas = 8192 reference pixels
    assert coverage_area(m).item() == pytest.approx(REFERENCE_PIXELS / 2)
    assert area_loss(m, REFERENCE_PIXELS / 2 - 300).item() == pytest.approx(300.0 ** 2)
    mm = torch.rand(2, 1, 4, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: area_loss(t, 7000.0), (mm,))


def test_area_loss_pushes_a_shrunk_mesh_back():
    from neuralpuppet.data.synth import SynthConfig, synthesize
    from neuralpuppet.puppet.build import BuildSettings
    from neuralpuppet.render.renderer import PuppetRenderer

    char = synthesize(SynthConfig(frames=1, size=32, seed=3))
    puppet = char.build_puppet(BuildSettings(target_edge_px=4.0))
    ren = PuppetRenderer(puppet)
    rest = torch.as_tensor(puppet.vertices / 32.0, dtype=torch.float32)[None]
    with torch.no_grad():
        a0 = coverage_area(ren(rest, 32, background=None).mask)
    c = rest.mean(dim=1, keepdim=True)
    for factor, sign in ((0.85, -1), (1.15, 1)):
        v = (c + factor * (rest - c)).clone().requires_grad_(True)
        loss = area_loss(ren(v, 32, background=None).mask, a0)
        loss.backward()
        outward = (v.detach() - c)
        # descent direction -grad points outwards for a shrunk mesh, inwards for a grown one
        assert sign * float((v.grad * outward).sum()) > 0, factor
    assert LossWeights(mask=0, masked=True).area == 2e-3
    with pytest.raises(InputError, match="mask term must be off"):
        LossWeights(masked=True)


# ---- crops -----------------------------------------------------------------------------------
def test_crop_round_trip_and_composite():
    boxes = np.array([[40.0, 10.0, 20.0, 30.0], [5.0, 50.0, 30.0, 20.0]])
    ts = crop_transforms(boxes, 32, margin=0.1)
    assert ts[0].scale == pytest.approx(ts[1].scale) == pytest.approx(32 * 0.8 / 30)
    for t, (x, y, w, h) in zip(ts, boxes):
        centre = np.array([[x + w / 2, y + h / 2]])
        np.testing.assert_allclose(t.to_canvas(centre), [[16.0, 16.0]])
        p = np.array([[x + 3.25, y + 7.5]])
        np.testing.assert_allclose(t.to_original(t.to_canvas(p)), p)
    # a marked pixel of the frame lands where the transform says, and pastes back in place
    frame = np.zeros((80, 100, 3), np.uint8)
    frame[24:26, 49:51] = 255  # pixels centred at (49.5..50.5, 24.5..25.5), centre (50, 25)
    t = ts[0]
    crop = crop_frame(frame, t)
    cy, cx = np.unravel_index(np.argmax(crop[..., 0].astype(float)), crop.shape[:2])
    want = t.to_canvas(np.array([[50.0, 25.0]]))[0]
    assert abs(cx + 0.5 - want[0]) <= 1.0 and abs(cy + 0.5 - want[1]) <= 1.0
    back = composite_into(np.zeros_like(frame), crop.astype(np.float32) / 255.0, t)
    yy, xx = np.unravel_index(np.argmax(back[..., 0].astype(float)), back.shape[:2])
    assert abs(xx - 49.5) <= 1.0 and abs(yy - 24.5) <= 1.0
    # transparent canvas leaves the frame untouched
    np.testing.assert_array_equal(composite_into(frame, np.zeros((32, 32, 4), np.float32), t), frame)
    rec = WildCrops(("a", "b"), ((100, 80),) * 2, boxes, tuple(ts), "boxes")
    again = WildCrops.from_dict(json.loads(json.dumps(rec.to_dict())))
    assert again.transforms == rec.transforms and np.allclose(again.boxes, boxes)


# ---- boxes files and bad input ---------------------------------------------------------------
def test_boxes_file_formats(tmp_path):
    p = tmp_path / "b.csv"
    p.write_text("x,y,w,h\n# a comment\n1,2,3,4\n\n5 6 7 8  # trailing\n")
    np.testing.assert_array_equal(read_boxes(p), [[1, 2, 3, 4], [5, 6, 7, 8]])
    j = tmp_path / "b.json"
    j.write_text(json.dumps({"boxes": [[1, 2, 3, 4]]}))
    np.testing.assert_array_equal(read_boxes(j), [[1, 2, 3, 4]])
    np.testing.assert_array_equal(parse_box("1, 2,3,4"), [1, 2, 3, 4])


def test_bad_boxes(tmp_path):
    p = tmp_path / "b.txt"
    p.write_text("1,2,3,4\n1,2,3\n")
    with pytest.raises(InputError, match="line 2"):
        read_boxes(p)
    p.write_text("1,2,0,4\n")
    with pytest.raises(InputError, match="positive"):
        read_boxes(p)
    with pytest.raises(InputError, match="not found"):
        read_boxes(tmp_path / "missing.txt")
    with pytest.raises(InputError, match="2 boxes for 3 frames"):
        check_boxes(np.ones((2, 4)), [(10, 10)] * 3)
    with pytest.raises(InputError, match="box 1 .* outside frame 1 \\(f1.png\\), which is 10x10"):
        check_boxes(np.array([[0, 0, 5, 5], [12, 0, 5, 5]]), [(10, 10)] * 2, ["f0.png", "f1.png"])
    check_boxes(np.array([[-3, -3, 5, 5]]), [(10, 10)])  # partly inside: padded, fine
    with pytest.raises(InputError, match="four numbers"):
        parse_box("1,2,3")


# ---- tracking --------------------------------------------------------------------------------
def _moving_square(n=12, size=96, gone_after=None):
    rng = np.random.default_rng(0)
    bg = (rng.uniform(0, 1, (size, size, 1)) * [60, 80, 70]).astype(np.uint8)
    frames, boxes = [], []
    for i in range(n):
        f = bg.copy()
        x, y = 10 + 4 * i, 20 + 2 * i
        if gone_after is None or i < gone_after:
            f[y:y + 16, x:x + 16] = (230, 60, 40)
            f[y + 4:y + 12, x + 4:x + 12] = (250, 250, 80)
        frames.append(f)
        boxes.append((x, y, 16, 16))
    return frames, np.asarray(boxes, float)


def test_tracker_follows_a_moving_square():
    frames, truth = _moving_square()
    res = track_boxes(frames, truth[0])
    centres = res.boxes[:, :2] + res.boxes[:, 2:] / 2
    err = np.abs(centres - (truth[:, :2] + 8)).max()
    assert err <= 3.0, res.boxes
    assert res.lost == ()


def test_lost_track_stops_or_keeps_the_last_box():
    frames, truth = _moving_square(gone_after=6)
    frames = frames[:6] + [np.zeros_like(frames[0])] * 4  # the square and the scene vanish
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        res = track_boxes(frames, truth[0], on_lost="last")
    if res.lost:
        assert any(issubclass(x.category, TrackingWarning) for x in w)
        first = res.lost[0]
        np.testing.assert_array_equal(res.boxes[first], res.boxes[first - 1])
        with pytest.raises(TrackingLostError, match=f"frame {first}"):
            track_boxes(frames, truth[0], on_lost="stop")
    else:  # pragma: no cover - depends on the OpenCV build's confidence test
        pytest.skip("this tracker did not report the loss")
    with pytest.raises(InputError, match="outside frame 0"):
        track_boxes(frames, (200, 200, 10, 10))


# ---- the CLI ---------------------------------------------------------------------------------
def test_cli_train_in_the_wild_and_fit(tmp_path, capsys):
    from neuralpuppet.cli import main
    from neuralpuppet.data.synth import SynthConfig, synthesize
    from neuralpuppet.puppet.build import BuildSettings
    from neuralpuppet.puppet.model import save_puppet
    from neuralpuppet.utils.io import write_image

    S = 32
    char = synthesize(SynthConfig(frames=6, size=S, seed=3))
    puppet = char.build_puppet(BuildSettings(target_edge_px=5.0))
    save_puppet(puppet, tmp_path / "puppet")
    rng = np.random.default_rng(0)
    big = rng.integers(60, 200, (2 * S, 2 * S, 3)).astype(np.uint8)
    (tmp_path / "frames").mkdir()
    lines = []
    for n in range(6):
        ox, oy = 4 * n, 20 - 3 * n
        f = big.astype(np.float32)
        c = char.character[n].astype(np.float32)
        a = c[..., 3:] / 255.0
        f[oy:oy + S, ox:ox + S] = c[..., :3] * a + f[oy:oy + S, ox:ox + S] * (1 - a)
        write_image(tmp_path / "frames" / f"f{n}.png", f.astype(np.uint8))
        lines.append(f"{ox},{oy},{S},{S}")
    (tmp_path / "boxes.txt").write_text("\n".join(lines) + "\n")
    (tmp_path / "short.txt").write_text("\n".join(lines[:4]) + "\n")
    base = ["train", "--puppet", str(tmp_path / "puppet"), "--frames", str(tmp_path / "frames"), "--size", str(S),
            "--steps", "3", "--batch-size", "2", "--latent-dim", "8", "--quiet", "--in-the-wild"]
    def fails(argv, message):
        assert main(argv) != 0
        assert message in capsys.readouterr().err

    fails(base + ["--out", str(tmp_path / "bad"), "--boxes", str(tmp_path / "short.txt")], "4 boxes for 6 frames")
    fails(base + ["--out", str(tmp_path / "bad")], "exactly one of --boxes")
    fails(base + ["--out", str(tmp_path / "bad"), "--track", "500,500,10,10"], "outside frame 0")
    run = tmp_path / "run"
    assert main(base + ["--out", str(run), "--boxes", str(tmp_path / "boxes.txt"), "--crop-margin", "0"]) == 0
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["loss"]["masked"] and cfg["loss"]["mask"] == 0 and cfg["wild"]["method"] == "boxes"
    # no pose augmentation in the wild: its renderings are over a plain background, the crops are not
    history = json.loads(torch.load(run / "checkpoint.pt", weights_only=True)["history"])
    assert len(history) == 3 and not any("pose" in h for h in history) and cfg["train"]["pose_augment"] == 0
    assert len(list((run / "wild" / "crops").iterdir())) == 6
    # the crops of the known boxes are the character's own frames (scale 1)
    rec = json.loads((run / "wild" / "crops.json").read_text())
    assert rec["transforms"][2]["scale"] == pytest.approx(1.0)
    # fit maps back into the original frames
    out = tmp_path / "fit"
    assert main(["fit", str(run), str(tmp_path / "frames" / "f2.png"), "--out", str(out)]) == 0
    doc = json.loads((out / "fit.json").read_text())
    img = np.asarray(doc["frames"][0]["vertices_image_px"])
    can = np.asarray(doc["frames"][0]["vertices_canvas_px"])
    np.testing.assert_allclose(img, can + [8, 14], atol=1e-3)
    assert (out / "0000_f2_composite.png").exists() and (out / "sheet.png").exists()
    other = tmp_path / "other.png"
    write_image(other, big)
    fails(["fit", str(run), str(other), "--out", str(tmp_path / "fit2")], "not one of the run's training frames")
    # the same frame with its box given explicitly
    (tmp_path / "one.txt").write_text(lines[2] + "\n")
    assert main(["fit", str(run), str(other), "--out", str(tmp_path / "fit3"), "--boxes", str(tmp_path / "one.txt")]) == 0
    # in-betweens of two original frames, composited back into the footage
    ib = tmp_path / "ib"
    assert main(["inbetween", str(run), str(tmp_path / "frames" / "f1.png"), str(tmp_path / "frames" / "f4.png"),
                 "--steps", "2", "--out", str(ib), "--format", "png,gif", "--no-nearest"]) == 0
    comp = sorted((ib / "composite").iterdir())
    assert len(comp) == 4 and (ib / "composite.gif").exists() and len(list((ib / "frames").iterdir())) == 4
    from neuralpuppet.utils.io import read_image

    first = read_image(comp[0])[..., :3]
    assert first.shape == (2 * S, 2 * S, 3)
    orig = read_image(tmp_path / "frames" / "f1.png")[..., :3]
    # away from both keyframes' boxes (f1 at (4, 17), f4 at (16, 8), S x S) the footage is untouched
    away = np.ones((2 * S, 2 * S), bool)
    for ox, oy in ((4, 17), (16, 8)):
        away[max(0, oy - 4):oy + S + 4, max(0, ox - 4):ox + S + 4] = False
    np.testing.assert_array_equal(first[away], orig[away])
    assert json.loads((ib / "inbetween.json").read_text())["in_the_wild"] is True
    fails(["inbetween", str(run), str(other), str(tmp_path / "frames" / "f4.png"), "--out", str(tmp_path / "ib2")],
          "not one of the run's training frames")
    # evaluate: the test fits composited back into the original footage
    rep = tmp_path / "report"
    assert main(["evaluate", str(run), "--out", str(rep), "--no-dae", "--flow", "dis", "--quiet"]) == 0
    res = json.loads((rep / "results.json").read_text())
    assert "composited back" in res["in_the_wild"]["note"]
    sheet = read_image(rep / "sheet_in_frame.png")
    assert sheet.shape[1] >= 2 * 2 * S  # original | composite, each at least the 64 px frame


def test_interpolated_crop_moves_the_box_linearly():
    from neuralpuppet.wild.crops import interpolate_transforms

    a = CanvasTransform(1.0, (-4.0, -17.0), 32)  # box (4, 17, 32, 32)
    b = CanvasTransform(0.5, (-8.0, -4.0), 32)  # box (16, 8, 64, 64)
    for t, want in ((0.0, a), (1.0, b)):
        got = interpolate_transforms(a, b, t)
        assert got.scale == pytest.approx(want.scale) and got.offset == pytest.approx(want.offset)
    mid = interpolate_transforms(a, b, 0.5)
    # box side 48, centre halfway between (20, 33) and (48, 40)
    assert 32 / mid.scale == pytest.approx(48.0)
    np.testing.assert_allclose(mid.to_original(np.array([[16.0, 16.0]]))[0], [34.0, 36.5])


def test_remove_character_paints_out_the_coverage_only():
    from neuralpuppet.wild.crops import remove_character

    frame = np.zeros((40, 50, 3), np.uint8)
    frame[:] = (30, 120, 200)
    frame[10:20, 10:20] = (250, 10, 10)  # the character
    cover = np.zeros((16, 16), np.float32)
    cover[5:15, 5:15] = 1.0  # canvas -> frame: offset (5, 5) px, scale 1
    plate = remove_character(frame, cover, CanvasTransform(1.0, (-5.0, -5.0), 16), grow_px=1)
    # the character is gone (filled from the surrounding colour), the rest is untouched
    assert np.abs(plate[12:18, 12:18].astype(int) - (30, 120, 200)).max() <= 12
    np.testing.assert_array_equal(plate[30:], frame[30:])
