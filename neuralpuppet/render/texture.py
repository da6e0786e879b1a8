"""Stage 3: bilinear texture sampling."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from neuralpuppet.errors import InputError
from neuralpuppet.render.rasterize import _HAVE_NUMBA

if _HAVE_NUMBA:
    import numpy as np
    from torch.autograd.function import once_differentiable

    from neuralpuppet.render import _kernels

    class _TextureNumba(torch.autograd.Function):
        """Bilinear lookup in one shared atlas by the numba kernels (grid_sample's semantics)."""

        @staticmethod
        def forward(ctx, atlas, uv, mask):
            # atlas (C, Ha, Wa), uv (B, H, W, 2), same dtype; mask (B, H, W) bool or None
            B, H, W, _ = uv.shape
            band, nb = _kernels.jobs_for(B, H)
            a = np.ascontiguousarray(atlas.detach().numpy())
            u = np.ascontiguousarray(uv.detach().numpy())
            m = np.zeros((1, 1, 1), np.bool_) if mask is None else np.ascontiguousarray(mask.numpy())
            out = np.empty((B, a.shape[0], H, W), a.dtype)
            with _kernels.threads_for(B * H * W):
                _kernels.tex_fwd(a, u, m, mask is not None, band, out)
            ctx.np_saved = (a, u, m, mask is not None, band, nb)
            return torch.from_numpy(out)

        @staticmethod
        @once_differentiable
        def backward(ctx, grad):
            a, u, m, use_mask, band, nb = ctx.np_saved
            B, H, W, _ = u.shape
            need_atlas = bool(ctx.needs_input_grad[0])
            g = np.ascontiguousarray(grad.to(torch.from_numpy(a[:0]).dtype).numpy())
            guv = np.empty(u.shape, u.dtype)
            gatlas = np.zeros((B * nb if need_atlas else 0, *a.shape), np.float64)
            with _kernels.threads_for(B * H * W):
                _kernels.tex_bwd(a, u, m, use_mask, g, band, need_atlas, guv, gatlas)
            ga = torch.from_numpy(gatlas.sum(0)).to(grad.dtype) if need_atlas else None
            return ga, torch.from_numpy(guv), None


def texture(atlas: torch.Tensor, uv: torch.Tensor, mask: torch.Tensor | None = None,
            backend: str = "auto") -> torch.Tensor:
    """Sample a texture bilinearly at per-pixel UVs.

    UVs follow the project convention: (u, v) in [0, 1], u right, v down, texel (r, c) of an
    (Ha, Wa) atlas centred at ``((c + .5) / Wa, (r + .5) / Ha)`` (``align_corners=False``).
    Outside [0, 1] the border texel is repeated.

    Args:
        atlas: (C, Ha, Wa) or (B, C, Ha, Wa) float texture. Pass premultiplied RGBA when
            alpha varies, so that filtering does not bleed the colour of transparent texels.
        uv: (B, H, W, 2) float UVs.
        mask: optional (B, H, W) bool, e.g. ``fragments.mask``: the output is 0 where False
            (and those pixels are skipped, which saves most of the work on a sparse image).
        backend: "auto" (numba on the CPU for a shared atlas, else ``grid_sample``), "numba"
            or "torch" (``grid_sample``, any device).

    Returns:
        (B, C, H, W) sampled colours, differentiable with respect to ``uv`` and ``atlas``.

    Shape:
        - atlas: (C, Ha, Wa) or (B, C, Ha, Wa)
        - uv: (B, H, W, 2)
        - output: (B, C, H, W)
    """
    if not isinstance(atlas, torch.Tensor) or atlas.ndim not in (3, 4) or not atlas.is_floating_point():
        desc = tuple(atlas.shape) if isinstance(atlas, torch.Tensor) else type(atlas).__name__
        raise InputError(f"atlas must be a float tensor of shape (C, Ha, Wa) or (B, C, Ha, Wa), got {desc}")
    if not isinstance(uv, torch.Tensor) or uv.ndim != 4 or uv.shape[-1] != 2 or not uv.is_floating_point():
        desc = tuple(uv.shape) if isinstance(uv, torch.Tensor) else type(uv).__name__
        raise InputError(f"uv must be a float tensor of shape (B, H, W, 2), got {desc}")
    B, H, W, _ = uv.shape
    shared = atlas.ndim == 3 or atlas.shape[0] == 1
    if shared and (backend == "numba" or (backend == "auto" and atlas.device.type == "cpu" and _HAVE_NUMBA)):
        if mask is not None and mask.shape != (B, H, W):
            raise InputError(f"mask must have shape {(B, H, W)}, got {tuple(mask.shape)}")
        return _TextureNumba.apply(atlas.reshape(atlas.shape[-3:]), uv.to(atlas.dtype),
                                   None if mask is None else mask.bool())
    out = _texture_torch(atlas, uv, shared)
    if mask is not None:
        if mask.shape != (B, H, W):
            raise InputError(f"mask must have shape {(B, H, W)}, got {tuple(mask.shape)}")
        out = out * mask.unsqueeze(1).to(out.dtype)
    return out


def _texture_torch(atlas: torch.Tensor, uv: torch.Tensor, shared: bool) -> torch.Tensor:
    B, H, W, _ = uv.shape
    grid = uv.to(atlas.dtype) * 2 - 1
    if shared:
        # one atlas for the whole batch: sample it once with a (1, B*H, W, 2) grid
        a = atlas.reshape(1, *atlas.shape[-3:])
        C = a.shape[1]
        out = F.grid_sample(a, grid.reshape(1, B * H, W, 2), mode="bilinear", padding_mode="border",
                            align_corners=False)  # (1, C, B*H, W)
        return out.view(C, B, H, W).transpose(0, 1)
    if atlas.shape[0] != B:
        raise InputError(f"atlas has batch {atlas.shape[0]}, uv has batch {B}")
    return F.grid_sample(atlas, grid, mode="bilinear", padding_mode="border", align_corners=False)
