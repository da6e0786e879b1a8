"""How well a fitted puppet explains a frame, and which frames it cannot explain.

Beyond the paper. A puppet deforms the parts of one reference drawing; a frame that shows
something else (a turn to the front, a back flip, a pose drawn from another view, a redrawn
head) cannot be reached by any deformation, and the fit then poses the puppet confidently and
wrongly. This module measures, per frame, how much of the figure the fitted rendering leaves
unexplained, and flags the frames that the puppet explains far worse than the frames it was
trained on, so that the fit, the evaluation and the posing page can say so instead of hiding it.

The measure. Both images are blurred over a window of about 4 % of the canvas (so that a
redrawn line that wobbles by a pixel or two still agrees); a pixel of the union of the two
silhouettes (the frame's foreground mask and the rendering's coverage) is *explained* where
the two agree in every channel within :data:`COLOUR_TOLERANCE`. The frame's *unexplained*
fraction is the share of the union that is not explained: 0 for a perfect fit, 1 when the
rendering and the frame share nothing. Scaling and translating the character does not change it.

The flag. A frame is flagged when its unexplained fraction exceeds
``RELATIVE_LIMIT x the 90th percentile of the training frames'``, clipped to
``[ABSOLUTE_LIMIT, UPPER_LIMIT]``, the training frames being fitted by the network alone: a
puppet that explains its own training frames well flags what it explains worse than a fifth; a
puppet that explains less of its frames (a cut-out with lighting the atlas lacks) flags only
what is far worse than that, and a frame with more than half of its figure unexplained is
flagged whatever the training frames say. ``benchmarks/real.py`` reports the flagged frames and the PCK over flagged and unflagged
frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

COLOUR_TOLERANCE = 0.15
"""Largest per-channel difference (0..1) of the blurred images at an explained pixel."""

BLUR_FRACTION = 5 / 128
"""Side of the box blur as a fraction of the canvas (5 px at 128 px)."""

ABSOLUTE_LIMIT = 0.2
"""A frame with more than this fraction of its figure unexplained is always flagged."""

RELATIVE_LIMIT = 2.0
"""... and one with more than this multiple of the training frames' 90th percentile."""

UPPER_LIMIT = 0.5
"""... and one with more than this fraction unexplained, whatever the training frames say."""

BASELINE_FRAMES = 64
"""At most this many training frames (evenly spaced) set a run's flag limit."""


@dataclass(frozen=True)
class Explanation:
    """Per-frame fit quality.

    Attributes:
        unexplained: (B,) float64, the share of the silhouettes' union that the rendering does
            not explain (0..1).
        coverage_iou: (B,) float64, IoU of the rendering's coverage and the frame's mask.
        flagged: (B,) bool, the frames the puppet cannot explain (``unexplained > limit``).
        limit: the flag limit used.
        unexplained_map: (B, S, S) bool, the unexplained pixels (for pictures).
    """

    unexplained: np.ndarray
    coverage_iou: np.ndarray
    flagged: np.ndarray
    limit: float
    unexplained_map: np.ndarray

    def record(self, i: int) -> dict:
        """Frame i's figures as JSON (what fit.json and the evaluation report write)."""
        return {"unexplained": round(float(self.unexplained[i]), 4),
                "coverage_iou": round(float(self.coverage_iou[i]), 4),
                "flagged": bool(self.flagged[i]), "flag_limit": round(float(self.limit), 4)}


def blur_side(canvas_size: int) -> int:
    """The box blur's side at a canvas: odd, at least 3."""
    k = max(3, int(round(BLUR_FRACTION * canvas_size)))
    return k if k % 2 else k + 1


def unexplained_pixels(rendered: torch.Tensor, coverage: torch.Tensor, images: torch.Tensor,
                       masks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The unexplained pixels of fitted renderings.

    Args:
        rendered: (B, 3, S, S) the fitted renderings, over the frames' background, in [0, 1].
        coverage: (B, 1, S, S) their coverage in [0, 1].
        images: (B, 3, S, S) the frames in [0, 1].
        masks: (B, 1, S, S) the frames' foreground masks in [0, 1].

    Returns:
        unexplained (B, S, S) bool, and union (B, S, S) bool: the silhouettes' union.
    """
    k = blur_side(images.shape[-1])

    def blur(x):
        return F.avg_pool2d(x, k, 1, k // 2, count_include_pad=False)

    union = ((masks > 0.5) | (coverage > 0.5))[:, 0]
    disagree = (blur(rendered) - blur(images)).abs().amax(1) > COLOUR_TOLERANCE
    return disagree & union, union


def unexplained_fraction(rendered, coverage, images, masks) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(B,) unexplained fraction, (B,) coverage IoU and (B, S, S) unexplained map; arguments as
    :func:`unexplained_pixels`. A frame with an empty union counts as fully explained."""
    bad, union = unexplained_pixels(rendered, coverage, images, masks)
    n = union.sum((1, 2)).clamp(min=1).double()
    frac = bad.sum((1, 2)).double() / n
    inter = ((masks > 0.5) & (coverage > 0.5))[:, 0].sum((1, 2)).double()
    iou = torch.where(union.any(-1).any(-1), inter / n, torch.ones_like(n))
    return frac.cpu().numpy(), iou.cpu().numpy(), bad.cpu().numpy()


def flag_limit(train_unexplained: np.ndarray | None) -> float:
    """The flag limit from the training frames' unexplained fractions (None: the absolute
    limit alone, for a run whose training frames cannot be read)."""
    if train_unexplained is None or len(train_unexplained) == 0:
        return ABSOLUTE_LIMIT
    rel = RELATIVE_LIMIT * np.percentile(np.asarray(train_unexplained, float), 90)
    return float(min(UPPER_LIMIT, max(ABSOLUTE_LIMIT, rel)))


@torch.no_grad()
def explain_fits(model, vertices: torch.Tensor, images: torch.Tensor, masks: torch.Tensor, limit: float,
                 batch_size: int = 16) -> Explanation:
    """How well fitted vertices explain their frames.

    Args:
        model: a :class:`~neuralpuppet.deform.stage.DeformationModel`.
        vertices: (B, V, 2) the fits, normalised canvas coordinates.
        images: (B, 3, S, S), masks: (B, 1, S, S), in [0, 1].
        limit: the flag limit (:func:`flag_limit`).
    """
    parts = []
    for i in range(0, len(vertices), batch_size):
        sl = slice(i, i + batch_size)
        out = model.render(vertices[sl].to(model.device))
        parts.append(unexplained_fraction(out.rgb, out.mask, images[sl].to(model.device), masks[sl].to(model.device)))
    frac = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0)
    iou = np.concatenate([p[1] for p in parts]) if parts else np.zeros(0)
    maps = np.concatenate([p[2] for p in parts]) if parts else np.zeros((0,) + tuple(images.shape[-2:]), bool)
    return Explanation(frac, iou, frac > limit, float(limit), maps)


@torch.no_grad()
def training_limit(model, images: torch.Tensor, masks: torch.Tensor, train: np.ndarray) -> float:
    """The flag limit of a run: its training frames (at most :data:`BASELINE_FRAMES`, evenly
    spaced) fitted by the network alone, as the network learned them.

    Args:
        images: (N, 3, S, S), masks: (N, 1, S, S), the run's frames; train: (n,) indices.
    """
    train = np.asarray(train, np.int64)
    if len(train) == 0:
        return flag_limit(None)
    if len(train) > BASELINE_FRAMES:
        train = train[np.linspace(0, len(train) - 1, BASELINE_FRAMES).round().astype(np.int64)]
    idx = torch.as_tensor(train)
    x, m = images[idx], masks[idx]
    net = model.network
    net.eval()
    verts = torch.cat([net.decode(net.encode(x[i:i + 16].to(model.device))) for i in range(0, len(x), 16)])
    return flag_limit(explain_fits(model, verts, x, m, 1.0).unexplained)
