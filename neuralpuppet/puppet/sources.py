"""Readers for the segmented reference frame a puppet is built from.

Every reader returns a :class:`PartSource`: the reference frame (H, W, 4) uint8 RGBA and the
parts back to front, each a name, an amodal mask (H, W) bool, and, for layered files, the
part's full painted texture (H, W, 4) uint8 (None otherwise).

Formats (:func:`read_parts` picks one from the path):

1. label map image: integer labels (8/16-bit grey or palette PNG; label i, counting from 1,
   is the i-th name of ``order``; 0 is background), or one flat colour per part (RGB/RGBA;
   colours are named in a sidecar ``<labels>.json`` or as ``name=#rrggbb`` in ``order``;
   transparent pixels and unnamed black or white are background). Sidecar, all keys
   optional but the parts::

       {"parts": [{"name": "body", "label": 1}, {"name": "head", "color": "#ff0000"}],
        "background": "#000000"}

   (``"parts": ["body", "head"]`` also works for integer labels).
2. folder of per-part mask images: ``00_body.png``, ``01_head.png``...; the numeric prefix
   gives the draw order, or ``order`` does (names with or without the prefix).
3. layered file, ``.psd`` (psd-tools) or ``.ora`` (OpenRaster, read with zipfile): each
   visible pixel layer is one part with its texture, bottom layer first; its mask is
   alpha >= 128. The composite is the reference unless an image is given.
"""

from __future__ import annotations

import io
import json
import math
import re
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from neuralpuppet.errors import InputError
from neuralpuppet.utils.io import (IMAGE_SUFFIXES, UNREADABLE_IMAGE, atomic_path, check_image_size, open_image,
                                   read_image)

LAYERED_SUFFIXES = (".psd", ".psb", ".ora")
DEFAULT_BACKGROUND_COLOURS = ((0, 0, 0), (255, 255, 255))

#: the largest member of an OpenRaster zip read, uncompressed (its ZipInfo.file_size, checked
#: before it is read; zipfile never inflates past it). A layer PNG of the largest image this
#: tool reads (8192 x 8192) is far smaller unless it is noise; a 400 KB file can declare 400 MB.
MAX_ZIP_MEMBER_BYTES = 128 * 2 ** 20
#: the largest stack.xml read (a thousand layers take about 150 KB)
MAX_STACK_XML_BYTES = 4 * 2 ** 20
#: the most layer pixels a layered file may unpack, layers x W x H: every visible layer becomes
#: a full-canvas texture and mask (5 bytes a pixel, 1.3 GB here): 16 layers of 4096 x 4096,
#: 64 of 2048 x 2048. Checked before any layer is decoded.
MAX_LAYER_PIXELS = 2 ** 28
#: the largest reference frame a puppet is built from, W x H pixels (4096 x 4096): every part
#: is cut, cleaned and grown under the others at full size, about 75 bytes and 2 s a megapixel
#: (an 8000 x 8000 label map took 4.9 GB and 130 s). The mesh and the training canvas (at most
#: 512) need far fewer. Checked from the headers, before anything is decoded.
MAX_PUPPET_PIXELS = 4096 * 4096


def check_puppet_size(label: str, width: int, height: int) -> None:
    """Refuse a reference frame over :data:`MAX_PUPPET_PIXELS` (from its header).

    Raises:
        InputError: one line naming ``label``, the size and the limit.
    """
    if width * height > MAX_PUPPET_PIXELS:
        side = math.isqrt(MAX_PUPPET_PIXELS)
        raise InputError(f"{label}: the reference frame is {width} x {height} pixels ({width * height / 1e6:.1f} "
                         f"megapixels), more than the {side} x {side} ({MAX_PUPPET_PIXELS / 1e6:.1f} megapixels) a "
                         "puppet is built from; scale the image and its parts down (the puppet is trained on a "
                         "canvas of at most 512 x 512)")


def _header_size(path: Path) -> tuple[int, int]:
    """(W, H) of an image file from its header (nothing decoded)."""
    if not Path(path).is_file():
        raise InputError(f"{path}: file not found")
    try:
        with open_image(path) as im:
            return int(im.size[0]), int(im.size[1])
    except InputError:
        raise
    except UNREADABLE_IMAGE as exc:
        raise InputError(f"{path}: not a readable image ({exc.__class__.__name__})") from None


@dataclass
class PartLayer:
    """One part as read from the input.

    Attributes:
        name: part name (unique).
        mask: (H, W) bool amodal mask.
        texture: (H, W, 4) uint8 RGBA full painted texture, or None (then the texture
            comes from the reference frame, inpainted where it is hidden).
        origin: where it came from, for messages ("masks/01_arm.png", "char.psd layer 'arm'").
    """

    name: str
    mask: np.ndarray
    texture: np.ndarray | None
    origin: str


@dataclass
class PartSource:
    """A segmented reference frame: what :func:`neuralpuppet.puppet.build.build_puppet` takes.

    Attributes:
        kind: "labelmap", "maskdir", "psd", "ora" or "arrays".
        path: the parts file or folder ("" for arrays).
        reference: (H, W, 4) uint8 RGBA reference frame.
        parts: back to front.
        modal: True when the masks cannot overlap (a label map), so the builder may grow
            each part under the parts in front of it to create the hinge overlaps.
    """

    kind: str
    path: str
    reference: np.ndarray
    parts: list[PartLayer]
    modal: bool = False
    warnings: list[str] = field(default_factory=list)


def parse_order(text: str | None) -> list[str] | None:
    """``"body,head, arm"`` -> ``["body", "head", "arm"]`` (None stays None).

    Raises:
        InputError: an empty or repeated name.
    """
    if text is None:
        return None
    names = [t.strip() for t in text.split(",")]
    if any(not n for n in names):
        raise InputError(f"--order {text!r}: empty part name (write NAME,NAME,... back to front)")
    base = [n.split("=", 1)[0].strip() for n in names]
    dup = sorted({n for n in base if base.count(n) > 1})
    if dup:
        raise InputError(f"--order: part name {dup[0]!r} is given twice")
    return names


def read_parts(parts: str | Path, image: str | Path | None = None, order: list[str] | None = None) -> PartSource:
    """Read a segmented reference frame in any supported format (see the module docstring).

    Args:
        parts: label map image, folder of masks, ``.psd`` or ``.ora`` file.
        image: the reference frame; required except for layered files.
        order: part names back to front (for label maps and mask folders).

    Raises:
        InputError: missing or corrupt files, size mismatches, names missing from the order.
    """
    p = Path(parts)
    if not p.exists():
        raise InputError(f"{p}: parts file or folder not found")
    suffix = p.suffix.lower()
    if suffix in LAYERED_SUFFIXES and p.is_file():
        reader = read_ora if suffix == ".ora" else read_psd
        src = reader(p)
        if image is not None:
            ref = read_image(image, "RGBA")
            _check_size(Path(image), ref.shape[:2], src.reference.shape[:2], what="image", against=f"{p.name}")
            src.reference = ref
        if order is not None:
            src.parts = _reorder([(l.name, l) for l in src.parts], order, p)
        return src
    if image is None:
        raise InputError(f"{p}: --image is required with a label map or a mask folder (only PSD/ORA files carry their own image)")
    check_puppet_size(str(image), *_header_size(Path(image)))
    if p.is_file():
        check_puppet_size(str(p), *_header_size(p))
    ref = read_image(image, "RGBA")
    if p.is_dir():
        return read_mask_folder(p, ref, order)
    return read_label_map(p, ref, order)


# ---- helpers -------------------------------------------------------------------------------


def _check_size(path: Path, shape, expected, what="mask", against="the image") -> None:
    if tuple(shape) != tuple(expected):
        raise InputError(
            f"{path}: {what} is {shape[1]}x{shape[0]} but {against} is {expected[1]}x{expected[0]} (W x H); they must match"
        )


def _reorder(named: list[tuple[str, PartLayer]], order: list[str], where: Path) -> list[PartLayer]:
    by = dict(named)
    missing = [n for n in order if n not in by]
    if missing:
        raise InputError(f"{where}: no part named {missing[0]!r} (it has: {', '.join(by)})")
    extra = [n for n in by if n not in order]
    if extra:
        raise InputError(f"{where}: part {extra[0]!r} is missing from --order (list every part, back to front)")
    return [by[n] for n in order]


def _parse_colour(value, where: str) -> tuple[int, int, int]:
    if isinstance(value, str):
        s = value.strip().lstrip("#")
        if re.fullmatch(r"[0-9a-fA-F]{6}", s):
            return tuple(int(s[i : i + 2], 16) for i in (0, 2, 4))  # type: ignore[return-value]
    elif isinstance(value, (list, tuple)) and len(value) in (3, 4) and all(isinstance(v, int) for v in value):
        return tuple(int(v) for v in value[:3])  # type: ignore[return-value]
    raise InputError(f"{where}: bad colour {value!r} (write '#rrggbb' or [r, g, b])")


def _mask_from_image(arr: np.ndarray) -> np.ndarray:
    """(H, W, 4) RGBA mask image -> (H, W) bool: alpha if it is used, else brightness."""
    alpha = arr[..., 3]
    if (alpha < 255).any():
        return alpha >= 128
    g = arr[..., :3].max(-1)
    top = int(g.max())
    return g >= max(1, (top + 1) // 2)


# ---- label maps ----------------------------------------------------------------------------


def read_label_map(path: Path, reference: np.ndarray, order: list[str] | None) -> PartSource:
    raw = read_image(path, "raw")
    H, W = reference.shape[:2]
    _check_size(path, raw.shape[:2], (H, W), what="label map")
    sidecar = path.with_suffix(".json")
    spec = _read_sidecar(sidecar) if sidecar.exists() else None
    names_cli = None if order is None else [o.split("=", 1)[0].strip() for o in order]

    if raw.dtype == bool:
        raw = raw.astype(np.uint8)
    if raw.ndim == 3 and raw.shape[2] == 2:  # LA: grey labels, transparent = background
        raw = np.where(raw[..., 1] > 0, raw[..., 0], 0)
    if raw.ndim == 2:
        keys = _integer_keys(path, spec, order, sidecar)
        labels = raw.astype(np.int64)
        present = {int(v): int(c) for v, c in zip(*np.unique(labels[labels > 0], return_counts=True))}
        unknown = sorted(set(present) - set(keys.values()))
        if unknown:
            k = unknown[0]
            raise InputError(
                f"{path}: label {k} ({present[k]} px) has no part name: {len(keys)} names given "
                f"(label i is the i-th name of --order, counting from 1; 0 is background)"
            )
        named = [(n, PartLayer(n, labels == k, None, f"{path} (label {k})")) for n, k in keys.items()]
    else:
        rgb = raw[..., :3].astype(np.int64)
        opaque = raw[..., 3] > 0 if raw.shape[2] == 4 else np.ones((H, W), dtype=bool)
        keys = _colour_keys(path, spec, order, sidecar)
        code = (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]
        named_codes = {(c[0] << 16) | (c[1] << 8) | c[2]: n for n, c in keys.items()}
        if spec is not None and "background" in spec:
            bg = [_parse_colour(spec["background"], str(sidecar))]
        else:
            bg = [c for c in DEFAULT_BACKGROUND_COLOURS if ((c[0] << 16) | (c[1] << 8) | c[2]) not in named_codes]
        bg_codes = {(c[0] << 16) | (c[1] << 8) | c[2] for c in bg}
        fg = opaque & ~np.isin(code, list(bg_codes))
        vals, counts = np.unique(code[fg], return_counts=True)
        unknown = [(int(v), int(c)) for v, c in zip(vals, counts) if int(v) not in named_codes]
        if unknown:
            unknown.sort(key=lambda t: -t[1])
            shown = ", ".join(f"#{v:06x} ({c} px)" for v, c in unknown[:3])
            raise InputError(
                f"{path}: {len(unknown)} label colour(s) not named in the order: {shown}; name every colour "
                f"(name=#rrggbb in --order or in {sidecar.name}) and save the label map without anti-aliasing"
            )
        named = [
            (n, PartLayer(n, fg & (code == ((c[0] << 16) | (c[1] << 8) | c[2])), None, f"{path} (colour #{c[0]:02x}{c[1]:02x}{c[2]:02x})"))
            for n, c in keys.items()
        ]
    draw = names_cli if names_cli is not None else [n for n, _ in named]
    parts = _reorder(named, draw, path) if names_cli is not None else [l for _, l in named]
    return PartSource("labelmap", str(path), reference, parts, modal=True)


def _read_sidecar(path: Path) -> dict:
    try:
        spec = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(spec, dict) or not isinstance(spec.get("parts"), list):
        raise InputError(f"{path}: expected an object with a 'parts' list, back to front")
    return spec


def _integer_keys(path: Path, spec, order, sidecar: Path) -> dict[str, int]:
    if spec is not None:
        keys = {}
        for i, entry in enumerate(spec["parts"], start=1):
            if isinstance(entry, str):
                keys[entry] = i
            elif isinstance(entry, dict) and isinstance(entry.get("name"), str):
                lab = entry.get("label", i)
                if not isinstance(lab, int) or lab <= 0:
                    raise InputError(f"{sidecar}: part {entry['name']!r}: label must be a positive integer")
                keys[entry["name"]] = lab
            else:
                raise InputError(f"{sidecar}: parts[{i - 1}] must be a name or {{'name': ..., 'label': ...}}")
        return keys
    if order is None:
        raise InputError(
            f"{path}: an integer label map needs part names: pass --order NAME,NAME,... back to front "
            f"(label 1 is the first name) or write {sidecar.name}"
        )
    if any("=" in o for o in order):
        raise InputError(f"{path}: is an integer label map; --order takes plain names (label i is the i-th name)")
    return {n: i for i, n in enumerate(order, start=1)}


def _colour_keys(path: Path, spec, order, sidecar: Path) -> dict[str, tuple[int, int, int]]:
    keys: dict[str, tuple[int, int, int]] = {}
    if spec is not None:
        for i, entry in enumerate(spec["parts"]):
            if not (isinstance(entry, dict) and isinstance(entry.get("name"), str) and "color" in entry):
                raise InputError(f"{sidecar}: parts[{i}] must be {{'name': ..., 'color': '#rrggbb'}} for a colour label map")
            keys[entry["name"]] = _parse_colour(entry["color"], str(sidecar))
    for o in order or []:
        if "=" in o:
            n, c = o.split("=", 1)
            keys[n.strip()] = _parse_colour(c, "--order")
    if not keys:
        raise InputError(
            f"{path}: a colour label map needs each colour named: --order name=#rrggbb,... back to front, or {sidecar.name}"
        )
    names = [o.split("=", 1)[0].strip() for o in order or []]
    missing = [n for n in names if n not in keys]
    if missing:
        raise InputError(f"{path}: part {missing[0]!r} in --order has no colour (write {missing[0]}=#rrggbb)")
    return keys


# ---- mask folders --------------------------------------------------------------------------

_PREFIX = re.compile(r"^(\d+)[\s_\-.]*(.*)$")


def read_mask_folder(folder: Path, reference: np.ndarray, order: list[str] | None) -> PartSource:
    files = sorted(f for f in folder.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES and not f.name.startswith("."))
    if not files:
        raise InputError(f"{folder}: no mask images in the folder (expected 00_body.png, 01_head.png, ...)")
    H, W = reference.shape[:2]
    entries = []  # (prefix or None, name, file)
    for f in files:
        m = _PREFIX.match(f.stem)
        entries.append((int(m.group(1)), m.group(2) or f.stem, f) if m else (None, f.stem, f))
    if order is not None:
        lookup = {}
        for pre, name, f in entries:
            lookup.setdefault(name, f)
            lookup.setdefault(f.stem, f)
        missing = [n for n in order if n not in lookup]
        if missing:
            raise InputError(f"{folder}: no mask file for part {missing[0]!r} in --order (files: {', '.join(f.name for f in files)})")
        chosen = [lookup[n] for n in order]
        extra = [f for f in files if f not in chosen]
        if extra:
            raise InputError(f"{extra[0]}: this mask is not in --order (list every part back to front, or remove the file)")
        plan = list(zip(order, chosen))
    else:
        unnumbered = [f for pre, _, f in entries if pre is None]
        if unnumbered:
            raise InputError(
                f"{unnumbered[0]}: cannot tell the draw order: give --order NAME,... or prefix every file name "
                f"with its draw order (00_body.png, 01_head.png, ...)"
            )
        prefixes = [pre for pre, _, _ in entries]
        dup = sorted({p for p in prefixes if prefixes.count(p) > 1})
        if dup:
            two = [f.name for pre, _, f in entries if pre == dup[0]]
            raise InputError(f"{folder}: {two[0]} and {two[1]} have the same draw-order prefix {dup[0]}")
        names = [n for _, n, _ in entries]
        dupn = sorted({n for n in names if names.count(n) > 1})
        if dupn:
            raise InputError(f"{folder}: two mask files are named {dupn[0]!r}; part names must be unique")
        plan = [(n, f) for _, n, f in sorted(entries, key=lambda e: e[0])]
    parts = []
    for name, f in plan:
        arr = read_image(f, "RGBA")
        _check_size(f, arr.shape[:2], (H, W))
        parts.append(PartLayer(name, _mask_from_image(arr), None, str(f)))
    return PartSource("maskdir", str(folder), reference, parts)


# ---- layered files -------------------------------------------------------------------------


def _place(canvas_hw: tuple[int, int], tile: np.ndarray, left: int, top: int) -> np.ndarray:
    """Paste an (h, w, 4) tile at (left, top) into a transparent (H, W, 4) canvas, clipped."""
    H, W = canvas_hw
    out = np.zeros((H, W, 4), dtype=np.uint8)
    h, w = tile.shape[:2]
    x0, y0 = max(left, 0), max(top, 0)
    x1, y1 = min(left + w, W), min(top + h, H)
    if x1 > x0 and y1 > y0:
        out[y0:y1, x0:x1] = tile[y0 - top : y1 - top, x0 - left : x1 - left]
    return out


def _layers_to_parts(path: Path, layers: list[tuple[str, np.ndarray]]) -> list[PartLayer]:
    if not layers:
        raise InputError(f"{path}: no pixel layers (each visible pixel layer becomes one part)")
    names = [n for n, _ in layers]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"{path}: two layers are named {dup[0]!r}; rename them, part names must be unique")
    return [PartLayer(n, tex[..., 3] >= 128, tex, f"{path} layer {n!r}") for n, tex in layers]


def over(layers: list[np.ndarray]) -> np.ndarray:
    """Composite (H, W, 4) uint8 RGBA layers, back to front, with the 'over' operator."""
    acc = np.zeros(layers[0].shape[:2] + (3,), dtype=np.float64)
    acc_a = np.zeros(layers[0].shape[:2], dtype=np.float64)
    for lay in layers:
        a = lay[..., 3] / 255.0
        acc = lay[..., :3] * a[..., None] + acc * (1 - a[..., None])
        acc_a = a + acc_a * (1 - a)
    rgb = np.where(acc_a[..., None] > 0, acc / np.maximum(acc_a[..., None], 1e-12), 0)
    return np.concatenate([np.round(rgb), np.round(acc_a * 255)[..., None]], axis=-1).astype(np.uint8)


def read_psd(path: Path) -> PartSource:
    from psd_tools import PSDImage

    try:
        psd = PSDImage.open(path)
    except Exception as exc:  # psd-tools raises many types on a corrupt file
        raise InputError(f"{path}: not a readable PSD file ({exc.__class__.__name__}: {exc})") from None
    H, W = psd.height, psd.width
    check_image_size(str(path), W, H)
    check_puppet_size(str(path), W, H)
    try:
        pixel_layers = [la for la in psd.descendants() if not la.is_group() and la.has_pixels()]
        _check_layer_budget(path, sum(1 for la in pixel_layers if la.is_visible()), W, H)
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"{path}: not a readable PSD file ({exc.__class__.__name__}: {exc})") from None
    layers, hidden = [], []
    for layer in pixel_layers:  # bottom to top
        if not layer.is_visible():
            hidden.append(layer.name)
            continue
        check_image_size(f"{path}: layer {layer.name!r}", max(int(layer.width), 0), max(int(layer.height), 0))
        try:
            im = layer.topil()
        except Exception as exc:
            raise InputError(f"{path}: layer {layer.name!r} cannot be read ({exc})") from None
        if im is None:
            continue
        tile = np.array(im.convert("RGBA"))
        layers.append((layer.name, _place((H, W), tile, layer.left, layer.top)))
    src_warn = []
    if hidden:
        src_warn.append(f"{path}: skipped {len(hidden)} hidden layer(s): {', '.join(map(repr, hidden))}")
    parts = _layers_to_parts(path, layers)
    try:
        ref = np.array(psd.composite(force=True).convert("RGBA"))
        if ref.shape[:2] != (H, W):
            raise ValueError("composite size")
    except Exception:
        ref = over([l.texture for l in parts])
    return PartSource("psd", str(path), ref, parts, warnings=src_warn)


def _check_layer_budget(path: Path, count: int, W: int, H: int) -> None:
    """Refuse a layered file whose ``count`` visible layers of ``W`` x ``H`` pass :data:`MAX_LAYER_PIXELS`."""
    if count * W * H > MAX_LAYER_PIXELS:
        raise InputError(f"{path}: {count} visible layers of {W} x {H} pixels would unpack to "
                         f"{count * W * H * 5 / 1e9:.1f} GB, more than the {MAX_LAYER_PIXELS * 5 / 1e9:.1f} GB this tool "
                         "unpacks from one layered file; merge or hide layers, or scale the image down")


def _read_member(zf: zipfile.ZipFile, path: Path, name: str, limit: int = MAX_ZIP_MEMBER_BYTES) -> bytes:
    """One member of a zip, refused from its header (``ZipInfo.file_size``) before it is read
    when it is larger than ``limit`` uncompressed.

    Raises:
        KeyError: no such member.
        InputError: too large, or damaged (a bad CRC, a truncated stream).
    """
    info = zf.getinfo(name)
    if info.file_size > limit:
        raise InputError(f"{path}: {name} inside is {info.file_size / 2 ** 20:.0f} MB uncompressed, more than the "
                         f"{limit / 2 ** 20:.0f} MB this tool reads from an OpenRaster file")
    try:
        return zf.read(info)
    except (zipfile.BadZipFile, OSError, EOFError, NotImplementedError, RuntimeError, ValueError) as exc:
        raise InputError(f"{path}: {name} inside cannot be read ({exc.__class__.__name__}: {exc})") from None


def read_ora(path: Path) -> PartSource:
    """Read an OpenRaster file: a zip with ``stack.xml`` (top layer first) and PNG layers.

    Members larger than :data:`MAX_ZIP_MEMBER_BYTES` (stack.xml: :data:`MAX_STACK_XML_BYTES`)
    are refused before they are read, and so is an image over the pixel limits or with more
    layers than :data:`MAX_LAYER_PIXELS` allows, before any layer is decoded.
    """
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise InputError(f"{path}: not a readable OpenRaster file ({exc})") from None
    with zf:
        try:
            root = ET.fromstring(_read_member(zf, path, "stack.xml", MAX_STACK_XML_BYTES))
        except KeyError:
            raise InputError(f"{path}: not an OpenRaster file (no stack.xml inside)") from None
        except ET.ParseError as exc:
            raise InputError(f"{path}: corrupt stack.xml ({exc})") from None
        try:
            W, H = int(root.get("w")), int(root.get("h"))
        except (TypeError, ValueError):
            raise InputError(f"{path}: stack.xml has no valid image w/h") from None
        if W < 1 or H < 1:
            raise InputError(f"{path}: stack.xml gives an image of {W} x {H} pixels")
        check_image_size(str(path), W, H)
        check_puppet_size(str(path), W, H)

        def png(name: str) -> np.ndarray:
            try:
                data = _read_member(zf, path, name)  # too large or damaged: its own one-line error
            except KeyError:
                raise InputError(f"{path}: layer image {name} is missing from the archive") from None
            try:
                with open_image(io.BytesIO(data), name=f"{path}: layer image {name}") as im:
                    return np.array(im.convert("RGBA"))
            except UNREADABLE_IMAGE as exc:
                raise InputError(f"{path}: layer image {name} is not readable ({exc})") from None

        def count_visible(stack, visible: bool) -> int:
            n = 0
            for el in stack:
                vis = visible and el.get("visibility", "visible") != "hidden"
                if el.tag == "stack":
                    n += count_visible(el, vis)
                elif el.tag == "layer" and el.get("src") and vis:
                    n += 1
            return n

        def offset(el, key: str) -> int:
            try:
                v = float(el.get(key, 0))
                if abs(v) <= 2 ** 31:
                    return int(v)
            except ValueError:
                pass
            raise InputError(f"{path}: layer {el.get('name')!r}: bad {key} offset {el.get(key)!r} in stack.xml")

        top_first, hidden = [], []

        def walk(stack, visible: bool) -> None:
            for el in stack:
                vis = visible and el.get("visibility", "visible") != "hidden"
                if el.tag == "stack":
                    walk(el, vis)
                elif el.tag == "layer" and el.get("src"):
                    name = el.get("name") or Path(el.get("src")).stem
                    if not vis:
                        hidden.append(name)
                        continue
                    x, y = offset(el, "x"), offset(el, "y")
                    tile = png(el.get("src"))
                    top_first.append((name, _place((H, W), tile, x, y)))

        stack = root.find("stack")
        try:
            _check_layer_budget(path, count_visible(stack if stack is not None else [], True), W, H)
            walk(stack if stack is not None else [], True)
        except RecursionError:
            raise InputError(f"{path}: stack.xml nests its stacks too deeply") from None
        layers = top_first[::-1]
        parts = _layers_to_parts(path, layers)
        ref = None
        if "mergedimage.png" in zf.namelist():
            try:
                ref = png("mergedimage.png")
            except InputError:
                ref = None
        if ref is None or ref.shape[:2] != (H, W):
            ref = over([l.texture for l in parts])
    src_warn = [f"{path}: skipped {len(hidden)} hidden layer(s): {', '.join(map(repr, hidden))}"] if hidden else []
    return PartSource("ora", str(path), ref, parts, warnings=src_warn)


def write_ora(path: str | Path, layers: list[tuple[str, np.ndarray]], merged: np.ndarray | None = None) -> Path:
    """Write an OpenRaster file (for tests and export).

    Args:
        layers: (name, (H, W, 4) uint8 RGBA) back to front.
        merged: the composite; computed with :func:`over` if None.
    """
    if not layers:
        raise InputError(f"{path}: cannot write an OpenRaster file without layers")
    H, W = layers[0][1].shape[:2]

    def enc(arr: np.ndarray) -> bytes:
        buf = io.BytesIO()
        Image.fromarray(arr).save(buf, format="PNG")
        return buf.getvalue()

    stack = ET.Element("image", w=str(W), h=str(H), version="0.0.5")
    st = ET.SubElement(stack, "stack")
    for i, (name, _) in reversed(list(enumerate(layers))):
        ET.SubElement(st, "layer", name=name, src=f"data/layer{i}.png", x="0", y="0", visibility="visible", opacity="1.0")
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w") as zf:
            zf.writestr(zipfile.ZipInfo("mimetype"), "image/openraster")  # first, stored
            zf.writestr("stack.xml", ET.tostring(stack, xml_declaration=True, encoding="UTF-8"))
            for i, (_, arr) in enumerate(layers):
                zf.writestr(f"data/layer{i}.png", enc(arr))
            zf.writestr("mergedimage.png", enc(over([a for _, a in layers]) if merged is None else merged))
    return Path(path)


def from_arrays(reference: np.ndarray, parts: list[tuple[str, np.ndarray]], textures: list[np.ndarray | None] | None = None) -> PartSource:
    """A :class:`PartSource` from in-memory arrays (no files)."""
    textures = textures or [None] * len(parts)
    layers = [PartLayer(str(n), np.asarray(m, dtype=bool), t, f"parts[{k}]") for k, ((n, m), t) in enumerate(zip(parts, textures))]
    return PartSource("arrays", "", np.asarray(reference), layers)


__all__ = [
    "PartLayer",
    "PartSource",
    "check_puppet_size",
    "from_arrays",
    "over",
    "parse_order",
    "read_label_map",
    "read_mask_folder",
    "read_ora",
    "read_parts",
    "read_psd",
    "write_ora",
]
