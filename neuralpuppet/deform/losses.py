"""Losses of the deformation network: Eq. 1 (reconstruction), Eq. 2 (ARAP), Eq. 3 (joints), Eq. 4.

Units, so that the paper's weights lambda_1 = 2500 and lambda_2 = 1e4 mean what they meant
with the Neural Mesh Renderer:

- images in [0, 1]; L_rec is the squared error *summed* over pixels and channels of one
  image (Eq. 1 as written), at a reference canvas of 128 x 128, and averaged over the
  batch. At another canvas size S the per-pixel mean is multiplied by 3 * 128 * 128, so
  the balance with the regularisers does not change with resolution.
- vertex coordinates for L_reg and L_joints in NMR's [-1, 1] image space (our normalised
  [0, 1] coordinates times 2, minus 1): a 1-pixel gap at 128 px is 2 / 128 in these units.
- L_reg (Eq. 2) and L_joints (Eq. 3) summed as written, per mesh, averaged over the batch.

Beyond the paper, two optional terms help large articulations converge (see
:class:`LossWeights`): a coarse-to-fine image pyramid, whose blurred coarse levels give a
limb that moved far from its rest place a gradient towards where it is in the frame, and
an L2 term on the coverage mask R(V, F, I^1) against the frame's foreground mask.

Characters in the wild (section 4.4, ``LossWeights.masked``): the frames' masks are unknown and
the background is busy, so L_rec is replaced by the masked reconstruction of Eq. 10 and the
area penalty of Eq. 11 is added (:func:`masked_reconstruction_loss`, :func:`area_loss`). Units:

- Eq. 10 divides the per-image squared error inside the rendered mask by the mask's area,
  a per-character-pixel error. It is multiplied by the rest pose's coverage area A_init
  (pixels of the 128 x 128 reference canvas), so at the rest area it *is* a per-image sum
  over the character's pixels, the unit of L_rec, and lambda_1, lambda_2 keep their meaning.
- areas in Eq. 11 are sums of coverage in pixels of the 128 x 128 reference canvas (at
  canvas S, times 128^2 / S^2), so the weight 2e-3 means the same at every size: a 10 %
  change of a 3000-pixel character costs 2e-3 * 300^2 = 180.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from neuralpuppet.deform.arap import ArapTerms, arap_energy, joints_energy
from neuralpuppet.deform.config import LossWeights  # noqa: F401 (its home is deform.config; imported from here too)
from neuralpuppet.errors import InputError

REFERENCE_SIDE = 128  # the reference canvas: L_rec is a sum over a 128 x 128 image (see module doc)
REFERENCE_PIXELS = REFERENCE_SIDE * REFERENCE_SIDE


def nmr_coordinates(vertices: torch.Tensor) -> torch.Tensor:
    """Normalised [0, 1] coordinates -> the Neural Mesh Renderer's [-1, 1] space."""
    return vertices * 2 - 1


@functools.lru_cache(maxsize=32)
def _gauss_matrix(n: int, sigma: float, dtype, device) -> torch.Tensor:
    """(n, n) Gaussian blur matrix with the rows renormalised at the borders (cached)."""
    t = torch.arange(n, dtype=dtype, device=device)
    g = torch.exp(-0.5 * ((t[:, None] - t[None, :]) / sigma) ** 2)
    g = torch.where(g > 1e-4, g, torch.zeros_like(g))
    return g / g.sum(1, keepdim=True)


def _gauss_blur(x: torch.Tensor, sigma: float = 1.0) -> torch.Tensor:
    """Separable Gaussian blur of (B, C, H, W) as two small matrix products.

    On the CPU this is several times faster than a depthwise convolution at the pyramid's
    sizes (16 to 64 pixels), and the renormalised rows treat the border like a crop.
    """
    H, W = x.shape[-2:]
    gh = _gauss_matrix(H, sigma, x.dtype, x.device)
    gw = gh if W == H else _gauss_matrix(W, sigma, x.dtype, x.device)
    return gh @ x @ gw.T


def pyramid(x: torch.Tensor, levels: int, needed: list[bool] | None = None) -> list[torch.Tensor | None]:
    """[x, blur(down2(x)), blur(down4(x)), ...]: ``levels`` coarser copies after x itself.

    ``needed[l]`` False skips the blur of level l (returned as None); levels past the last
    needed one are not computed at all.
    """
    needed = needed if needed is not None else [True] * (levels + 1)
    last = max((i for i, n in enumerate(needed) if n), default=0)
    out: list[torch.Tensor | None] = [x if needed[0] else None]
    cur = x
    for level in range(1, min(levels, last) + 1):
        if min(cur.shape[-2:]) < 8:
            break
        cur = F.avg_pool2d(cur, 2)
        out.append(_gauss_blur(cur, 1.0) if needed[level] else None)
    return out


def level_weights(progress: float, num_levels: int, coarse_fraction: float) -> list[float]:
    """Weights of pyramid levels 0 (full) .. num_levels - 1 (coarsest) at a training progress in [0, 1].

    The weight slides linearly from the coarsest level to level 0 during the first
    ``coarse_fraction`` of training (two adjacent levels share it), then stays on level 0.
    """
    if num_levels <= 1 or coarse_fraction <= 0:
        return [1.0] + [0.0] * (num_levels - 1)
    p = min(1.0, max(0.0, progress / coarse_fraction))
    pos = (num_levels - 1) * (1.0 - p)  # which level is "current"
    return [max(0.0, 1.0 - abs(level - pos)) for level in range(num_levels)]


def reconstruction_loss(rendered: torch.Tensor, target: torch.Tensor, weights: list[float] | None = None,
                        per_frame: bool = False) -> torch.Tensor:
    """L_rec of Eq. 1, per image summed over a 128 x 128 reference canvas, averaged over the batch.

    Args:
        rendered: (B, C, H, W) in [0, 1].
        target: (B, C, H, W) in [0, 1].
        weights: per pyramid level (see :func:`level_weights`); None is full resolution only.
        per_frame: return the (B,) per-image values instead of their mean.

    Returns:
        scalar tensor, or (B,).
    """
    weights = weights or [1.0]
    scale = rendered.shape[1] * REFERENCE_PIXELS
    levels = len(weights) - 1
    total = rendered.new_zeros(rendered.shape[0] if per_frame else ())
    needed = [w > 0 for w in weights]
    pr, pt = pyramid(rendered, levels, needed), pyramid(target, levels, needed)
    for w, r, t in zip(weights, pr, pt):
        if w > 0 and r is not None:
            err = ((r - t) ** 2).mean(dim=(1, 2, 3)) if per_frame else F.mse_loss(r, t)
            total = total + w * scale * err
    return total


def coverage_area(mask: torch.Tensor) -> torch.Tensor:
    """(B,) coverage sum R(V, F, I^1) of (B, 1, H, W) masks, in pixels of the 128 x 128 reference canvas."""
    H, W = mask.shape[-2:]
    return mask.sum(dim=(1, 2, 3)) * (REFERENCE_PIXELS / (H * W))


def masked_reconstruction_loss(rendered_black: torch.Tensor, mask: torch.Tensor, target: torch.Tensor,
                               rest_area: torch.Tensor | float, weights: list[float] | None = None,
                               min_area: float = 1.0, per_frame: bool = False) -> torch.Tensor:
    """L_rec^masked of Eq. 10, scaled to L_rec's units, averaged over the batch.

    Per image: ``rest_area * ||x * m - r||^2 / sum(m)``, the squared error summed over pixels
    and channels divided by the mask's area (both at the same canvas, so the ratio does not
    depend on the resolution), times the rest pose's area ``rest_area`` in reference-canvas
    pixels (see the module doc). With pyramid ``weights``, level l compares the blurred
    ``x * m`` with the blurred ``r`` and is normalised by the same full-resolution area.

    Args:
        rendered_black: (B, C, H, W) rendering R(V, F, I_uv) over BLACK (premultiplied colour).
        mask: (B, 1, H, W) coverage R(V, F, I^1) in [0, 1].
        target: (B, C, H, W) frames x in [0, 1].
        rest_area: A_init, scalar, reference-canvas pixels.
        min_area: the denominator is clamped to this many reference pixels (a mesh that
            left the canvas gives an area of 0).

    Returns:
        scalar tensor.
    """
    weights = weights or [1.0]
    B, C, H, W = rendered_black.shape
    frac = coverage_area(mask).clamp(min=min_area) / REFERENCE_PIXELS  # (B,) area fraction of the canvas
    levels = len(weights) - 1
    needed = [w > 0 for w in weights]
    pr, pt = pyramid(rendered_black, levels, needed), pyramid(target * mask, levels, needed)
    per_image = rendered_black.new_zeros(B)
    for w, r, t in zip(weights, pr, pt):
        if w > 0 and r is not None:
            per_image = per_image + w * C * ((r - t) ** 2).mean(dim=(1, 2, 3))
    per_image = per_image * rest_area / frac
    return per_image if per_frame else per_image.mean()


def area_loss(mask: torch.Tensor, rest_area: torch.Tensor | float, per_frame: bool = False) -> torch.Tensor:
    """L_area of Eq. 11: ``|sum R(V_pred, F, I^1) - A_init|^2``, areas in reference-canvas pixels, batch mean.

    Args:
        mask: (B, 1, H, W) coverage R(V_pred, F, I^1).
        rest_area: A_init = sum R(V_init, F, I^1), scalar, reference-canvas pixels.
    """
    per_image = (coverage_area(mask) - rest_area) ** 2
    return per_image if per_frame else per_image.mean()


@dataclass
class LossTerms:
    """The terms of Eq. 4 for one batch (each a scalar tensor)."""

    total: torch.Tensor
    rec: torch.Tensor
    reg: torch.Tensor
    joints: torch.Tensor
    mask: torch.Tensor
    area: torch.Tensor | None = None
    pseudo: torch.Tensor | None = None  # the limb search's pseudo-target term (training only, beyond the paper)
    pose: torch.Tensor | None = None  # the pose-augmentation term (training only, beyond the paper)

    def items(self) -> dict[str, float]:
        out = {k: float(getattr(self, k).detach()) for k in ("total", "rec", "reg", "joints", "mask")}
        if self.area is not None:
            out["area"] = float(self.area.detach())
        if self.pseudo is not None:
            out["pseudo"] = float(self.pseudo.detach())
        if self.pose is not None:
            out["pose"] = float(self.pose.detach())
        return out


def deformation_loss(
    rendered_rgb: torch.Tensor,
    rendered_mask: torch.Tensor,
    frames: torch.Tensor,
    frame_masks: torch.Tensor | None,
    vertices: torch.Tensor,
    arap: ArapTerms,
    joints: torch.Tensor,
    weights: LossWeights,
    progress: float = 1.0,
    rest_area: torch.Tensor | float | None = None,
    per_frame: bool = False,
) -> LossTerms:
    """L_total of Eq. 4 (plus the optional mask term), or with ``weights.masked`` Eq. 10 + Eq. 11.

    Args:
        rendered_rgb: (B, 3, S, S) rendering R(V_pred, F, I_uv) over the frames' background;
            over BLACK when ``weights.masked``.
        rendered_mask: (B, 1, S, S) coverage R(V_pred, F, I^1).
        frames: (B, 3, S, S) input frames x.
        frame_masks: (B, 1, S, S) foreground masks of the frames, or None.
        vertices: (B, V, 2) predicted vertices, normalised [0, 1] coordinates.
        arap: rest-mesh terms with ``rest`` in NMR [-1, 1] coordinates.
        joints: (J, 2) int64 joint vertex pairs.
        progress: training progress in [0, 1] (drives the coarse-to-fine schedule).
        rest_area: A_init of Eq. 11 in reference-canvas pixels (needed when masked).
        per_frame: every term as (B,) per-frame values instead of batch means.
    """
    pf = per_frame
    lw = level_weights(progress, weights.pyramid_levels + 1, weights.coarse_fraction)
    if weights.masked:
        if rest_area is None:
            raise InputError("masked (in-the-wild) loss needs rest_area, the rest pose's coverage area")
        rec = masked_reconstruction_loss(rendered_rgb, rendered_mask, frames, rest_area, lw, per_frame=pf)
        area = area_loss(rendered_mask, rest_area, per_frame=pf)
    else:
        rec = reconstruction_loss(rendered_rgb, frames, lw, per_frame=pf)
        area = None
    v_nmr = nmr_coordinates(vertices)
    reg = arap_energy(arap, v_nmr, reduction="sum")
    jl = joints_energy(v_nmr, joints)
    if not pf:
        reg, jl = reg.mean(), jl.mean()
    if frame_masks is not None and weights.mask > 0 and not weights.masked:
        mk = reconstruction_loss(rendered_mask, frame_masks, lw, per_frame=pf)
    else:
        mk = torch.zeros_like(rec)
    total = rec + weights.reg * reg + weights.joints * jl + weights.mask * mk
    if area is not None:
        total = total + weights.area * area
    return LossTerms(total=total, rec=rec, reg=reg, joints=jl, mask=mk, area=area)


# ----------------------------------------------------------------------------- training-only terms
# Beyond the paper: added to Eq. 4 while training (never at test time), in squared pixels of the
# 128 x 128 reference canvas (see deform.config.TrainConfig for their weights and schedules).


def reference_px2(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B,) mean squared distance between the vertices of (B, V, 2) ``a`` and ``b``, in squared
    pixels of the 128 x 128 reference canvas (the unit of the pseudo-target and pose terms)."""
    return ((a - b) * REFERENCE_SIDE).pow(2).sum(-1).mean(-1)


def pseudo_target_term(vertices: torch.Tensor, targets: torch.Tensor, active: torch.Tensor, weight: float,
                       decay: float) -> torch.Tensor:
    """The limb search's pseudo-target term (beyond the paper): ``weight * decay`` times the batch
    mean of :func:`reference_px2` between the predicted ``vertices`` (B, V, 2) and the search's
    ``targets`` (B, V, 2), counted only for the frames where the search found a better fit
    (``active``, (B,) bool). ``decay`` falls linearly from 1 to 0 until the next search."""
    return weight * decay * (active.to(vertices.dtype) * reference_px2(vertices, targets)).mean()


def pose_augmentation_term(predicted: torch.Tensor, poses: torch.Tensor, weight: float) -> torch.Tensor:
    """The pose-augmentation term (beyond the paper): ``weight`` times the batch mean of
    :func:`reference_px2` between the network's fit of each rendered random pose and that pose,
    both (B, V, 2)."""
    return weight * reference_px2(predicted, poses).mean()


def with_training_terms(terms: LossTerms, pseudo: torch.Tensor | None = None,
                        pose: torch.Tensor | None = None) -> LossTerms:
    """Eq. 4's ``terms`` with the training-only terms added to the total (in this order)."""
    if pseudo is not None:
        terms.pseudo = pseudo
        terms.total = terms.total + pseudo
    if pose is not None:
        terms.pose = pose
        terms.total = terms.total + pose
    return terms
