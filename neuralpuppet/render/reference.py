"""Slow, obviously correct references for the fast stages (tests and benchmarks only).

- :func:`rasterize_reference`: a Python loop over pixels and triangles with the pixel-centre
  rule, the winner being the highest (layer, face index). Same float64 edge functions as
  the kernels, so triangle ids must match exactly.
- :func:`shade_reference`: the colour of every pixel before antialiasing, from the reference
  ids, barycentrics and a hand-written bilinear lookup.
- :func:`soft_render_reference`: a plain SoftRas-style soft rasteriser in pure torch, every
  pixel against every triangle; the speed baseline of ``benchmarks/render.py``.
"""

from __future__ import annotations

import math

import numpy as np
import torch


def rasterize_reference(vertices, faces, face_layer, height: int, width: int):
    """Reference id buffer and barycentrics.

    Args:
        vertices: (B, V, 2) normalised positions (array-like).
        faces: (F, 3) int; face_layer: (F,) int.

    Returns:
        face_id (B, H, W) int64 (face + 1, 0 empty) and bary (B, H, W, 3) float64 numpy arrays.
    """
    v = np.asarray(vertices, dtype=np.float64) * np.array([width, height], dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    layer = np.asarray(face_layer, dtype=np.int64)
    B = v.shape[0]
    face_id = np.zeros((B, height, width), np.int64)
    bary = np.zeros((B, height, width, 3), np.float64)
    for b in range(B):
        for r in range(height):
            py = r + 0.5
            for c in range(width):
                px = c + 0.5
                best = None
                for f in range(len(faces)):
                    (x0, y0), (x1, y1), (x2, y2) = (tuple(map(float, v[b, i])) for i in faces[f])
                    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
                    if area == 0.0:
                        continue
                    w0 = (x2 - x1) * (py - y1) - (y2 - y1) * (px - x1)
                    w1 = (x0 - x2) * (py - y2) - (y0 - y2) * (px - x2)
                    w2 = (x1 - x0) * (py - y0) - (y1 - y0) * (px - x0)
                    inside = (w0 >= 0 and w1 >= 0 and w2 >= 0) if area > 0 else (w0 <= 0 and w1 <= 0 and w2 <= 0)
                    if inside and (best is None or (layer[f], f) > (layer[best[0]], best[0])):
                        best = (f, (w0 / area, w1 / area, w2 / area))
                if best is not None:
                    face_id[b, r, c] = best[0] + 1
                    bary[b, r, c] = best[1]
    return face_id, bary


def _bilinear(atlas: np.ndarray, u: float, v: float) -> np.ndarray:
    """atlas (C, Ha, Wa); texel centres at (c + .5) / Wa; border clamped."""
    C, Ha, Wa = atlas.shape
    x = min(max(u * Wa - 0.5, 0.0), Wa - 1.0)
    y = min(max(v * Ha - 0.5, 0.0), Ha - 1.0)
    x0, y0 = int(math.floor(x)), int(math.floor(y))
    x1, y1 = min(x0 + 1, Wa - 1), min(y0 + 1, Ha - 1)
    fx, fy = x - x0, y - y0
    return ((1 - fx) * (1 - fy) * atlas[:, y0, x0] + fx * (1 - fy) * atlas[:, y0, x1]
            + (1 - fx) * fy * atlas[:, y1, x0] + fx * fy * atlas[:, y1, x1])


def shade_reference(vertices, faces, uvs, face_layer, atlas, height: int, width: int, background=(1.0, 1.0, 1.0)):
    """Reference colours before antialiasing, same compositing as :func:`render`.

    Returns:
        rgba (B, 4, H, W), mask (B, 1, H, W) and face_id (B, H, W) as float64 / int64 numpy.
    """
    face_id, bary = rasterize_reference(vertices, faces, face_layer, height, width)
    faces = np.asarray(faces, dtype=np.int64)
    uvs = np.asarray(uvs, dtype=np.float64)
    atlas = np.asarray(atlas, dtype=np.float64)
    B = face_id.shape[0]
    rgba = np.zeros((B, 4, height, width))
    mask = (face_id > 0).astype(np.float64)[:, None]
    for b in range(B):
        for r in range(height):
            for c in range(width):
                f = face_id[b, r, c] - 1
                if f >= 0:
                    uv = bary[b, r, c] @ uvs[faces[f]]
                    rgba[b, :, r, c] = _bilinear(atlas, uv[0], uv[1])
                if background is not None:
                    rgba[b, :3, r, c] += (1 - rgba[b, 3, r, c]) * np.asarray(background)
    return rgba, mask, face_id


def soft_render_reference(vertices: torch.Tensor, faces: torch.Tensor, uvs: torch.Tensor, face_layer: torch.Tensor,
                          atlas: torch.Tensor, size: int, sigma: float = 1e-4 * 128 ** 2 / 4,
                          gamma: float = 1e-2, background=(1.0, 1.0, 1.0)) -> tuple[torch.Tensor, torch.Tensor]:
    """SoftRas-style soft rasteriser: every pixel against every triangle, in pure torch.

    Per (pixel, face): signed squared distance to the triangle in pixels, coverage
    ``D = sigmoid(sign * d^2 / sigma)``, barycentric UV (clamped), and a softmax over layers
    (SoftRas's aggregation with the layer as depth); one bilinear texture lookup of the
    aggregated premultiplied colour per face would be (P x F) lookups, so, as is common for
    a cheap baseline, the UV is aggregated and sampled once.

    Returns:
        rgb (B, 3, S, S) over ``background`` and mask (B, 1, S, S).
    """
    B = vertices.shape[0]
    S = size
    dt = vertices.dtype
    v = vertices * S  # (B, V, 2)
    tri = v[:, faces]  # (B, F, 3, 2)
    ys, xs = torch.meshgrid(torch.arange(S, dtype=dt) + 0.5, torch.arange(S, dtype=dt) + 0.5, indexing="ij")
    p = torch.stack([xs, ys], -1).reshape(1, S * S, 1, 2)  # (1, P, 1, 2)
    a, b_, c = tri[:, None, :, 0], tri[:, None, :, 1], tri[:, None, :, 2]  # (B, 1, F, 2)

    def cross(u, w):
        return u[..., 0] * w[..., 1] - u[..., 1] * w[..., 0]

    area = cross(b_ - a, c - a)  # (B, 1, F)
    w0 = cross(c - b_, p - b_) / area
    w1 = cross(a - c, p - c) / area
    w2 = 1 - w0 - w1
    inside = (w0 > 0) & (w1 > 0) & (w2 > 0)

    def seg_d2(p0, p1):
        e = p1 - p0
        t = (((p - p0) * e).sum(-1) / (e * e).sum(-1).clamp(min=1e-12)).clamp(0, 1)
        q = p0 + t.unsqueeze(-1) * e
        return ((p - q) ** 2).sum(-1)

    d2 = torch.minimum(torch.minimum(seg_d2(a, b_), seg_d2(b_, c)), seg_d2(c, a))  # (B, P, F)
    D = torch.sigmoid(torch.where(inside, d2, -d2) / sigma)
    z = face_layer.to(dt).view(1, 1, -1) / max(int(face_layer.max()) + 1, 1)
    zmax = z.amax(-1, keepdim=True)
    ew = D * torch.exp((z - zmax) / gamma)
    eb = torch.exp((1e-3 - zmax) / gamma)
    wsum = ew.sum(-1, keepdim=True) + eb
    wgt = ew / wsum  # (B, P, F)
    bw = torch.stack([w0, w1, w2], -1).clamp(0, 1)
    bw = bw / bw.sum(-1, keepdim=True).clamp(min=1e-12)
    uv_f = uvs[faces].to(dt)  # (F, 3, 2)
    uvp = torch.einsum("bpfk,fkc,bpf->bpc", bw, uv_f, wgt)  # (B, P, 2) aggregated UV
    cover = wgt.sum(-1)  # (B, P)
    tex = torch.nn.functional.grid_sample(atlas.to(dt)[None].expand(B, -1, -1, -1),
                                          (uvp / cover.unsqueeze(-1).clamp(min=1e-6) * 2 - 1).view(B, S, S, 2),
                                          align_corners=False)  # (B, 4, S, S)
    mask = (1 - torch.prod(1 - D, dim=-1)).view(B, 1, S, S)
    cov = cover.view(B, 1, S, S)
    rgb = tex[:, :3] * cov + (1 - tex[:, 3:] * cov) * torch.as_tensor(background, dtype=dt).view(1, 3, 1, 1)
    return rgb, mask


def antialias_reference(color, face_id, vertices, faces, face_layer, face_group=None):
    """Loop reference of :func:`neuralpuppet.render.antialias.antialias` (forward only).

    Args: numpy-like color (B, C, H, W), face_id (B, H, W), vertices (B, V, 2) normalised,
    faces (F, 3), face_layer (F,), face_group (F,) or None (= face_layer).

    Returns:
        (B, C, H, W) float64 numpy.
    """
    color = np.asarray(color, dtype=np.float64)
    face_id = np.asarray(face_id)
    faces = np.asarray(faces)
    layer = np.asarray(face_layer)
    group = layer if face_group is None else np.asarray(face_group)
    B, C, H, W = color.shape
    v = np.asarray(vertices, dtype=np.float64) * np.array([W, H], dtype=np.float64)
    out = color.copy()

    # neighbour across edge k (vertex k -> k+1) in the same group, when exactly two faces share it
    owners = {}
    for fi in range(len(faces)):
        for k in range(3):
            owners.setdefault(frozenset((int(faces[fi, k]), int(faces[fi, (k + 1) % 3]))), []).append((fi, k))
    adj = -np.ones((len(faces), 3), np.int64)
    for own in owners.values():
        if len(own) == 2 and group[own[0][0]] == group[own[1][0]] and own[0][0] != own[1][0]:
            adj[own[0]] = own[1][0]
            adj[own[1]] = own[0][0]

    def walk(b, f, along, a0, s, direction):
        """From the front centre along the pair: crossing t of the surface boundary, or None."""
        prev, t_min = -1, -1e-6
        for _ in range(8):
            best = None
            for k in range(3):
                if prev >= 0 and adj[f, k] == prev:
                    continue
                P, Q = v[b, faces[f, k]], v[b, faces[f, (k + 1) % 3]]
                pa, pp, qa, qp = P[along], P[1 - along], Q[along], Q[1 - along]
                if qp == pp or (pp - s) * (qp - s) > 0:
                    continue
                t = (pa + (s - pp) * (qa - pa) / (qp - pp) - a0) * direction
                if t >= t_min and (best is None or t < best[0]):
                    best = (t, k, abs(qa - pa), abs(qp - pp))
            if best is None or best[0] > 1 + 1e-6:
                return None
            if adj[f, best[1]] < 0:
                return best[0], best[2], best[3]
            prev, f, t_min = f, adj[f, best[1]], best[0] - 1e-6
        return None

    def key(f):  # draw precedence: (layer, index); empty lowest
        return (-1, -1) if f < 0 else (int(layer[f]), f)

    for b in range(B):
        for r in range(H):
            for c in range(W):
                for axis, (rb, cb) in enumerate(((r, c + 1), (r + 1, c))):
                    if rb >= H or cb >= W:
                        continue
                    fa, fb = face_id[b, r, c] - 1, face_id[b, rb, cb] - 1
                    ga = group[fa] if fa >= 0 else -1
                    gb = group[fb] if fb >= 0 else -1
                    if ga == gb:
                        continue
                    (fr, bk), f = (((r, c), (rb, cb)), fa) if key(fa) > key(fb) else (((rb, cb), (r, c)), fb)
                    along = axis  # 0: x varies along the pair, 1: y
                    a0 = (fr[1] if axis == 0 else fr[0]) + 0.5
                    s = (fr[0] if axis == 0 else fr[1]) + 0.5
                    direction = 1.0 if (bk[1] - fr[1]) + (bk[0] - fr[0]) > 0 else -1.0
                    found = walk(b, f, along, a0, s, direction)
                    if found is None:
                        continue
                    t, d_along, d_perp = found
                    if not (d_along <= d_perp if axis == 0 else d_along < d_perp):
                        continue
                    t = min(max(t, 0.0), 1.0) - 0.5
                    cf, cbk = color[b, :, fr[0], fr[1]], color[b, :, bk[0], bk[1]]
                    if t > 0:
                        out[b, :, bk[0], bk[1]] += t * (cf - cbk)
                    else:
                        out[b, :, fr[0], fr[1]] += -t * (cbk - cf)
    return out
