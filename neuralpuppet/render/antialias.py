"""Stage 4: analytic antialiasing, the stage that gives silhouettes a gradient.

Rasterised colours are piecewise constant in the triangle ids, so they have no gradient
with respect to where an edge lies. Following nvdiffrast (Laine et al. 2020, section 4), this
stage looks at every pair of horizontally or vertically adjacent pixels whose colours come
from different surfaces (two parts, or a part and the background), finds where the boundary
of the front surface crosses the segment joining the two pixel centres, and blends the two
colours by how far past the midpoint the edge lies. The boundary is found by walking from
the front pixel's triangle towards the back pixel across internal edges of its part (up to
8 triangles), so parts meshed finer than the pixel grid still get their true outline:

- crossing at distance ``t`` (pixels, 0..1) from the front pixel's centre towards the back
  pixel; ``t > .5``: the back pixel is covered by the front surface over ``t - .5`` of its
  width and gets ``(t - .5) * (c_front - c_back)`` added; ``t < .5``: the front pixel loses
  ``.5 - t`` of its width to the back surface and gets ``(.5 - t) * (c_back - c_front)``.

For an axis-aligned edge this equals exact box-filtered coverage, so the gradient of the
summed output with respect to an edge position is the colour step times the edge length,
with the right sign. ``t`` is computed in torch from the vertex positions, so autograd
carries that gradient to the edge's two endpoints. As in nvdiffrast each edge is handled
only by the pixel pairs across it that it is more perpendicular to (|dx| <= |dy|:
horizontal pairs, otherwise vertical pairs), which avoids counting a pixel twice and the
ill-conditioned crossings of edges nearly parallel to the pair.

Surfaces are told apart by ``face_group`` (the part of each face): pairs inside one part
are continuous in colour and are left alone, so fold-overs inside one part get interior
gradients but no edge gradient. Edges at exactly 45 degrees switch between the two pair
axes under an infinitesimal move, so there the gradient is one-sided (as in nvdiffrast).
"""

from __future__ import annotations

import numpy as np
import torch

from neuralpuppet.errors import InputError
from neuralpuppet.render._validate import check_faces, check_per_face, check_vertices
from neuralpuppet.render.rasterize import _HAVE_NUMBA, Fragments, draw_rank

if _HAVE_NUMBA:
    from neuralpuppet.render import _kernels

_EPS = 1e-6


def antialias(color: torch.Tensor, fragments: Fragments, vertices: torch.Tensor, faces: torch.Tensor,
              face_layer: torch.Tensor, face_group: torch.Tensor | None = None,
              backend: str = "auto", face_adjacency: torch.Tensor | None = None) -> torch.Tensor:
    """Blend colours across silhouette and layer edges, differentiably in the vertices.

    Args:
        color: (B, C, H, W) float image to antialias (already composited over the
            background, or premultiplied over transparent black).
        fragments: the :class:`Fragments` the image was shaded from.
        vertices: (B, V, 2) normalised vertex positions given to ``rasterize``.
        faces: (F, 3) int64.
        face_layer: (F,) int64 draw order given to ``rasterize``.
        face_group: (F,) int64 surface id per face (the part); pixel pairs are blended only
            where the group differs or one side is empty. Defaults to ``face_layer``.
        backend: "auto" (numba pair search on the CPU, torch elsewhere), "numba" or "torch".
            The blend itself is torch in both cases.
        face_adjacency: (F, 3) int64 from :func:`compute_face_adjacency` (computed when None; pass it
            to save that work on every call).

    Returns:
        (B, C, H, W) antialiased image. Each output pixel is a convex combination of the
        input pixel and its neighbours, so values stay in the input's range.

    Shape:
        - color: (B, C, H, W)
        - vertices: (B, V, 2)
        - output: (B, C, H, W)
    """
    if not isinstance(color, torch.Tensor) or color.ndim != 4 or not color.is_floating_point():
        desc = tuple(color.shape) if isinstance(color, torch.Tensor) else type(color).__name__
        raise InputError(f"color must be a float tensor of shape (B, C, H, W), got {desc}")
    B, C, H, W = color.shape
    if fragments.face_id.shape != (B, H, W):
        raise InputError(f"fragments are {tuple(fragments.face_id.shape)}, color is {(B, C, H, W)}")
    vertices = check_vertices(vertices)
    if vertices.shape[0] != B:
        raise InputError(f"vertices have batch {vertices.shape[0]}, color has batch {B}")
    faces = check_faces(faces, vertices.shape[1])
    F = faces.shape[0]
    face_layer = check_per_face(face_layer, F, "face_layer")
    face_group = face_layer if face_group is None else check_per_face(face_group, F, "face_group")

    vpx = vertices * torch.tensor([W, H], dtype=vertices.dtype, device=vertices.device)  # (B, V, 2)
    _, rank = draw_rank(face_layer)
    if face_adjacency is None:
        face_adjacency = compute_face_adjacency(faces, face_group)
    elif not isinstance(face_adjacency, torch.Tensor) or face_adjacency.shape != (F, 3):
        raise InputError(f"face_adjacency must be an (F, 3) int64 tensor from compute_face_adjacency(), F = {F}")
    face_adjacency = face_adjacency.to(device=faces.device, dtype=torch.int64)
    if backend not in ("auto", "numba", "torch"):
        raise InputError(f"backend must be 'auto', 'numba' or 'torch', got {backend!r}")
    use_numba = backend == "numba" or (backend == "auto" and color.device.type == "cpu" and _HAVE_NUMBA)
    if use_numba:
        pairs = _pairs_numba(vpx, faces, face_adjacency, fragments.face_id, rank, face_group)
    else:
        pairs = _pairs_torch(vpx, faces, face_adjacency, fragments.face_id, rank, face_group)
    return _blend(color, vpx, faces, pairs, use_numba)


def _pairs_numba(vpx, faces, adj, face_id, rank, group) -> torch.Tensor:
    """(M, 5) int64 rows (b, front_pix, back_pix, face, edge + 3 * axis) from the numba kernel."""
    B, H, W = face_id.shape
    band, nb = _kernels.jobs_for(B, H)
    v = np.ascontiguousarray(vpx.detach().to(torch.float64).numpy())
    fid, fc = face_id.numpy(), faces.numpy()
    rk, gr = rank.numpy(), group.numpy()
    counts = np.zeros(B * nb, np.int64)
    dummy = np.zeros((0, 5), np.int64)
    ad = adj.numpy()
    with _kernels.threads_for(B * H * W):
        _kernels.aa_pairs(v, fc, ad, fid, rk, gr, band, counts, dummy, True)
    offsets = np.cumsum(counts) - counts
    out = np.zeros((int(counts.sum()), 5), np.int64)
    with _kernels.threads_for(B * H * W):
        _kernels.aa_pairs(v, fc, ad, fid, rk, gr, band, offsets, out, False)
    return torch.from_numpy(out)


def compute_face_adjacency(faces: torch.Tensor, face_group: torch.Tensor) -> torch.Tensor:
    """Neighbour across each edge inside the same surface.

    Args:
        faces: (F, 3) int64; face_group: (F,) int64.

    Returns:
        (F, 3) int64, entry k the face sharing edge (vertex k -> vertex k+1) when exactly two
        faces of the same group share it, else -1 (a boundary: silhouette or layer edge).
    """
    f = faces.detach().cpu().numpy().astype(np.int64)
    grp = face_group.detach().cpu().numpy()
    F = f.shape[0]
    adj = np.full((F, 3), -1, np.int64)
    if F == 0:
        return torch.from_numpy(adj).to(faces.device)
    a, b = f, np.roll(f, -1, axis=1)  # edge k: f[:, k] -> f[:, k+1]
    lo, hi = np.minimum(a, b).ravel(), np.maximum(a, b).ravel()
    key = lo * (int(f.max()) + 1) + hi
    order = np.argsort(key, kind="stable")
    ks = key[order]
    start = np.r_[True, ks[1:] != ks[:-1]]
    run = np.cumsum(start) - 1
    count = np.bincount(run)
    pair = count[run] == 2  # edges shared by exactly two faces
    first = np.flatnonzero(start)
    i = order[pair & start]  # first occurrence of each 2-run
    j = order[first[run[pair & start]] + 1]
    fi, fj = i // 3, j // 3
    same = (grp[fi] == grp[fj]) & (fi != fj)
    adj.reshape(-1)[i[same]] = fj[same]
    adj.reshape(-1)[j[same]] = fi[same]
    return torch.from_numpy(adj).to(faces.device)


def _pairs_torch(vpx, faces, adj, face_id, rank, group) -> torch.Tensor:
    """Same as :func:`_pairs_numba` with torch ops (any device)."""
    B, H, W = face_id.shape
    F = faces.shape[0]
    dev = face_id.device
    safe = (face_id - 1).clamp(min=0)
    key = torch.where(face_id > 0, rank[safe] + 1, torch.zeros_like(face_id)).reshape(-1)  # 0 = empty
    grp = torch.where(face_id > 0, group[safe], torch.full_like(face_id, -1))
    v = vpx.detach().to(torch.float64)
    tri_all = v[:, faces].reshape(B * F, 3, 2)
    rows = []
    for axis in (0, 1):  # 0: horizontal pairs (crossing x), 1: vertical pairs (crossing y)
        if (W if axis == 0 else H) < 2:
            continue
        disc = grp[:, :, :-1] != grp[:, :, 1:] if axis == 0 else grp[:, :-1, :] != grp[:, 1:, :]
        b, r, c = torch.nonzero(disc, as_tuple=True)
        if b.numel() == 0:
            continue
        pa = r * W + c
        pb = pa + (1 if axis == 0 else W)
        a_front = key[b * H * W + pa] > key[b * H * W + pb]
        front = torch.where(a_front, pa, pb)
        back = torch.where(a_front, pb, pa)
        direction = torch.where(a_front, 1.0, -1.0).to(torch.float64).unsqueeze(1)
        f = face_id.reshape(-1)[b * H * W + front] - 1
        along, perp = (0, 1) if axis == 0 else (1, 0)
        fr_r, fr_c = front // W, front % W
        a0 = (fr_c if axis == 0 else fr_r).to(torch.float64).unsqueeze(1) + 0.5
        s = (fr_r if axis == 0 else fr_c).to(torch.float64).unsqueeze(1) + 0.5
        prev = torch.full_like(f, -1)
        t_min = torch.full(f.shape, -_EPS, dtype=torch.float64, device=dev).unsqueeze(1)
        active = torch.ones_like(f, dtype=torch.bool)
        result = torch.full_like(f, -1)  # face * 3 + edge
        for _ in range(_kernels_max_walk()):
            tri = tri_all[b * F + f]  # (N, 3, 2)
            P, Q = tri, tri[:, [1, 2, 0]]
            Pa, Pp, Qa, Qp = P[..., along], P[..., perp], Q[..., along], Q[..., perp]  # (N, 3)
            den = Qp - Pp
            crosses = ((Pp - s) * (Qp - s) <= 0) & (den != 0) & ((adj[f] != prev.unsqueeze(1)) | (prev.unsqueeze(1) < 0))
            x = Pa + (s - Pp) * (Qa - Pa) / torch.where(crosses, den, torch.ones_like(den))
            t = (x - a0) * direction
            valid = crosses & (t >= t_min)
            tk = torch.where(valid, t, torch.full_like(t, float("inf")))
            k = tk.argmin(1, keepdim=True)
            best = tk.gather(1, k).squeeze(1)
            found = active & torch.isfinite(best) & (best <= 1 + _EPS)
            nxt = adj[f].gather(1, k).squeeze(1)
            boundary = found & (nxt < 0)
            d_along = (Qa - Pa).abs().gather(1, k).squeeze(1)
            d_perp = den.abs().gather(1, k).squeeze(1)
            slope_ok = (d_along <= d_perp) if axis == 0 else (d_along < d_perp)
            result = torch.where(boundary & slope_ok, f * 3 + k.squeeze(1), result)
            active = found & (nxt >= 0)
            if not bool(active.any()):
                break
            prev = torch.where(active, f, prev)
            f = torch.where(active, nxt, f)
            t_min = torch.where(active, best - _EPS, t_min.squeeze(1)).unsqueeze(1)
        sel = torch.nonzero(result >= 0).squeeze(1)
        fk = result[sel]
        rows.append(torch.stack([b[sel], front[sel], back[sel], fk // 3, fk % 3 + 3 * axis], 1))
    if not rows:
        return torch.zeros((0, 5), dtype=torch.int64, device=dev)
    return torch.cat(rows, 0)


def _kernels_max_walk() -> int:
    return 8  # same as _kernels.MAX_WALK


def _blend(color: torch.Tensor, vpx: torch.Tensor, faces: torch.Tensor, pairs: torch.Tensor,
           use_numba: bool = False) -> torch.Tensor:
    """Differentiable part: edge crossings of the selected pairs, blend, scatter-add."""
    B, C, H, W = color.shape
    V = vpx.shape[1]
    if pairs.shape[0] == 0:
        return color
    pairs = pairs.to(color.device)
    b, front, back, ff, ek = pairs.unbind(1)
    axis = ek // 3
    k = ek % 3
    dt = vpx.dtype
    vflat = vpx.reshape(B * V, 2)
    P = vflat[b * V + faces[ff, k]]  # (M, 2) edge start, differentiable
    Q = vflat[b * V + faces[ff, (k + 1) % 3]]  # (M, 2) edge end
    horiz = axis == 0
    Pa = torch.where(horiz, P[:, 0], P[:, 1])
    Pp = torch.where(horiz, P[:, 1], P[:, 0])
    Qa = torch.where(horiz, Q[:, 0], Q[:, 1])
    Qp = torch.where(horiz, Q[:, 1], Q[:, 0])
    fr_r, fr_c = front // W, front % W
    a0 = torch.where(horiz, fr_c, fr_r).to(dt) + 0.5  # front centre along the pair
    s = torch.where(horiz, fr_r, fr_c).to(dt) + 0.5  # the pair's line
    direction = torch.where(back > front, 1.0, -1.0).to(dt)
    x = Pa + (s - Pp) * (Qa - Pa) / (Qp - Pp)  # crossing along the pair (den != 0 by selection)
    t = ((x - a0) * direction).clamp(0.0, 1.0) - 0.5  # (M,)
    if use_numba:
        return _BlendNumba.apply(color, t.to(color.dtype), b, front, back)
    col = color.reshape(B, C, H * W)
    cf = col[b, :, front]  # (M, C)
    cb = col[b, :, back]
    diff = cf - cb
    t = t.to(color.dtype).unsqueeze(1)
    chan = torch.arange(C, device=color.device) * (H * W)  # (C,)
    lin_back = (b * (C * H * W) + back).unsqueeze(1) + chan  # (M, C)
    lin_front = (b * (C * H * W) + front).unsqueeze(1) + chan
    idx = torch.cat([lin_back, lin_front], 0).reshape(-1)
    # an edge exactly on the midpoint (t == 0, common when vertices sit on integer pixel
    # positions) gets the one-sided derivative towards the back pixel, not relu's zero
    zero = torch.zeros_like(t)
    w_back = torch.where(t >= 0, t, zero)
    w_front = torch.where(t < 0, -t, zero)
    delta = torch.cat([w_back * diff, -w_front * diff], 0).reshape(-1)
    return color.reshape(-1).index_add(0, idx, delta).view(B, C, H, W)


if _HAVE_NUMBA:
    from torch.autograd.function import once_differentiable

    class _BlendNumba(torch.autograd.Function):
        """The blend of :func:`_blend` by numba: no full-size zero-filled scatter tensors."""

        @staticmethod
        def forward(ctx, color, t, b, front, back):
            B, C, H, W = color.shape
            col = np.ascontiguousarray(color.detach().numpy()).reshape(B, C, H * W)
            tt = np.ascontiguousarray(t.detach().numpy())
            bn, fn, kn = b.numpy(), front.numpy(), back.numpy()
            out = col.copy()
            _kernels.blend_fwd(col, tt, bn, fn, kn, out)
            ctx.np_saved = (col, tt, bn, fn, kn)
            return torch.from_numpy(out).view(B, C, H, W)

        @staticmethod
        @once_differentiable
        def backward(ctx, grad):
            col, tt, bn, fn, kn = ctx.np_saved
            B, C, HW = col.shape
            g = np.ascontiguousarray(grad.to(torch.from_numpy(col[:0, :0, :0]).dtype).numpy()).reshape(B, C, HW)
            gcol = g.copy()
            gt = np.empty_like(tt)
            _kernels.blend_bwd(col, tt, bn, fn, kn, g, gcol, gt)
            return torch.from_numpy(gcol).view(grad.shape), torch.from_numpy(gt), None, None, None
