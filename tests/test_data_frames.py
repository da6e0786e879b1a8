"""neuralpuppet.data.frames: every format, the shared transform, bad input."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from neuralpuppet.data.frames import (
    CanvasTransform,
    FrameWarning,
    SheetGrid,
    fit_transform,
    load_frames,
    parse_sheet_grid,
    to_tensor,
)
from neuralpuppet.errors import InputError

RED = (220, 30, 30)


def sprite(w=40, h=30, dot=(10, 12), alpha=True, bg=(255, 255, 255)) -> np.ndarray:
    """A blue ellipse on transparent (or ``bg``) with a red 2x2 dot whose centre is ``dot`` (x, y)."""
    import cv2

    img = np.zeros((h, w, 4), np.uint8)
    if not alpha:
        img[..., :3] = bg
        img[..., 3] = 255
    cv2.ellipse(img, (w // 2, h // 2), (w // 3, h // 3), 0, 0, 360, (40, 60, 200, 255), -1)
    x, y = dot
    img[int(y) - 1:int(y) + 1, int(x) - 1:int(x) + 1] = (*RED, 255)
    return img if alpha else img[..., :3]


def red_centroid(img: np.ndarray) -> np.ndarray:
    r, g, b = (img[..., i].astype(int) for i in range(3))
    w = np.clip((r - g - 60) / 100.0, 0, 1) * (b < 120)
    ys, xs = np.mgrid[0:img.shape[0], 0:img.shape[1]] + 0.5
    return np.array([(w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()])


# ---- formats ----------------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", ["RGBA", "RGB", "P", "P_opaque", "L", "JPEG", "WEBP"])
def test_folder_formats(tmp_path, fmt):
    for i in range(3):
        rgba = sprite(dot=(10 + i, 12))
        im = Image.fromarray(rgba)
        if fmt == "RGBA":
            im.save(tmp_path / f"f{i}.png")
        elif fmt == "RGB":
            Image.fromarray(sprite(alpha=False)).save(tmp_path / f"f{i}.png")
        elif fmt == "P":
            im.convert("RGBA").quantize(16).save(tmp_path / f"f{i}.png")
        elif fmt == "P_opaque":
            Image.fromarray(sprite(alpha=False)).quantize(16).save(tmp_path / f"f{i}.png")
        elif fmt == "L":
            Image.fromarray(sprite(alpha=False)).convert("L").save(tmp_path / f"f{i}.png")
        elif fmt == "JPEG":
            Image.fromarray(sprite(alpha=False)).save(tmp_path / f"f{i}.jpg", quality=95)
        else:
            im.save(tmp_path / f"f{i}.webp", lossless=True)
    fs = load_frames(tmp_path, canvas_size=32)
    assert fs.images.shape == (3, 32, 32, 3) and fs.images.dtype == np.uint8
    assert fs.masks.shape == (3, 32, 32)
    assert fs.source_sizes == ((40, 30),) * 3
    assert fs.names[0].startswith("f0")
    expected = "alpha" if fmt in ("RGBA", "P", "WEBP") else "estimated"  # P: transparent index
    assert set(fs.mask_sources) == {expected}
    # the character is foreground, the corners background, whichever way the mask was made
    assert fs.masks[:, 16, 16].min() > 200 and fs.masks[:, 0, 0].max() < 30
    assert (fs.images[:, 0, 0] > 240).all()


def test_natural_order(tmp_path):
    for i in (10, 2, 1):
        Image.fromarray(sprite()).save(tmp_path / f"frame{i}.png")
    assert load_frames(tmp_path, canvas_size=16).names == ("frame1.png", "frame2.png", "frame10.png")


def test_video_mp4(tmp_path):
    import imageio.v3 as iio

    frames = np.stack([sprite(48, 32, dot=(10 + 2 * i, 12), alpha=False) for i in range(4)])
    path = tmp_path / "clip.mp4"
    iio.imwrite(path, frames, plugin="FFMPEG", fps=5, macro_block_size=1, quality=10)
    fs = load_frames(path, canvas_size=32)
    assert len(fs) == 4 and fs.names[0] == "clip.mp4#0000"
    assert fs.source_sizes[0] == (48, 32)
    assert set(fs.mask_sources) == {"estimated"}


def test_animated_gif(tmp_path):
    ims = [Image.fromarray(sprite(dot=(10 + 3 * i, 12), alpha=False)) for i in range(3)]
    ims[0].save(tmp_path / "anim.gif", save_all=True, append_images=ims[1:], duration=100)
    fs = load_frames(tmp_path / "anim.gif", canvas_size=32)
    assert len(fs) == 3 and fs.names[2] == "anim.gif#0002"
    # the red dot moves right across the frames
    xs = [red_centroid(im)[0] for im in fs.images]
    assert xs[0] < xs[1] < xs[2]


def make_sheet(rows=2, cols=3, cw=20, ch=16, empty=((1, 2),)):
    sheet = np.zeros((rows * ch, cols * cw, 4), np.uint8)
    for r in range(rows):
        for c in range(cols):
            if (r, c) not in empty:
                sheet[r * ch:(r + 1) * ch, c * cw:(c + 1) * cw] = sprite(cw, ch, dot=(5 + c, 6 + r))
    return sheet


@pytest.mark.parametrize("grid", [(2, 3), "2x3", "cell:20x16", SheetGrid(cell_w=20, cell_h=16)])
def test_sprite_sheet(tmp_path, grid):
    Image.fromarray(make_sheet()).save(tmp_path / "sheet.png")
    fs = load_frames(tmp_path / "sheet.png", canvas_size=32, sheet_grid=grid)
    assert len(fs) == 5  # one empty cell skipped
    assert "sheet.png[r1c2]" not in fs.names and "sheet.png[r1c1]" in fs.names
    assert fs.source_sizes == ((20, 16),) * 5
    assert fs.origins[fs.names.index("sheet.png[r1c1]")] == (20, 16)


def test_square_cell_int():
    assert parse_sheet_grid(16) == SheetGrid(cell_w=16, cell_h=16)


# ---- the shared transform ----------------------------------------------------------------------
def test_known_point_maps_back(tmp_path):
    """Frames of different sizes: a dot at a known original pixel maps back to it."""
    dots = [(10.0, 12.0), (30.0, 20.0), (50.0, 40.0)]
    sizes = [(40, 30), (64, 48), (80, 60)]
    for i, ((w, h), d) in enumerate(zip(sizes, dots)):
        Image.fromarray(sprite(w, h, dot=d)).save(tmp_path / f"f{i}.png")
    fs = load_frames(tmp_path, canvas_size=64)
    assert len({fs.transform.scale}) == 1 and fs.source_sizes == tuple(sizes)
    for i, d in enumerate(dots):
        found = fs.transform.to_original(red_centroid(fs.images[i])[None])[0]
        np.testing.assert_allclose(found, d, atol=0.75)  # dot centre: the corner shared by 4 pixels


def test_same_scale_across_frames(tmp_path):
    small, big = sprite(40, 30), sprite(80, 60)
    Image.fromarray(small).save(tmp_path / "a.png")
    Image.fromarray(big).save(tmp_path / "b.png")
    fs = load_frames(tmp_path, canvas_size=64)
    area = (fs.masks > 127).sum(axis=(1, 2))
    assert 3.0 < area[1] / area[0] < 5.0  # twice the size -> four times the area


def test_apply_image_matches_loaded_frame(tmp_path):
    ref = sprite(40, 30)
    Image.fromarray(ref).save(tmp_path / "a.png")
    Image.fromarray(sprite(40, 30, dot=(30, 20))).save(tmp_path / "b.png")
    fs = load_frames(tmp_path, canvas_size=48)
    warped = fs.transform.apply_image(ref)
    assert warped.shape == (48, 48, 4)
    np.testing.assert_array_equal(warped[..., 3], fs.masks[0])


def test_large_downscale_is_antialiased():
    stripes = np.zeros((400, 400, 3), np.uint8)
    stripes[:, ::2] = 255  # 1-pixel stripes: point sampling would give pure black/white
    t = fit_transform([(400, 400)], 40, margin=0.0)
    out = t.apply_image(stripes)
    assert abs(out[5:-5, 5:-5, :3].astype(float).mean() - 127.5) < 3
    assert out[5:-5, 5:-5, :3].std() < 10


def test_fit_transform_box():
    t = fit_transform([(10, 20, 30, 60), (0, 30, 20, 40)], canvas_size=100, margin=0.1)
    np.testing.assert_allclose(t.to_canvas([[0, 20], [30, 60]]), [[10 + 80 * 0.125, 10], [90 - 80 * 0.125, 90]])


@settings(max_examples=30, deadline=None)
@given(st.floats(0.1, 10), st.floats(-100, 100), st.floats(-100, 100),
       st.lists(st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)), min_size=1, max_size=5))
def test_transform_round_trip(scale, ox, oy, pts):
    t = CanvasTransform(scale=scale, offset=(ox, oy), canvas_size=64)
    p = np.asarray(pts)
    np.testing.assert_allclose(t.to_original(t.to_canvas(p)), p, atol=1e-6)
    assert CanvasTransform.from_dict(t.to_dict()) == t


def test_to_tensor(tmp_path):
    Image.fromarray(sprite()).save(tmp_path / "a.png")
    fs = load_frames(tmp_path, canvas_size=16)
    img, m = to_tensor(fs)
    assert img.shape == (1, 3, 16, 16) and m.shape == (1, 1, 16, 16)
    assert str(img.dtype) == "torch.float32" and 0 <= float(img.min()) and float(img.max()) <= 1


def test_background_colour(tmp_path):
    Image.fromarray(sprite()).save(tmp_path / "a.png")
    fs = load_frames(tmp_path, canvas_size=16, background=(0, 255, 0))
    assert tuple(fs.images[0, 0, 0]) == (0, 255, 0)


# ---- bad input ------------------------------------------------------------------------------------
def test_empty_folder(tmp_path):
    with pytest.raises(InputError, match="holds no files"):
        load_frames(tmp_path)


def test_missing_source(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        load_frames(tmp_path / "nope")


def test_non_image_skipped_with_warning(tmp_path):
    Image.fromarray(sprite()).save(tmp_path / "a.png")
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "broken.png").write_bytes(b"\x89PNG not really")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fs = load_frames(tmp_path, canvas_size=16)
    assert fs.names == ("a.png",)
    messages = [str(w.message) for w in caught if issubclass(w.category, FrameWarning)]
    assert any("notes.txt" in m for m in messages) and any("broken.png" in m for m in messages)


def test_only_non_images(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.warns(FrameWarning), pytest.raises(InputError, match="no readable image"):
        load_frames(tmp_path)


def test_video_without_frames(tmp_path, monkeypatch):
    import neuralpuppet.data.readers as readers

    path = tmp_path / "empty.mp4"
    path.write_bytes(b"")
    monkeypatch.setattr(readers, "_iter_video", lambda p: iter(()))
    with pytest.raises(InputError, match="yields no frames"):
        load_frames(path)


def test_unreadable_video(tmp_path):
    path = tmp_path / "bad.mp4"
    path.write_bytes(b"this is not a video")
    with pytest.raises(InputError, match="bad.mp4: cannot read frames"):
        load_frames(path)


@pytest.mark.parametrize("grid, match", [((3, 3), "3 rows x 3 columns does not divide the 60x32"),
                                         ("cell:25x16", "cells of 25x16 do not divide")])
def test_grid_does_not_divide(tmp_path, grid, match):
    Image.fromarray(make_sheet()).save(tmp_path / "sheet.png")
    with pytest.raises(InputError, match=match):
        load_frames(tmp_path / "sheet.png", sheet_grid=grid)


def test_sheet_of_empty_cells(tmp_path):
    Image.fromarray(np.zeros((32, 32, 4), np.uint8)).save(tmp_path / "sheet.png")
    with pytest.raises(InputError, match="only empty cells"):
        load_frames(tmp_path / "sheet.png", sheet_grid=(2, 2))


@pytest.mark.parametrize("bad", ["3", "ax2", "cell:", (0, 2), "0x2"])
def test_bad_grid_spec(bad):
    with pytest.raises(InputError):
        parse_sheet_grid(bad)


def test_bad_arguments(tmp_path):
    Image.fromarray(sprite()).save(tmp_path / "a.png")
    with pytest.raises(InputError, match="background"):
        load_frames(tmp_path, background=(300, 0, 0))
    with pytest.raises(InputError, match="canvas size"):
        load_frames(tmp_path, canvas_size=2)
    with pytest.raises(InputError, match="margin"):
        fit_transform([(10, 10)], 32, margin=0.6)


def test_load_frames_with_given_transform_matches_training_placement(tmp_path):
    """New frames of the same footage, loaded with a run's transform, land where the originals did."""
    import numpy as np
    from PIL import Image

    from neuralpuppet.data.frames import load_frames

    for i in range(3):
        img = np.zeros((40, 60, 4), np.uint8)
        img[10 + i:20 + i, 5 + 3 * i:25 + 3 * i] = (200, 30, 30, 255)
        Image.fromarray(img).save(tmp_path / f"f{i}.png")
    full = load_frames(tmp_path, canvas_size=32)
    one = load_frames(tmp_path / "f1.png", canvas_size=32, transform=full.transform)
    assert one.transform == full.transform
    np.testing.assert_array_equal(one.images[0], full.images[1])
    np.testing.assert_array_equal(one.masks[0], full.masks[1])
