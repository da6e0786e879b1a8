"""Stage 1: rasterisation of layered 2D triangles into a triangle-id buffer.

Which triangle covers a pixel is a discrete choice with no gradient, so it is computed
outside autograd: by a compiled numba kernel on the CPU (a bounding-box scan per triangle,
parallel over images and row bands), or by a vectorised torch kernel on any other device.
The barycentrics of each pixel centre are then recomputed in torch from the vertices of the
pixel's triangle, so they carry the interior gradient with respect to vertex positions.

Rules (shared with :func:`neuralpuppet.render.reference.rasterize_reference`):

- A pixel (row r, col c) is covered by a triangle when its centre ``((c+.5), (r+.5))`` in
  pixels lies inside or on the triangle (all three edge functions of the same sign as the
  signed area, zero included). Edge functions are evaluated in float64.
- Triangles of zero area are never drawn. Both orientations are drawn (fold-overs show).
- Where several triangles cover a pixel, the one with the highest ``face_layer`` wins; ties
  within a layer go to the highest face index. This makes overlaps between parts follow the
  draw order and fold-overs inside one part deterministic.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
import torch
from torch.autograd.function import once_differentiable

from neuralpuppet.render._validate import check_faces, check_per_face, check_same_device, check_size, check_vertices

try:  # numba is a hard dependency of the project, but keep the torch path usable without it
    import numba

    from neuralpuppet.render import _kernels

    _HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    _HAVE_NUMBA = False


@dataclass(frozen=True)
class Fragments:
    """What rasterisation hands to the later stages.

    Attributes:
        face_id: (B, H, W) int64, index of the covering face + 1, 0 where empty
            (nvdiffrast's convention). No gradient.
        bary: (B, H, W, 3) float (the vertices' dtype), barycentric coordinates of the pixel
            centre in its face (they sum to 1), zeros where empty. Differentiable with
            respect to the vertex positions given to :func:`rasterize`.
    """

    face_id: torch.Tensor
    bary: torch.Tensor

    @property
    def mask(self) -> torch.Tensor:
        """(B, H, W) bool, pixels covered by some face."""
        return self.face_id > 0

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.face_id.shape)


def draw_rank(face_layer: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Order in which faces are drawn (back to front) and each face's rank in it.

    Args:
        face_layer: (F,) int64 draw order per face.

    Returns:
        order: (F,) int64 face indices sorted by (layer, face index) ascending.
        rank: (F,) int64 position of each face in ``order`` (higher = more in front).
    """
    F = face_layer.shape[0]
    key = face_layer.long() * max(F, 1) + torch.arange(F, device=face_layer.device)
    order = torch.argsort(key)
    rank = torch.empty_like(order)
    rank[order] = torch.arange(F, device=face_layer.device)
    return order, rank


# ---------------------------------------------------------------------------------------
# id-buffer kernels (no gradient)
# ---------------------------------------------------------------------------------------
if _HAVE_NUMBA:

    @numba.njit(parallel=True, cache=True, nogil=True)
    def _raster_numba(verts, faces, order, H, W, band, out):  # pragma: no cover - compiled
        # verts (B, V, 2) float64 pixel coords; faces (F, 3) int64; order (F,) back to front;
        # out (B, H, W) int64, zero-initialised: face index + 1 of the last face drawn.
        B = verts.shape[0]
        nb = (H + band - 1) // band
        for job in numba.prange(B * nb):
            b = job // nb
            r0 = (job % nb) * band
            r1 = min(H, r0 + band)
            for k in range(order.shape[0]):
                f = order[k]
                i0 = faces[f, 0]
                i1 = faces[f, 1]
                i2 = faces[f, 2]
                x0 = verts[b, i0, 0]
                y0 = verts[b, i0, 1]
                x1 = verts[b, i1, 0]
                y1 = verts[b, i1, 1]
                x2 = verts[b, i2, 0]
                y2 = verts[b, i2, 1]
                area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
                if area == 0.0:
                    continue
                ymin = min(y0, min(y1, y2))
                ymax = max(y0, max(y1, y2))
                xmin = min(x0, min(x1, x2))
                xmax = max(x0, max(x1, x2))
                # pixel centres c + .5 inside [xmin, xmax]; clamp first so huge values stay ints
                rs = max(r0, int(math.ceil(max(min(ymin, H + 1.0), -1.0) - 0.5)))
                re = min(r1 - 1, int(math.floor(max(min(ymax, H + 1.0), -1.0) - 0.5)))
                if rs > re:
                    continue
                cs = max(0, int(math.ceil(max(min(xmin, W + 1.0), -1.0) - 0.5)))
                ce = min(W - 1, int(math.floor(max(min(xmax, W + 1.0), -1.0) - 0.5)))
                if cs > ce:
                    continue
                pos = area > 0.0
                for r in range(rs, re + 1):
                    py = r + 0.5
                    for c in range(cs, ce + 1):
                        px = c + 0.5
                        w0 = (x2 - x1) * (py - y1) - (y2 - y1) * (px - x1)
                        w1 = (x0 - x2) * (py - y2) - (y0 - y2) * (px - x2)
                        w2 = (x1 - x0) * (py - y0) - (y1 - y0) * (px - x0)
                        if pos:
                            inside = w0 >= 0.0 and w1 >= 0.0 and w2 >= 0.0
                        else:
                            inside = w0 <= 0.0 and w1 <= 0.0 and w2 <= 0.0
                        if inside:
                            out[b, r, c] = f + 1


def _band_rows(B: int, H: int) -> int:
    """Rows per parallel job: enough jobs to keep every thread busy, at least 8 rows each."""
    threads = max(1, numba.get_num_threads() if _HAVE_NUMBA else os.cpu_count() or 1)
    bands = max(1, math.ceil(4 * threads / B))
    return max(8, math.ceil(H / bands))


def _face_ids_numba(vpx: torch.Tensor, faces: torch.Tensor, order: torch.Tensor, H: int, W: int) -> torch.Tensor:
    B = vpx.shape[0]
    verts = np.ascontiguousarray(vpx.detach().numpy(), dtype=np.float64)
    out = np.zeros((B, H, W), dtype=np.int64)
    with _kernels.threads_for(B * H * W):
        _raster_numba(verts, faces.numpy(), order.numpy(), H, W, _band_rows(B, H), out)
    return torch.from_numpy(out)


def _face_ids_torch(vpx: torch.Tensor, faces: torch.Tensor, rank: torch.Tensor, order: torch.Tensor,
                    H: int, W: int, chunk: int = 1 << 22) -> torch.Tensor:
    """Device-agnostic id buffer: every (face, pixel) pair inside the face's bounding box.

    Same rules and float64 arithmetic as the numba kernel; the winner of a pixel is the
    covering face of highest draw rank (``scatter_reduce`` with ``amax``).
    """
    B = vpx.shape[0]
    F = faces.shape[0]
    dev = vpx.device
    v = vpx.detach().to(torch.float64)
    tri = v[:, faces]  # (B, F, 3, 2)
    x0, y0 = tri[..., 0, 0], tri[..., 0, 1]
    x1, y1 = tri[..., 1, 0], tri[..., 1, 1]
    x2, y2 = tri[..., 2, 0], tri[..., 2, 1]
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)  # (B, F)
    lo = tri.amin(dim=2).clamp(-1.0, float(max(H, W) + 1))
    hi = tri.amax(dim=2).clamp(-1.0, float(max(H, W) + 1))
    cs = torch.ceil(lo[..., 0] - 0.5).long().clamp(min=0)
    ce = torch.floor(hi[..., 0] - 0.5).long().clamp(max=W - 1)
    rs = torch.ceil(lo[..., 1] - 0.5).long().clamp(min=0)
    re = torch.floor(hi[..., 1] - 0.5).long().clamp(max=H - 1)
    nx = (ce - cs + 1).clamp(min=0)
    ny = (re - rs + 1).clamp(min=0)
    n = torch.where(area != 0, nx * ny, torch.zeros_like(nx)).reshape(-1)  # (B*F,)
    best = torch.zeros(B * H * W, dtype=torch.int64, device=dev)
    bf_all = torch.nonzero(n > 0).squeeze(1)
    if bf_all.numel() == 0:
        return best.view(B, H, W)
    counts_all = n[bf_all]
    csum = torch.cumsum(counts_all, 0)
    start = 0
    while start < bf_all.numel():
        # take faces until about `chunk` candidate pixels
        base = csum[start - 1] if start > 0 else torch.zeros((), dtype=torch.int64, device=dev)
        stop = int(torch.searchsorted(csum, base + chunk, right=True))
        stop = max(stop, start + 1)
        bf = bf_all[start:stop]
        cnt = counts_all[start:stop]
        idx = torch.repeat_interleave(torch.arange(bf.numel(), device=dev), cnt)
        off = torch.arange(idx.numel(), device=dev) - (torch.cumsum(cnt, 0) - cnt)[idx]
        g = bf[idx]
        b = g // F
        f = g % F
        nxg = nx.reshape(-1)[g]
        r = rs.reshape(-1)[g] + off // nxg
        c = cs.reshape(-1)[g] + off % nxg
        px = c.to(torch.float64) + 0.5
        py = r.to(torch.float64) + 0.5
        X0, Y0, X1, Y1 = x0.reshape(-1)[g], y0.reshape(-1)[g], x1.reshape(-1)[g], y1.reshape(-1)[g]
        X2, Y2, A = x2.reshape(-1)[g], y2.reshape(-1)[g], area.reshape(-1)[g]
        w0 = (X2 - X1) * (py - Y1) - (Y2 - Y1) * (px - X1)
        w1 = (X0 - X2) * (py - Y2) - (Y0 - Y2) * (px - X2)
        w2 = (X1 - X0) * (py - Y0) - (Y1 - Y0) * (px - X0)
        pos = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
        neg = (w0 <= 0) & (w1 <= 0) & (w2 <= 0)
        inside = torch.where(A > 0, pos, neg)
        pix = (b * H + r) * W + c
        best.scatter_reduce_(0, pix[inside], rank[f[inside]] + 1, reduce="amax")
        start = stop
    out = torch.where(best > 0, order[(best - 1).clamp(min=0)] + 1, best)
    return out.view(B, H, W)


# ---------------------------------------------------------------------------------------
# differentiable barycentrics
# ---------------------------------------------------------------------------------------
def pixel_centres(height: int, width: int, dtype=torch.float32, device="cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """(H, W) x and y of pixel centres in pixels: ``c + .5`` and ``r + .5``."""
    ys = torch.arange(height, dtype=dtype, device=device) + 0.5
    xs = torch.arange(width, dtype=dtype, device=device) + 0.5
    return xs.view(1, width).expand(height, width), ys.view(height, 1).expand(height, width)


class _BaryNumba(torch.autograd.Function):
    """Barycentrics by the numba kernels; backward gives dL/dvertices_px analytically."""

    @staticmethod
    def forward(ctx, vpx, faces, face_id):
        B, H, W = face_id.shape
        band, nb = _kernels.jobs_for(B, H)
        v = np.ascontiguousarray(vpx.detach().numpy())
        fc, fid = faces.numpy(), face_id.numpy()
        out = np.empty((B, H, W, 3), v.dtype)
        with _kernels.threads_for(B * H * W):
            _kernels.bary_fwd(v, fc, fid, band, out)
        ctx.np_saved = (v, fc, fid, out, band, nb)
        ctx.dtype = vpx.dtype
        return torch.from_numpy(out)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        v, fc, fid, bary, band, nb = ctx.np_saved
        B, V = v.shape[:2]
        g = np.ascontiguousarray(grad.to(ctx.dtype).numpy())
        gbuf = np.zeros((B * nb, V, 2), np.float64)
        with _kernels.threads_for(fid.size):
            _kernels.bary_bwd(v, fc, fid, bary, g, band, gbuf)
        return torch.from_numpy(gbuf.reshape(B, nb, V, 2).sum(1)).to(ctx.dtype), None, None


def barycentrics(vertices_px: torch.Tensor, faces: torch.Tensor, face_id: torch.Tensor,
                 backend: str = "auto") -> torch.Tensor:
    """Barycentric coordinates of every pixel centre in its face, differentiable.

    Args:
        vertices_px: (B, V, 2) float vertex positions in pixels.
        faces: (F, 3) int64.
        face_id: (B, H, W) int64 face index + 1, 0 = empty.

    Returns:
        (B, H, W, 3) barycentrics (zeros where empty), same dtype as ``vertices_px``.
    """
    if backend == "numba" or (backend == "auto" and vertices_px.device.type == "cpu" and _HAVE_NUMBA):
        return _BaryNumba.apply(vertices_px, faces, face_id)
    B, H, W = face_id.shape
    F = faces.shape[0]
    dt, dev = vertices_px.dtype, vertices_px.device
    flat = face_id.reshape(B, H * W)
    covered = torch.nonzero(flat.reshape(-1) > 0).squeeze(1)  # (N,) flat pixel index
    bary = torch.zeros(B * H * W, 3, dtype=dt, device=dev)
    if covered.numel() == 0:
        return bary.view(B, H, W, 3)
    b = covered // (H * W)
    pix = covered % (H * W)
    tri = vertices_px[:, faces].reshape(B * F, 6)  # (B*F, 6): x0 y0 x1 y1 x2 y2
    g = torch.index_select(tri, 0, b * F + flat.reshape(-1)[covered] - 1)  # (N, 6)
    px = (pix % W).to(dt) + 0.5
    py = torch.div(pix, W, rounding_mode="floor").to(dt) + 0.5
    x0, y0, x1, y1, x2, y2 = g.unbind(1)
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    w0 = (x2 - x1) * (py - y1) - (y2 - y1) * (px - x1)
    w1 = (x0 - x2) * (py - y2) - (y0 - y2) * (px - x2)
    w2 = (x1 - x0) * (py - y0) - (y1 - y0) * (px - x0)
    w = torch.stack([w0, w1, w2], 1) / area.unsqueeze(1)  # (N, 3)
    bary = bary.index_copy(0, covered, w)
    return bary.view(B, H, W, 3)


def rasterize(vertices: torch.Tensor, faces: torch.Tensor, face_layer: torch.Tensor, height: int, width: int,
              backend: str = "auto") -> Fragments:
    """Rasterise layered 2D triangles.

    Args:
        vertices: (B, V, 2) float32/float64 positions in normalised coordinates
            (x_px = x * width, y_px = y * height).
        faces: (F, 3) int64 vertex indices.
        face_layer: (F,) int64 draw order per face (higher = in front).
        height, width: output size in pixels.
        backend: "auto" (numba on the CPU, torch elsewhere), "numba" or "torch".

    Returns:
        :class:`Fragments` with ``face_id`` (B, H, W) int64 and ``bary`` (B, H, W, 3).

    Shape:
        - vertices: (B, V, 2)
        - faces: (F, 3), face_layer: (F,)
        - output: face_id (B, H, W), bary (B, H, W, 3)

    Example:
        >>> v = torch.tensor([[[0.1, 0.1], [0.9, 0.1], [0.1, 0.9]]])
        >>> frags = rasterize(v, torch.tensor([[0, 2, 1]]), torch.tensor([0]), 8, 8)
        >>> frags.face_id.shape
        torch.Size([1, 8, 8])
    """
    from neuralpuppet.errors import InputError

    H, W = check_size(height, width)
    vertices = check_vertices(vertices)
    faces = check_faces(faces, vertices.shape[1])
    face_layer = check_per_face(face_layer, faces.shape[0], "face_layer")
    check_same_device(vertices=vertices, faces=faces, face_layer=face_layer)
    if backend not in ("auto", "numba", "torch"):
        raise InputError(f"backend must be 'auto', 'numba' or 'torch', got {backend!r}")
    scale = torch.tensor([W, H], dtype=vertices.dtype, device=vertices.device)
    vpx = vertices * scale  # (B, V, 2) pixels
    order, rank = draw_rank(face_layer)
    use_numba = backend == "numba" or (backend == "auto" and vertices.device.type == "cpu" and _HAVE_NUMBA)
    if use_numba:
        if vertices.device.type != "cpu":
            raise InputError("backend='numba' needs CPU tensors")
        # float64 pixel positions computed exactly as the reference does: x * W in float64
        face_id = _face_ids_numba(vertices.detach().double() * torch.tensor([W, H], dtype=torch.float64),
                                  faces, order, H, W)
    else:
        face_id = _face_ids_torch(vertices.detach().double() * torch.tensor([W, H], dtype=torch.float64,
                                                                           device=vertices.device),
                                  faces, rank, order, H, W)
    return Fragments(face_id=face_id, bary=barycentrics(vpx, faces, face_id, backend))
