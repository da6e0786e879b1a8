"""Pictures of training: preview rows (input | rendering | wireframe over input) and loss curves."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from neuralpuppet.puppet.show import draw_wireframe
from neuralpuppet.utils.images import contact_sheet, figure, save_figure, to_uint8
from neuralpuppet.utils.io import write_image

if TYPE_CHECKING:
    from neuralpuppet.deform.stage import DeformationModel


def _upscale(img: np.ndarray, scale: int) -> np.ndarray:
    return img if scale == 1 else np.repeat(np.repeat(img, scale, 0), scale, 1)


def fit_panels(model: DeformationModel, images: torch.Tensor, vertices: torch.Tensor, min_size: int = 256) -> list[list[np.ndarray]]:
    """For each frame: [input, rendering, wireframe of the fitted puppet over the input].

    Panels are upscaled (nearest) by a whole factor to at least ``min_size`` pixels so the
    mesh stays legible at small canvases.
    """
    S = images.shape[-1]
    scale = max(1, -(-min_size // S))
    with torch.no_grad():
        out = model.render(vertices)
    inp = to_uint8(images)
    ren = to_uint8(out.rgba[:, :3])
    px = (vertices.detach().cpu().numpy() * S).astype(np.float64)
    rows = []
    for b in range(len(inp)):
        wire = draw_wireframe(inp[b], px[b], model.puppet.faces, model.puppet.vertex_part, model.puppet.joints,
                              scale=scale, fill_alpha=0.1)
        rows.append([_upscale(inp[b], scale), _upscale(ren[b], scale), wire])
    return rows


#: numbered previews (``preview_STEP.png``) kept in a run folder: the latest ones
PREVIEW_HISTORY = 20


def write_preview(model: DeformationModel, images, masks, train_idx, test_idx, path: Path, step: int, per_split: int = 3,
                  numbered: bool = True) -> Path:
    """Preview of a few training and test frames: input | rendering | wireframe, one row each.

    Written to ``path`` (the latest) and, when ``numbered`` (the previews every
    ``preview_every`` steps, not the live ones by time), also as ``preview_STEP.png`` beside
    it, of which the latest :data:`PREVIEW_HISTORY` are kept."""
    picks = [("train", int(i)) for i in np.asarray(train_idx)[:per_split]] + [("test", int(i)) for i in np.asarray(test_idx)[:per_split]]
    idx = torch.as_tensor([i for _, i in picks], dtype=torch.long)
    x = images[idx]
    with torch.no_grad():
        v = model.network(x)
    rows = fit_panels(model, x, v)
    tiles, labels = [], []
    for (split, i), row in zip(picks, rows):
        tiles += row
        labels += [f"{split} {i} input", "rendering", "wireframe"]
    sheet = contact_sheet(tiles, columns=3, labels=labels)
    write_image(path, sheet)
    if numbered:
        write_image(Path(path).with_name(f"preview_{step:06d}.png"), sheet)
        kept = sorted(Path(path).parent.glob("preview_[0-9]*.png"))
        for old in kept[:max(0, len(kept) - PREVIEW_HISTORY)]:
            old.unlink(missing_ok=True)
    return Path(path)


def write_loss_plot(history: list[dict], path: Path) -> Path:
    """Loss curves (log scale) of the terms of Eq. 4, one line each, and of the extra terms when present."""
    steps = np.asarray([h["step"] for h in history])
    fig = figure(6, 3.5)
    ax = fig.subplots()
    terms = (("total", "L_total (Eq. 4)"), ("rec", "L_rec (Eq. 1)"), ("mask", "mask term"),
             ("reg", "L_reg (Eq. 2, unweighted)"), ("joints", "L_joints (Eq. 3, unweighted)"),
             ("pseudo", "limb-search pseudo-targets"), ("pose", "pose augmentation"))
    window = max(1, len(history) // 50)
    floor = np.inf  # lower y limit: below the smallest typical value, not the first steps' near-zeros
    for key, label in terms:
        vals = np.asarray([h.get(key, 0.0) for h in history], dtype=float)
        if not (vals > 0).any():
            continue
        floor = min(floor, 0.2 * float(np.percentile(vals[vals > 0], 5)))
        line, = ax.plot(steps, np.where(vals > 0, vals, np.nan), lw=0.5, alpha=0.25)
        if window > 1:  # a moving average over 2 % of the run, drawn over the raw values
            smooth = np.convolve(vals, np.ones(window) / window, mode="valid")
            ax.plot(steps[window - 1:], np.where(smooth > 0, smooth, np.nan), lw=1.2, color=line.get_color(), label=label)
        else:
            line.set_label(label)
    ax.set_yscale("log")
    if np.isfinite(floor):
        ax.set_ylim(bottom=floor)
    ax.set_xlabel("step")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)
