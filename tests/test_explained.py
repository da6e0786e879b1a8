"""How well a fit explains its frame (deform/explained.py): against a slow loop reference, on
known images, and on a puppet's own renderings moved in ways no deformation explains."""

import numpy as np
import pytest
import torch

from neuralpuppet.deform import explained as X


def _slow_unexplained(rendered, coverage, image, mask):
    """Per-pixel loops: the box blur (clipped at the border, mean over the pixels inside), the
    union of the silhouettes, and the per-channel tolerance."""
    C, H, W = image.shape
    k = X.blur_side(W)
    r = k // 2

    def blur(a):
        out = np.zeros_like(a)
        for c in range(C):
            for y in range(H):
                for x in range(W):
                    win = a[c, max(0, y - r):y + r + 1, max(0, x - r):x + r + 1]
                    out[c, y, x] = win.mean()
        return out

    br, bi = blur(rendered), blur(image)
    bad = union = 0
    for y in range(H):
        for x in range(W):
            if mask[0, y, x] > 0.5 or coverage[0, y, x] > 0.5:
                union += 1
                if max(abs(br[c, y, x] - bi[c, y, x]) for c in range(C)) > X.COLOUR_TOLERANCE:
                    bad += 1
    return bad / max(union, 1)


def _square(S, y0, y1, x0, x1, colour):
    img = np.ones((3, S, S), np.float32)
    m = np.zeros((1, S, S), np.float32)
    img[:, y0:y1, x0:x1] = np.asarray(colour, np.float32)[:, None, None]
    m[:, y0:y1, x0:x1] = 1
    return img, m


def test_matches_slow_reference():
    rng = np.random.default_rng(0)
    S = 24
    for trial in range(3):
        a, ma = _square(S, 3 + trial, 15, 4, 14 + trial, rng.random(3))
        b, mb = _square(S, 6, 20 - trial, 7 + trial, 18, rng.random(3))
        b += rng.normal(0, 0.05, b.shape).astype(np.float32)
        frac, iou, bad = X.unexplained_fraction(*(torch.as_tensor(v[None]) for v in (a, ma, b, mb)))
        assert frac[0] == pytest.approx(_slow_unexplained(a, ma, b, mb), abs=1e-12)
        inter = ((ma > 0.5) & (mb > 0.5)).sum()
        assert iou[0] == pytest.approx(inter / ((ma > 0.5) | (mb > 0.5)).sum())
        assert bad.shape == (1, S, S) and bad.sum() == round(frac[0] * ((ma > 0.5) | (mb > 0.5)).sum())


def test_known_fractions():
    S = 64
    a, ma = _square(S, 10, 40, 10, 40, (0.2, 0.3, 0.8))
    t = [torch.as_tensor(v[None]) for v in (a, ma)]
    assert X.unexplained_fraction(t[0], t[1], t[0], t[1])[0][0] == 0.0  # a perfect fit
    b, mb = _square(S, 44, 60, 44, 60, (0.2, 0.3, 0.8))  # disjoint: nothing explained
    frac, iou, _ = X.unexplained_fraction(t[0], t[1], torch.as_tensor(b[None]), torch.as_tensor(mb[None]))
    assert frac[0] == 1.0 and iou[0] == 0.0
    # an empty frame and an empty rendering: nothing to explain
    e = torch.ones(1, 3, S, S), torch.zeros(1, 1, S, S)
    frac, iou, _ = X.unexplained_fraction(e[0], e[1], e[0], e[1])
    assert frac[0] == 0.0 and iou[0] == 1.0


def test_scale_does_not_change_the_fraction():
    """The same pair of figures at 64 and at 128 px (the blur follows the canvas)."""
    fr = []
    for S in (64, 128):
        s = S // 64
        a, ma = _square(S, 8 * s, 40 * s, 8 * s, 30 * s, (0.9, 0.1, 0.1))
        b, mb = _square(S, 8 * s, 40 * s, 16 * s, 38 * s, (0.9, 0.1, 0.1))
        fr.append(X.unexplained_fraction(*(torch.as_tensor(v[None]) for v in (a, ma, b, mb)))[0][0])
    assert fr[0] == pytest.approx(fr[1], abs=0.03) and 0.3 < fr[0] < 0.8


def test_flag_limit():
    assert X.flag_limit(None) == X.ABSOLUTE_LIMIT
    assert X.flag_limit(np.zeros(0)) == X.ABSOLUTE_LIMIT
    assert X.flag_limit(np.full(10, 0.01)) == X.ABSOLUTE_LIMIT  # a puppet that explains its frames
    worse = np.linspace(0.05, 0.2, 11)  # one that explains less of its frames
    assert X.flag_limit(worse) == pytest.approx(X.RELATIVE_LIMIT * np.percentile(worse, 90))
    assert X.ABSOLUTE_LIMIT < X.flag_limit(worse) < X.UPPER_LIMIT
    assert X.flag_limit(np.full(10, 0.9)) == X.UPPER_LIMIT  # an untrained network: half unexplained is flagged


def test_puppet_explains_its_own_poses_not_a_flip(free_hand_model, one_thread):
    """The rest pose explains its own rendering; the same rendering mirrored or moved away
    (no deformation of the fit explains it) is flagged; moving the hand alone leaves the hand's
    share of the figure unexplained."""
    model = free_hand_model
    rest = model.rest_pose(1)
    with torch.no_grad():
        out = model.render(rest)
    img, cov = out.rgb, (out.mask > 0.5).float()
    frames = torch.cat([img, img.flip(-1), img.roll(20, -1)])
    masks = torch.cat([cov, cov.flip(-1), cov.roll(20, -1)])
    ex = X.explain_fits(model, rest.expand(3, -1, -1), frames, masks, X.ABSOLUTE_LIMIT)
    assert ex.unexplained[0] == 0.0 and not ex.flagged[0]
    assert ex.flagged[1] and ex.flagged[2]
    assert ex.record(1)["flagged"] is True and set(ex.record(0)) == {"unexplained", "coverage_iou", "flagged", "flag_limit"}
    # the hand moved 6 px down in the frame, the fit at rest: about the hand's share is unexplained
    hand = torch.as_tensor(model.puppet.vertex_part == model.puppet.part_names.index("hand"))
    moved = rest.clone()
    moved[0, hand, 1] += 6.0 / model.canvas_size
    with torch.no_grad():
        o2 = model.render(moved)
    ex2 = X.explain_fits(model, rest, o2.rgb, (o2.mask > 0.5).float(), X.ABSOLUTE_LIMIT)
    union = ((o2.mask > 0.5) | (out.mask > 0.5)).sum().item()
    hand_px = 2 * 8 * 8  # the hand, at both places
    assert 0.5 * hand_px / union < ex2.unexplained[0] < 1.5 * hand_px / union


def test_training_limit_of_a_run(tiny_model, tiny_run, one_thread):
    from neuralpuppet.data.frames import to_tensor
    from neuralpuppet.data.split import read_manifest

    man = read_manifest(tiny_run["dir"])
    images, masks = to_tensor(man.load_frames())
    limit = X.training_limit(tiny_model, images, masks, man.train)
    assert X.ABSOLUTE_LIMIT <= limit <= X.UPPER_LIMIT
    assert X.training_limit(tiny_model, images, masks, np.zeros(0, np.int64)) == X.ABSOLUTE_LIMIT


def test_fit_reports_the_frames_it_cannot_explain(tiny_run, tmp_path, capsys, one_thread):
    """`fit` writes each frame's figures in fit.json and warns, in one line, about a frame that
    shows a figure the puppet does not have (a disc of a colour the puppet lacks)."""
    import json

    from PIL import Image

    from neuralpuppet.cli import main

    frame = sorted(tiny_run["frames"].glob("*.png"))[0]
    img = np.asarray(Image.open(frame).convert("RGBA")).copy()
    H, W = img.shape[:2]
    yy, xx = np.mgrid[:H, :W]
    disc = np.zeros_like(img)
    disc[(yy - H / 2) ** 2 + (xx - W / 2) ** 2 < (0.3 * H) ** 2] = (20, 200, 230, 255)
    odd = tmp_path / "odd.png"
    Image.fromarray(disc).save(odd)
    capsys.readouterr()
    assert main(["fit", str(tiny_run["dir"]), str(frame), str(odd), "--out", str(tmp_path / "fit"),
                 "--fit-mode", "none"]) == 0
    err = capsys.readouterr().err
    recs = json.loads((tmp_path / "fit" / "fit.json").read_text())["frames"]
    a, b = recs[0]["explained"], recs[1]["explained"]
    assert b["flagged"] and b["unexplained"] > 0.9 and a["unexplained"] < b["unexplained"]
    assert a["flag_limit"] == b["flag_limit"] and X.ABSOLUTE_LIMIT <= a["flag_limit"] <= X.UPPER_LIMIT
    warns = [ln for ln in err.splitlines() if "cannot explain" in ln]
    assert len(warns) == 1 + a["flagged"] and "odd.png" in warns[-1] and "Traceback" not in err
