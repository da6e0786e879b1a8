"""Compositing between texture and antialias: coverage, background, coverage channel.

Not one of nvdiffrast's four stages (there the user writes it in torch), but a layout
worth fixing once: its output is what :func:`~neuralpuppet.render.antialias.antialias`
smooths and what :class:`~neuralpuppet.render.renderer.RenderOutput` splits.
"""

from __future__ import annotations

import numpy as np
import torch

from neuralpuppet.errors import InputError
from neuralpuppet.render.rasterize import _HAVE_NUMBA, Fragments

if _HAVE_NUMBA:
    from torch.autograd.function import once_differentiable

    from neuralpuppet.render import _kernels

    class _CompositeNumba(torch.autograd.Function):
        @staticmethod
        def forward(ctx, tex, face_id, bg, has_bg):
            B, _, H, W = tex.shape
            band, nb = _kernels.jobs_for(B, H)
            t = np.ascontiguousarray(tex.detach().numpy())
            fid = face_id.numpy()
            out = np.empty((B, 5, H, W), t.dtype)
            with _kernels.threads_for(B * H * W):
                _kernels.comp_fwd(t, fid, bg, has_bg, band, out)
            ctx.np_saved = (fid, bg, has_bg, band, t.dtype)
            return torch.from_numpy(out)

        @staticmethod
        @once_differentiable
        def backward(ctx, grad):
            fid, bg, has_bg, band, dt = ctx.np_saved
            g = np.ascontiguousarray(grad.to(torch.from_numpy(np.zeros(0, dt)).dtype).numpy())
            B, _, H, W = g.shape
            gtex = np.empty((B, 4, H, W), dt)
            with _kernels.threads_for(B * H * W):
                _kernels.comp_bwd(fid, g, bg, has_bg, band, gtex)
            return torch.from_numpy(gtex), None, None, None


def composite(tex: torch.Tensor, fragments: Fragments, background=None, backend: str = "auto") -> torch.Tensor:
    """Mask a premultiplied texture by coverage and put it over a background.

    Args:
        tex: (B, 4, H, W) float premultiplied RGBA from :func:`~neuralpuppet.render.texture.texture`.
        fragments: the :class:`Fragments` (only ``face_id`` is used).
        background: None (transparent black) or (3,) float tensor / sequence in [0, 1].
        backend: "auto" (numba on the CPU), "numba" or "torch".

    Returns:
        (B, 5, H, W): channels 0-2 ``rgb = c_premult + (1 - a) * background``, 3 alpha ``a``,
        4 coverage (1 where a face covers the pixel centre, else 0). Where no face covers a
        pixel: rgb = background (or 0), a = 0.

    Shape:
        - tex: (B, 4, H, W)
        - output: (B, 5, H, W)
    """
    if not isinstance(tex, torch.Tensor) or tex.ndim != 4 or tex.shape[1] != 4 or not tex.is_floating_point():
        desc = tuple(tex.shape) if isinstance(tex, torch.Tensor) else type(tex).__name__
        raise InputError(f"tex must be a float tensor of shape (B, 4, H, W), got {desc}")
    B, _, H, W = tex.shape
    if fragments.face_id.shape != (B, H, W):
        raise InputError(f"fragments are {tuple(fragments.face_id.shape)}, tex is {(B, 4, H, W)}")
    bg = None
    if background is not None:
        bg = torch.as_tensor(background, dtype=tex.dtype, device=tex.device).reshape(-1)
        if bg.numel() != 3 or not bool(torch.isfinite(bg).all()):
            raise InputError(f"background must be None or three finite floats (r, g, b), got {background!r}")
    if backend == "numba" or (backend == "auto" and tex.device.type == "cpu" and _HAVE_NUMBA):
        bg_np = np.zeros(3, np.float64) if bg is None else bg.detach().double().numpy()
        return _CompositeNumba.apply(tex, fragments.face_id, bg_np, bg is not None)
    cov = fragments.mask.unsqueeze(1).to(tex.dtype)  # (B, 1, H, W)
    rgba = tex * cov
    rgb, a = rgba[:, :3], rgba[:, 3:]
    if bg is not None:
        rgb = rgb + (1 - a) * bg.view(1, 3, 1, 1)
    return torch.cat([rgb, a, cov], 1)
