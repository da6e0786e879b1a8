"""Stage 2: interpolation of per-vertex attributes through the barycentrics."""

from __future__ import annotations

import torch

from neuralpuppet.errors import InputError
from neuralpuppet.render._validate import check_faces
from neuralpuppet.render.rasterize import _HAVE_NUMBA, Fragments

if _HAVE_NUMBA:
    import numpy as np
    from torch.autograd.function import once_differentiable

    from neuralpuppet.render import _kernels

    class _InterpNumba(torch.autograd.Function):
        """Interpolation by the numba kernels; backward to the barycentrics and attributes."""

        @staticmethod
        def forward(ctx, attr, bary, faces, face_id):
            # attr (Ba, V, C), Ba in {1, B}
            B, H, W = face_id.shape
            band, nb = _kernels.jobs_for(B, H)
            dt = torch.promote_types(attr.dtype, bary.dtype)
            a = np.ascontiguousarray(attr.detach().to(dt).numpy())
            w = np.ascontiguousarray(bary.detach().to(dt).numpy())
            fc, fid = faces.numpy(), face_id.numpy()
            out = np.empty((B, H, W, a.shape[2]), a.dtype)
            with _kernels.threads_for(B * H * W):
                _kernels.interp_fwd(a, fc, fid, w, band, out)
            ctx.np_saved = (a, w, fc, fid, band, nb)
            ctx.dtypes = (attr.dtype, bary.dtype, dt)
            return torch.from_numpy(out)

        @staticmethod
        @once_differentiable
        def backward(ctx, grad):
            a, w, fc, fid, band, nb = ctx.np_saved
            B, H, W = fid.shape
            need_attr = bool(ctx.needs_input_grad[0])
            g = np.ascontiguousarray(grad.to(ctx.dtypes[2]).numpy())
            gbary = np.empty((B, H, W, 3), a.dtype)
            gattr = np.zeros((B * nb if need_attr else 0, a.shape[1], a.shape[2]), np.float64)
            with _kernels.threads_for(B * H * W):
                _kernels.interp_bwd(a, fc, fid, w, g, band, need_attr, gbary, gattr)
            ga = None
            if need_attr:
                ga = gattr.reshape(B, nb, a.shape[1], a.shape[2]).sum(1)
                ga = torch.from_numpy(ga.sum(0, keepdims=True) if a.shape[0] == 1 else ga).to(ctx.dtypes[0])
            return ga, torch.from_numpy(gbary).to(ctx.dtypes[1]), None, None


def interpolate(attr: torch.Tensor, fragments: Fragments, faces: torch.Tensor, backend: str = "auto") -> torch.Tensor:
    """Interpolate vertex attributes at every pixel centre.

    Args:
        attr: (V, C) or (B, V, C) float per-vertex attributes (UVs, colours...).
        fragments: output of :func:`~neuralpuppet.render.rasterize.rasterize`.
        faces: (F, 3) int64, the faces given to ``rasterize``.
        backend: "auto" (numba on the CPU, torch elsewhere), "numba" or "torch".

    Returns:
        (B, H, W, C) attributes, zeros where no face covers the pixel. Differentiable with
        respect to ``attr`` and (through ``fragments.bary``) the vertex positions.

    Shape:
        - attr: (V, C) or (B, V, C)
        - output: (B, H, W, C)
    """
    if not isinstance(attr, torch.Tensor) or attr.ndim not in (2, 3) or not attr.is_floating_point():
        desc = tuple(attr.shape) if isinstance(attr, torch.Tensor) else type(attr).__name__
        raise InputError(f"attr must be a float tensor of shape (V, C) or (B, V, C), got {desc}")
    B, H, W = fragments.face_id.shape
    V = attr.shape[-2]
    faces = check_faces(faces, V)
    F = faces.shape[0]
    C = attr.shape[-1]
    if attr.ndim == 3 and attr.shape[0] not in (1, B):
        raise InputError(f"attr has batch {attr.shape[0]}, fragments have batch {B}")
    fid = fragments.face_id.reshape(-1)
    if fid.numel() and int(fid.max()) > F:
        raise InputError(f"fragments.face_id refers to face {int(fid.max()) - 1}, faces has only {F}")
    if backend == "numba" or (backend == "auto" and attr.device.type == "cpu" and _HAVE_NUMBA):
        a3 = attr.reshape(1, V, C) if attr.ndim == 2 else attr
        return _InterpNumba.apply(a3, fragments.bary, faces, fragments.face_id)
    covered = torch.nonzero(fid > 0).squeeze(1)  # (N,)
    dt = torch.promote_types(attr.dtype, fragments.bary.dtype)
    out = torch.zeros(B * H * W, C, dtype=dt, device=attr.device)
    if covered.numel() == 0:
        return out.view(B, H, W, C)
    if attr.ndim == 2 or attr.shape[0] == 1:
        tri = attr.reshape(V, C)[faces].reshape(F, 3 * C)  # (F, 3C)
        g = torch.index_select(tri, 0, fid[covered] - 1)
    else:
        tri = attr[:, faces].reshape(B * F, 3 * C)  # (B*F, 3C)
        g = torch.index_select(tri, 0, torch.div(covered, H * W, rounding_mode="floor") * F + fid[covered] - 1)
    w = fragments.bary.reshape(-1, 3)[covered]  # (N, 3)
    val = (g.view(-1, 3, C).to(dt) * w.to(dt).unsqueeze(2)).sum(1)  # (N, C)
    return out.index_copy(0, covered, val).view(B, H, W, C)
