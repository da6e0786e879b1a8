"""puppet.sources: label maps (integer and colour), mask folders, PSD, ORA; their bad inputs."""

from __future__ import annotations

import json
import warnings
import zipfile

import numpy as np
import pytest
from PIL import Image

from neuralpuppet.errors import InputError
from neuralpuppet.puppet.build import build_puppet
from neuralpuppet.puppet.examples import toy_character
from neuralpuppet.puppet.sources import parse_order, read_parts, write_ora

S = 64


@pytest.fixture(scope="module")
def toy():
    return toy_character(S)


def _png(path, arr):
    Image.fromarray(arr).save(path)
    return path


def _names(toy):
    return [n for n, _ in toy[1]]


def _check(src, toy, textures=False, exact_masks=True):
    ref, parts, tex = toy
    assert [l.name for l in src.parts] == [n for n, _ in parts]
    for l, (_, m), t in zip(src.parts, parts, tex):
        if exact_masks:
            assert np.array_equal(l.mask, m), l.name
        assert (l.texture is not None) == textures
        if textures:
            assert np.array_equal(l.texture, t)
    assert src.reference.shape == (S, S, 4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p = build_puppet(src)
    assert p.part_names == tuple(n for n, _ in parts)
    return p


# ---- label maps ------------------------------------------------------------------------------


def _labels(toy):
    lab = np.zeros((S, S), np.uint8)
    for i, (_, m) in enumerate(toy[1]):
        lab[m] = i + 1
    return lab


def test_integer_label_map_with_order(tmp_path, toy):
    ref = _png(tmp_path / "ref.png", toy[0])
    lab = _png(tmp_path / "labels.png", _labels(toy))
    src = read_parts(lab, ref, parse_order(",".join(_names(toy))))
    assert src.kind == "labelmap" and src.modal
    visible = _labels(toy)
    for i, l in enumerate(src.parts):
        assert np.array_equal(l.mask, visible == i + 1)
    p = _check(src, toy, exact_masks=False)
    assert len(p.joints) >= 5  # label-map parts grow under the front parts and overlap


def test_integer_label_map_with_sidecar_and_16_bit(tmp_path, toy):
    ref = _png(tmp_path / "ref.png", toy[0])
    lab16 = _labels(toy).astype(np.uint16) * 1000
    Image.fromarray(lab16).save(tmp_path / "labels.png")
    (tmp_path / "labels.json").write_text(json.dumps({"parts": [{"name": n, "label": 1000 * (i + 1)} for i, n in enumerate(_names(toy))]}))
    src = read_parts(tmp_path / "labels.png", ref)
    assert [l.name for l in src.parts] == _names(toy)


def test_colour_label_map(tmp_path, toy):
    ref = _png(tmp_path / "ref.png", toy[0])
    colours = [(30 * i + 20, 250 - 30 * i, (70 * i) % 256) for i in range(len(toy[1]))]
    img = np.zeros((S, S, 4), np.uint8)
    for (_, m), c in zip(toy[1], colours):
        img[m] = (*c, 255)
    _png(tmp_path / "labels.png", img)
    order = ",".join(f"{n}=#{c[0]:02x}{c[1]:02x}{c[2]:02x}" for n, c in zip(_names(toy), colours))
    src = read_parts(tmp_path / "labels.png", ref, parse_order(order))
    assert [l.name for l in src.parts] == _names(toy)
    assert np.array_equal(src.parts[0].mask, _labels(toy) == 1)
    # the same through a sidecar, draw order from --order names only
    (tmp_path / "labels.json").write_text(json.dumps({"parts": [{"name": n, "color": list(c)} for n, c in zip(_names(toy), colours)]}))
    src2 = read_parts(tmp_path / "labels.png", ref, parse_order(",".join(reversed(_names(toy)))))
    assert [l.name for l in src2.parts] == list(reversed(_names(toy)))


def test_label_map_errors(tmp_path, toy):
    ref = _png(tmp_path / "ref.png", toy[0])
    lab = _png(tmp_path / "labels.png", _labels(toy))
    with pytest.raises(InputError, match=r"labels.png: label 8 .*has no part name: 7 names"):
        read_parts(lab, ref, parse_order(",".join(_names(toy)[:7])))
    with pytest.raises(InputError, match=r"labels.png: an integer label map needs part names"):
        read_parts(lab, ref, None)
    img = np.zeros((S, S, 3), np.uint8)
    img[toy[1][3][1]] = (255, 0, 0)
    img[toy[1][5][1]] = (1, 2, 3)
    col = _png(tmp_path / "col.png", img)
    with pytest.raises(InputError, match=r"col.png: 1 label colour\(s\) not named in the order: #010203"):
        read_parts(col, ref, parse_order("torso=#ff0000"))
    small = _png(tmp_path / "small.png", np.zeros((S // 2, S), np.uint8))
    with pytest.raises(InputError, match=r"small.png: label map is 64x32 but the image is 64x64"):
        read_parts(small, ref, parse_order("a"))
    with pytest.raises(InputError, match="given twice"):
        parse_order("a,b,a")


# ---- mask folders ----------------------------------------------------------------------------


def _mask_folder(tmp_path, toy, prefix=True):
    d = tmp_path / "masks"
    d.mkdir()
    for i, (n, m) in enumerate(toy[1]):
        _png(d / (f"{i:02d}_{n}.png" if prefix else f"{n}.png"), (m * 255).astype(np.uint8))
    return d


def test_mask_folder_numeric_prefix(tmp_path, toy):
    ref = _png(tmp_path / "ref.png", toy[0])
    src = read_parts(_mask_folder(tmp_path, toy), ref)
    assert src.kind == "maskdir" and not src.modal
    _check(src, toy)


def test_mask_folder_with_order_and_rgba_masks(tmp_path, toy):
    ref = _png(tmp_path / "ref.png", toy[0])
    d = tmp_path / "masks"
    d.mkdir()
    for n, m in toy[1]:
        rgba = np.zeros((S, S, 4), np.uint8)
        rgba[m] = (10, 20, 30, 255)
        _png(d / f"{n}.png", rgba)
    _check(read_parts(d, ref, parse_order(",".join(_names(toy)))), toy)


def test_mask_folder_errors(tmp_path, toy):
    ref = _png(tmp_path / "ref.png", toy[0])
    d = _mask_folder(tmp_path, toy, prefix=False)
    with pytest.raises(InputError, match="cannot tell the draw order"):
        read_parts(d, ref)
    with pytest.raises(InputError, match=r"this mask is not in --order"):
        read_parts(d, ref, parse_order(",".join(_names(toy)[:-1])))
    with pytest.raises(InputError, match=r"no mask file for part 'wing'"):
        read_parts(d, ref, parse_order(",".join(_names(toy) + ["wing"])))
    _png(d / "torso.png", np.zeros((10, 10), np.uint8))
    with pytest.raises(InputError, match=r"torso.png: mask is 10x10 but the image is 64x64"):
        read_parts(d, ref, parse_order(",".join(_names(toy))))
    with pytest.raises(InputError, match=r"--image is required"):
        read_parts(d, None)


# ---- images ----------------------------------------------------------------------------------


def test_missing_and_corrupt_reference(tmp_path, toy):
    lab = _png(tmp_path / "labels.png", _labels(toy))
    with pytest.raises(InputError, match=r"nope.png: file not found"):
        read_parts(lab, tmp_path / "nope.png", parse_order(",".join(_names(toy))))
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(InputError, match=r"bad.png: not a readable image"):
        read_parts(lab, bad, parse_order(",".join(_names(toy))))
    with pytest.raises(InputError, match=r"missing.png: parts file or folder not found"):
        read_parts(tmp_path / "missing.png", bad)


# ---- PSD -------------------------------------------------------------------------------------


def _write_psd(path, layers, size):
    from psd_tools import PSDImage
    from psd_tools.api.layers import PixelLayer

    psd = PSDImage.new("RGBA", size)
    for name, arr in layers:
        psd.append(PixelLayer.frompil(Image.fromarray(arr), psd, name))
    psd.save(path)
    return path


def test_psd_layers_are_parts(tmp_path, toy):
    ref, parts, tex = toy
    path = _write_psd(tmp_path / "char.psd", [(n, t) for (n, _), t in zip(parts, tex)], (S, S))
    src = read_parts(path)  # no --image: the composite is the reference
    assert src.kind == "psd"
    p = _check(src, toy, textures=True)
    opaque = ref[..., 3] > 0
    assert np.array_equal(src.reference[..., 3] > 0, opaque)
    assert np.abs(src.reference[opaque].astype(int) - ref[opaque].astype(int)).max() <= 1
    assert len(p.joints) >= 5


def test_psd_without_pixel_layers(tmp_path):
    from psd_tools import PSDImage

    PSDImage.new("RGBA", (16, 16)).save(tmp_path / "empty.psd")
    with pytest.raises(InputError, match=r"empty.psd: no pixel layers"):
        read_parts(tmp_path / "empty.psd")
    (tmp_path / "bad.psd").write_bytes(b"8BPS not really")
    with pytest.raises(InputError, match=r"bad.psd: not a readable PSD file"):
        read_parts(tmp_path / "bad.psd")


# ---- ORA -------------------------------------------------------------------------------------


def test_ora_written_by_hand(tmp_path, toy):
    """A hand-made ORA: nested stack, layer offsets, a hidden layer, top layer first."""
    ref, parts, tex = toy
    path = tmp_path / "char.ora"
    entries = []
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("mimetype", "image/openraster")
        for i, ((n, m), t) in enumerate(zip(parts, tex)):
            ys, xs = np.nonzero(m)
            y0, x0 = ys.min(), xs.min()
            crop = t[y0 : ys.max() + 1, x0 : xs.max() + 1]
            import io

            buf = io.BytesIO()
            Image.fromarray(crop).save(buf, format="PNG")
            zf.writestr(f"data/{n}.png", buf.getvalue())
            entries.append(f'<layer name="{n}" src="data/{n}.png" x="{x0}" y="{y0}"/>')
        buf = io.BytesIO()
        Image.fromarray(np.full((S, S, 4), 255, np.uint8)).save(buf, format="PNG")
        zf.writestr("data/sketch.png", buf.getvalue())
        top_first = entries[::-1]
        xml = (
            f'<?xml version="1.0"?><image w="{S}" h="{S}"><stack>'
            f'<layer name="sketch" src="data/sketch.png" visibility="hidden"/>'
            f"{''.join(top_first[:3])}<stack name='body'>{''.join(top_first[3:])}</stack>"
            f"</stack></image>"
        )
        zf.writestr("stack.xml", xml)
    src = read_parts(path)
    assert src.kind == "ora"
    assert any("hidden layer" in w for w in src.warnings)
    _check(src, toy, textures=True)
    assert np.array_equal(src.reference, ref)  # no mergedimage.png: composite of the layers


def test_ora_round_trip_with_write_ora(tmp_path, toy):
    ref, parts, tex = toy
    path = write_ora(tmp_path / "c.ora", [(n, t) for (n, _), t in zip(parts, tex)])
    _check(read_parts(path, _png(tmp_path / "ref.png", ref)), toy, textures=True)


def test_ora_errors(tmp_path):
    with zipfile.ZipFile(tmp_path / "empty.ora", "w") as zf:
        zf.writestr("mimetype", "image/openraster")
        zf.writestr("stack.xml", '<image w="8" h="8"><stack></stack></image>')
    with pytest.raises(InputError, match=r"empty.ora: no pixel layers"):
        read_parts(tmp_path / "empty.ora")
    (tmp_path / "bad.ora").write_bytes(b"not a zip")
    with pytest.raises(InputError, match=r"bad.ora: not a readable OpenRaster file"):
        read_parts(tmp_path / "bad.ora")
    with zipfile.ZipFile(tmp_path / "noxml.ora", "w") as zf:
        zf.writestr("mimetype", "image/openraster")
    with pytest.raises(InputError, match=r"noxml.ora: not an OpenRaster file \(no stack.xml"):
        read_parts(tmp_path / "noxml.ora")
