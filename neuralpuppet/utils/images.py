"""Pixels between torch, OpenCV and files: the one home of image conversions.

- :func:`to_uint8`: float images in [0, 1] to 8-bit arrays, one rounding rule (round half up,
  clamped); every command, preview and export that turns a rendering into an image file goes
  through it, so the same rendering gives the same bytes everywhere.
- :func:`premultiply` / :func:`unpremultiply`: straight and premultiplied alpha.
- :func:`cv2_affine`: a map of continuous pixel coordinates as OpenCV's matrix.
- :func:`over_background`: straight RGBA composited over a colour.
- :func:`part_colours`, :func:`checkerboard`: the colours pictures give parts and transparency.
- :func:`contact_sheet`: many small images on one grid, with optional labels (previews).
- :func:`figure` / :func:`save_figure`: matplotlib plots drawn off-screen (no pyplot state, no
  backend switch) and written atomically.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFont

from neuralpuppet.errors import InputError
from neuralpuppet.utils.io import atomic_path


def to_uint8(images: torch.Tensor) -> np.ndarray:
    """(B, C, H, W) float in [0, 1] -> (B, H, W, C) uint8 (or (C, H, W) -> (H, W, C))."""
    if images.ndim == 3:
        return to_uint8(images[None])[0]
    return (images.detach().clamp(0, 1).permute(0, 2, 3, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)


def premultiply(rgba: np.ndarray) -> np.ndarray:
    """(..., 4) uint8 straight RGBA -> (..., 4) float32 premultiplied RGBA in [0, 1]."""
    out = rgba.astype(np.float32) / 255.0
    out[..., :3] *= out[..., 3:4]
    return out


def unpremultiply(premult: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """(..., 4) float premultiplied RGBA in [0, 1] -> (..., 4) uint8 straight RGBA.

    Colour is divided by alpha where alpha exceeds ``eps`` and is 0 (black) elsewhere, so fully
    transparent pixels carry no stray colour; rounding is to nearest, clamped to 0..255.
    """
    a = premult[..., 3:4]
    rgb = np.where(a > eps, premult[..., :3] / np.maximum(a, eps), 0.0)
    out = np.concatenate([rgb, a], axis=-1)
    return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)


def cv2_affine(A: np.ndarray) -> np.ndarray:
    """(2, 3) map of continuous pixel coordinates -> the same map as OpenCV's matrix.

    Continuous coordinates put the centre of pixel (row r, col c) at ``(c + .5, r + .5)``
    (docs/CONVENTIONS.md); ``cv2.warpAffine`` and friends index pixel centres at integers. For
    ``p' = A[:, :2] p + A[:, 2]`` the index map is ``q' = A[:, :2] q + (A[:, :2] @ (.5, .5) + A[:, 2] - .5)``.
    Pass the map from destination to source with ``WARP_INVERSE_MAP``, or source to destination
    without it, exactly as OpenCV expects.
    """
    A = np.asarray(A, np.float64)
    M = A.copy()
    M[:, 2] = A[:, :2] @ np.array([0.5, 0.5]) + A[:, 2] - 0.5
    return M


_PALETTE = np.array(
    [
        (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
        (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
    ],
    dtype=np.uint8,
)  # matplotlib tab10, RGB


def part_colours(n: int) -> np.ndarray:
    """(n, 3) uint8 RGB colour of each part (tab10, repeating with a brightness shift)."""
    k = np.arange(n)
    base = _PALETTE[k % len(_PALETTE)].astype(np.float64)
    shade = 1.0 - 0.25 * ((k // len(_PALETTE)) % 3)
    return np.clip(base * shade[:, None], 0, 255).astype(np.uint8)


def over_background(rgba: np.ndarray, background=(255, 255, 255)) -> np.ndarray:
    """(..., 4) uint8 straight RGBA -> (..., 3) uint8 RGB composited over an RGB ``background``."""
    a = rgba[..., 3:4].astype(np.float32) / 255.0
    bg = np.asarray(background, np.float32)
    return np.clip(np.rint(rgba[..., :3] * a + bg * (1 - a)), 0, 255).astype(np.uint8)


def checkerboard(h: int, w: int, cell: int = 8) -> np.ndarray:
    """(h, w, 3) uint8 light grey checkerboard, to show transparency."""
    yy, xx = np.mgrid[0:h, 0:w]
    c = ((yy // cell + xx // cell) % 2).astype(np.uint8)
    return np.repeat((200 + 40 * c)[..., None], 3, axis=2).astype(np.uint8)


# ---------------------------------------------------------------------------------------------
# contact sheets
# ---------------------------------------------------------------------------------------------
def _to_rgb(img: np.ndarray, background: tuple[int, int, int]) -> np.ndarray:
    a = np.asarray(img)
    if a.dtype != np.uint8:
        raise InputError(f"contact_sheet: images must be uint8, got {a.dtype}")
    if a.ndim == 2:
        return np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise InputError(f"contact_sheet: images must be (H, W), (H, W, 3) or (H, W, 4), got {a.shape}")
    if a.shape[2] == 3:
        return a
    return over_background(a, background)


def contact_sheet(
    images: Sequence[np.ndarray],
    columns: int | None = None,
    labels: Sequence[str] | None = None,
    pad: int = 2,
    background: tuple[int, int, int] = (255, 255, 255),
    pad_color: tuple[int, int, int] = (200, 200, 200),
) -> np.ndarray:
    """Lay images out on a grid.

    Args:
        images: list of (H, W, 3) or (H, W, 4) uint8 (RGBA is composited over
            ``background``), or (H, W) greyscale; sizes may differ (cells take the largest).
        columns: grid columns; default about sqrt(N), at most N.
        labels: optional text under each image (same length as ``images``).
        pad: pixels between cells and around the sheet.

    Returns:
        (H, W, 3) uint8 sheet.
    """
    if len(images) == 0:
        raise InputError("contact_sheet: no images")
    if labels is not None and len(labels) != len(images):
        raise InputError(f"contact_sheet: {len(labels)} labels for {len(images)} images")
    rgb = [_to_rgb(im, background) for im in images]
    n = len(rgb)
    cols = int(columns) if columns else int(math.ceil(math.sqrt(n)))
    cols = max(1, min(cols, n))
    rows = int(math.ceil(n / cols))
    ch = max(im.shape[0] for im in rgb)
    cw = max(im.shape[1] for im in rgb)
    font = ImageFont.load_default()
    label_h = 0
    if labels is not None:
        bbox = font.getbbox("Ag")
        label_h = bbox[3] - bbox[1] + 4
    H = rows * (ch + label_h) + (rows + 1) * pad
    W = cols * cw + (cols + 1) * pad
    sheet = np.empty((H, W, 3), np.uint8)
    sheet[:] = np.asarray(pad_color, np.uint8)
    for i, im in enumerate(rgb):
        r, c = divmod(i, cols)
        y = pad + r * (ch + label_h + pad)
        x = pad + c * (cw + pad)
        sheet[y:y + ch + label_h, x:x + cw] = np.asarray(background, np.uint8)
        sheet[y:y + im.shape[0], x:x + im.shape[1]] = im
    if labels is not None:
        pil = Image.fromarray(sheet)
        draw = ImageDraw.Draw(pil)
        for i, text in enumerate(labels):
            r, c = divmod(i, cols)
            y = pad + r * (ch + label_h + pad) + ch + 1
            x = pad + c * (cw + pad) + 1
            text = str(text)
            while text and draw.textlength(text, font=font) > cw - 2:
                text = text[:-1]
            draw.text((x, y), text, fill=(0, 0, 0), font=font)
        sheet = np.array(pil)
    return sheet


# ---------------------------------------------------------------------------------------------
# plots
# ---------------------------------------------------------------------------------------------
def figure(width: float, height: float, dpi: int = 100):
    """A matplotlib Figure on the Agg canvas (off-screen; pyplot's global state is not touched)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig, path) -> Path:
    """Lay out and write a :func:`figure` to ``path`` (PNG, atomically)."""
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return Path(path)
