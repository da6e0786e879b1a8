"""The renderer R(V, F, I_uv): the four stages chained, and a module holding a puppet.

Output convention: ``rgba`` is **premultiplied** colour composited over the background,
``rgb = c * a + (1 - a) * background``; with ``background=None`` the background is
transparent black, so ``rgba`` is plain premultiplied RGBA. ``mask`` is the coverage of the
mesh, R(V, F, I^1) of the paper (a white texture over black), independent of the atlas alpha.
Both are antialiased, so both have gradients at silhouettes and layer boundaries.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from neuralpuppet.errors import InputError
from neuralpuppet.render._validate import check_faces, check_per_face, check_vertices, parse_size
from neuralpuppet.render.antialias import antialias as antialias_stage
from neuralpuppet.render.antialias import compute_face_adjacency
from neuralpuppet.render.composite import composite
from neuralpuppet.render.interpolate import interpolate
from neuralpuppet.render.rasterize import Fragments, rasterize
from neuralpuppet.render.texture import texture


@dataclass(frozen=True)
class RenderOutput:
    """Result of a render.

    Attributes:
        rgba: (B, 4, H, W) float in [0, 1]; rgb premultiplied and composited over the
            background (transparent black when ``background`` is None), a = coverage times
            atlas alpha.
        mask: (B, 1, H, W) float in [0, 1], coverage R(V, F, I^1), antialiased.
        fragments: the :class:`Fragments` of the render (B, H, W).
    """

    rgba: torch.Tensor
    mask: torch.Tensor
    fragments: Fragments

    @property
    def rgb(self) -> torch.Tensor:
        """(B, 3, H, W) colour over the background."""
        return self.rgba[:, :3]

    @property
    def alpha(self) -> torch.Tensor:
        """(B, 1, H, W)."""
        return self.rgba[:, 3:]


def premultiply_atlas(atlas_rgba_uint8: np.ndarray, dtype=torch.float32, device="cpu") -> torch.Tensor:
    """(Ha, Wa, 4) uint8 RGBA -> (4, Ha, Wa) float premultiplied in [0, 1]."""
    a = torch.as_tensor(np.ascontiguousarray(atlas_rgba_uint8), device=device).to(dtype) / 255.0
    a = a.permute(2, 0, 1).contiguous()
    return torch.cat([a[:3] * a[3:], a[3:]], 0)


def _parse_background(background, dtype, device) -> torch.Tensor | None:
    if background is None:
        return None
    try:
        bg = torch.as_tensor(background, dtype=dtype, device=device).reshape(-1)
    except (TypeError, ValueError, RuntimeError):
        raise InputError(f"background must be None or (r, g, b) floats, got {background!r}") from None
    if bg.numel() != 3 or not bool(torch.isfinite(bg).all()):
        raise InputError(f"background must be None or three finite floats (r, g, b), got {background!r}")
    return bg.view(1, 3, 1, 1)


def render(vertices: torch.Tensor, faces: torch.Tensor, uvs: torch.Tensor, face_layer: torch.Tensor,
           atlas: torch.Tensor, size, background=(1.0, 1.0, 1.0), face_group: torch.Tensor | None = None,
           antialias: bool = True, backend: str = "auto",
           face_adjacency: torch.Tensor | None = None) -> RenderOutput:
    """Render layered textured 2D meshes: rasterize -> interpolate -> texture -> antialias.

    Args:
        vertices: (B, V, 2) float normalised positions (x * W, y * H are pixels).
        faces: (F, 3) int64.
        uvs: (V, 2) float atlas coordinates in [0, 1].
        face_layer: (F,) int64 draw order (higher = in front).
        atlas: (4, Ha, Wa) float premultiplied RGBA in [0, 1] (see :func:`premultiply_atlas`).
        size: int S or (H, W).
        background: (r, g, b) in [0, 1], or None for transparent.
        face_group: (F,) int64 part per face; edges between groups get antialiased. Defaults
            to ``face_layer``.
        antialias: False skips the last stage (no silhouette gradients).
        backend: "auto" (compiled numba kernels on the CPU, torch elsewhere), "numba" or
            "torch" (the device-agnostic path, also used on CUDA).
        face_adjacency: (F, 3) int64 from
            :func:`~neuralpuppet.render.antialias.compute_face_adjacency` (computed when None).

    Returns:
        :class:`RenderOutput` with rgba (B, 4, H, W), mask (B, 1, H, W) and the fragments.

    Example:
        >>> v = torch.tensor([[[0.1, 0.1], [0.9, 0.1], [0.1, 0.9]]])
        >>> out = render(v, torch.tensor([[0, 2, 1]]), torch.rand(3, 2), torch.tensor([0]),
        ...              torch.ones(4, 4, 4), 16)
        >>> out.rgba.shape, out.mask.shape
        (torch.Size([1, 4, 16, 16]), torch.Size([1, 1, 16, 16]))
    """
    H, W = parse_size(size)
    vertices = check_vertices(vertices)
    faces = check_faces(faces, vertices.shape[1])
    if not isinstance(uvs, torch.Tensor) or uvs.shape != (vertices.shape[1], 2) or not uvs.is_floating_point():
        desc = tuple(uvs.shape) if isinstance(uvs, torch.Tensor) else type(uvs).__name__
        raise InputError(f"uvs must be a float tensor of shape ({vertices.shape[1]}, 2), got {desc}")
    if not isinstance(atlas, torch.Tensor) or atlas.ndim != 3 or atlas.shape[0] != 4:
        desc = tuple(atlas.shape) if isinstance(atlas, torch.Tensor) else type(atlas).__name__
        raise InputError(f"atlas must be a (4, Ha, Wa) float tensor, got {desc}")
    face_layer = check_per_face(face_layer, faces.shape[0], "face_layer")
    dt = vertices.dtype
    bg = _parse_background(background, dt, vertices.device)
    bg = None if bg is None else bg.reshape(3)

    frags = rasterize(vertices, faces, face_layer, H, W, backend)  # (B, H, W), (B, H, W, 3)
    uv = interpolate(uvs.to(dt), frags, faces, backend)  # (B, H, W, 2)
    tex = texture(atlas.to(dt), uv, frags.mask, backend)  # (B, 4, H, W) premultiplied, 0 where empty
    img = composite(tex, frags, bg, backend)  # (B, 5, H, W) rgb, a, coverage
    if antialias:
        img = antialias_stage(img, frags, vertices, faces, face_layer, face_group, backend, face_adjacency)
        # A pixel next to several edges (slivers, folded triangles of a poor fit) takes one blend
        # per edge pair; their weights can add up past 1 and extrapolate out of [0, 1] (seen: up to
        # 1.12 after 20 training steps). Images, alpha and coverage are bounded: clamp them.
        img = img.clamp(0.0, 1.0)
    rgba, mask = img.split([4, 1], dim=1)  # one backward node (cat), not two zero-filled slices
    return RenderOutput(rgba=rgba, mask=mask, fragments=frags)


class PuppetRenderer(torch.nn.Module):
    """Holds a puppet's faces, UVs, draw order and atlas as buffers and renders vertex sets.

    Args:
        puppet: a :class:`~neuralpuppet.puppet.model.Puppet`.
        device: where the buffers live.
        dtype: float dtype of the UVs and atlas (vertices of either dtype are accepted).

    Example:
        >>> r = PuppetRenderer(puppet)
        >>> out = r(torch.as_tensor(puppet.normalized_vertices()[None], dtype=torch.float32), 128)
    """

    faces: torch.Tensor
    uvs: torch.Tensor
    face_layer: torch.Tensor
    atlas: torch.Tensor
    face_adjacency: torch.Tensor

    def __init__(self, puppet, device="cpu", dtype=torch.float32):
        super().__init__()
        faces = torch.as_tensor(np.asarray(puppet.faces), dtype=torch.int64)
        self.register_buffer("faces", faces.to(device))
        self.register_buffer("uvs", torch.as_tensor(np.asarray(puppet.uvs), dtype=dtype).to(device))
        self.register_buffer("face_layer", torch.as_tensor(np.asarray(puppet.face_part), dtype=torch.int64).to(device))
        self.register_buffer("atlas", premultiply_atlas(puppet.atlas, dtype=dtype, device=device))
        self.register_buffer("face_adjacency", compute_face_adjacency(self.faces, self.face_layer))
        self.num_vertices = int(puppet.num_vertices)

    def forward(self, vertices: torch.Tensor, size, background=(1.0, 1.0, 1.0), antialias: bool = True,
                backend: str = "auto") -> RenderOutput:
        """Render (B, V, 2) normalised vertices at ``size`` (int or (H, W)); see :func:`render`."""
        vertices = check_vertices(vertices)
        if vertices.shape[1] != self.num_vertices:
            raise InputError(f"vertices must have shape (B, {self.num_vertices}, 2) for this puppet, "
                             f"got {tuple(vertices.shape)}")
        return render(vertices, self.faces, self.uvs, self.face_layer, self.atlas, size, background,
                      antialias=antialias, backend=backend, face_adjacency=self.face_adjacency)
