"""Argument checks shared by the render stages.

Every public stage validates its tensors here before anything reaches a kernel, so that a
NaN vertex or an out-of-range face index raises :class:`~neuralpuppet.errors.InputError`
naming the argument instead of crashing (or silently writing out of bounds) inside numba.
"""

from __future__ import annotations

import torch

from neuralpuppet.errors import InputError

MAX_SIZE = 8192  # pixels per side; the issue asks for 32..2048, larger still works


def check_size(height, width) -> tuple[int, int]:
    """Return ``(height, width)`` as ints in [1, MAX_SIZE] or raise InputError."""
    out = []
    for name, v in (("height", height), ("width", width)):
        if isinstance(v, bool) or not isinstance(v, int):
            try:
                import numpy as np

                if isinstance(v, np.integer):
                    v = int(v)
                else:
                    raise TypeError
            except TypeError:
                raise InputError(f"{name} must be an int, got {type(v).__name__}") from None
        if v < 1 or v > MAX_SIZE:
            raise InputError(f"{name} must lie in [1, {MAX_SIZE}], got {v}")
        out.append(v)
    return out[0], out[1]


def parse_size(size) -> tuple[int, int]:
    """``size`` as int S (square) or (H, W) -> (H, W)."""
    if isinstance(size, (tuple, list)):
        if len(size) != 2:
            raise InputError(f"size must be an int or (H, W), got {size!r}")
        return check_size(size[0], size[1])
    return check_size(size, size)


def check_vertices(vertices, name: str = "vertices") -> torch.Tensor:
    """(B, V, 2) floating tensor with finite values."""
    if not isinstance(vertices, torch.Tensor):
        raise InputError(f"{name} must be a torch.Tensor of shape (B, V, 2), got {type(vertices).__name__}")
    if vertices.ndim != 3 or vertices.shape[-1] != 2:
        raise InputError(f"{name} must have shape (B, V, 2), got {tuple(vertices.shape)}")
    if not vertices.is_floating_point():
        raise InputError(f"{name} must be float32 or float64, got {vertices.dtype}")
    if vertices.shape[0] == 0:
        raise InputError(f"{name} has batch size 0")
    if not bool(torch.isfinite(vertices).all()):
        bad = (~torch.isfinite(vertices)).nonzero()[0].tolist()
        raise InputError(f"{name} holds NaN or inf (first at index {tuple(bad)})")
    return vertices


def check_faces(faces, num_vertices: int, name: str = "faces") -> torch.Tensor:
    """(F, 3) int64 tensor with indices in [0, num_vertices)."""
    if not isinstance(faces, torch.Tensor):
        raise InputError(f"{name} must be a torch.Tensor of shape (F, 3), got {type(faces).__name__}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError(f"{name} must have shape (F, 3), got {tuple(faces.shape)}")
    if faces.dtype not in (torch.int64, torch.int32):
        raise InputError(f"{name} must be int64, got {faces.dtype}")
    if faces.numel():
        lo, hi = int(faces.min()), int(faces.max())
        if lo < 0 or hi >= num_vertices:
            raise InputError(f"{name} holds vertex indices in [{lo}, {hi}], outside [0, {num_vertices})")
    return faces.long()


def check_per_face(x, num_faces: int, name: str) -> torch.Tensor:
    """(F,) integer tensor."""
    if not isinstance(x, torch.Tensor):
        raise InputError(f"{name} must be a torch.Tensor of shape ({num_faces},), got {type(x).__name__}")
    if x.shape != (num_faces,):
        raise InputError(f"{name} must have shape ({num_faces},), got {tuple(x.shape)}")
    if x.is_floating_point() or x.dtype == torch.bool:
        raise InputError(f"{name} must be an integer tensor, got {x.dtype}")
    return x.long()


def check_same_device(**tensors) -> None:
    devs = {k: t.device for k, t in tensors.items() if isinstance(t, torch.Tensor)}
    if len(set(devs.values())) > 1:
        desc = ", ".join(f"{k} on {d}" for k, d in devs.items())
        raise InputError(f"tensors must be on one device, got {desc}")
