"""Contact sheets: many small images on one grid, with optional labels (for previews)."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from neuralpuppet.errors import InputError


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
    alpha = a[..., 3:4].astype(np.float32) / 255.0
    bg = np.asarray(background, np.float32)
    return np.clip(np.rint(a[..., :3] * alpha + bg * (1 - alpha)), 0, 255).astype(np.uint8)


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
