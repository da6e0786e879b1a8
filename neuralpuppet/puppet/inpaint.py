"""Fill the hidden texture of a part from its own visible colours.

A part's amodal mask may continue under the parts in front of it; the reference frame
shows the front part there. :func:`fill_hidden` replaces those pixels by a smooth
extension of the part's *own* visible pixels (pyramid push-pull: average the known pixels
over ever coarser blocks, then fill each unknown pixel from the finest level that knows
something, bilinearly upsampled), so a revealed area looks like the part, not like the
part that hid it.
"""

from __future__ import annotations

import cv2
import numpy as np


def push_pull(rgb: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Fill unknown pixels from known ones.

    Args:
        rgb: (H, W, C) float or uint8 colours.
        known: (H, W) bool; at least one pixel should be known.

    Returns:
        (H, W, C) float64 with known pixels unchanged and the rest a smooth fill.
        All zeros if nothing is known.
    """
    img = rgb.astype(np.float64)
    w = known.astype(np.float64)
    H, W, C = img.shape
    if not known.any():
        return np.zeros_like(img)
    sums, weights = [img * w[..., None]], [w]
    while max(sums[-1].shape[:2]) > 1 and (weights[-1] == 0).any():
        s, ww = sums[-1], weights[-1]
        h, wd = s.shape[:2]
        ph, pw = h % 2, wd % 2
        s = np.pad(s, ((0, ph), (0, pw), (0, 0)))
        ww = np.pad(ww, ((0, ph), (0, pw)))
        s = s.reshape(s.shape[0] // 2, 2, s.shape[1] // 2, 2, C).sum((1, 3))
        ww = ww.reshape(ww.shape[0] // 2, 2, ww.shape[1] // 2, 2).sum((1, 3))
        sums.append(s)
        weights.append(ww)
    fill = sums[-1] / np.maximum(weights[-1], 1e-12)[..., None]
    for s, ww in zip(reversed(sums[:-1]), reversed(weights[:-1])):
        h, wd = ww.shape
        up = cv2.resize(fill, (fill.shape[1] * 2, fill.shape[0] * 2), interpolation=cv2.INTER_LINEAR)
        up = up.reshape(up.shape[0], up.shape[1], C)[:h, :wd]
        mean = s / np.maximum(ww, 1e-12)[..., None]
        fill = np.where(ww[..., None] > 0, mean, up)
    out = img.copy()
    out[~known] = fill[~known]
    return out


def fill_hidden(reference: np.ndarray, mask: np.ndarray, visible: np.ndarray, blur_px: float = 1.0) -> np.ndarray:
    """Texture of one part: the reference where visible, inpainted where hidden.

    Args:
        reference: (H, W, 4) uint8 RGBA reference frame.
        mask: (H, W) bool amodal mask of the part.
        visible: (H, W) bool pixels of the mask that show this part (not covered by a part
            in front, not transparent in the reference).
        blur_px: Gaussian sigma smoothing the filled pixels only (0 = none).

    Returns:
        (H, W, 4) uint8: RGB of the part over its mask (the reference outside it), alpha 255
        on the mask and 0 elsewhere. Where nothing of the part is visible the reference is kept.
    """
    out = reference.copy()
    out[..., 3] = np.where(mask, 255, 0)
    hidden = mask & ~visible
    if not hidden.any() or not visible.any():
        return out
    ys, xs = np.nonzero(mask)
    pad = 2
    y0, y1 = max(ys.min() - pad, 0), min(ys.max() + pad + 1, mask.shape[0])
    x0, x1 = max(xs.min() - pad, 0), min(xs.max() + pad + 1, mask.shape[1])
    rgb = reference[y0:y1, x0:x1, :3]
    vis = visible[y0:y1, x0:x1]
    filled = push_pull(rgb, vis)
    if blur_px > 0:
        smooth = cv2.GaussianBlur(filled, (0, 0), blur_px)
        filled = np.where(vis[..., None], filled, smooth)
    hid = hidden[y0:y1, x0:x1]
    region = out[y0:y1, x0:x1, :3]
    region[hid] = np.clip(np.round(filled[hid]), 0, 255).astype(np.uint8)
    return out
