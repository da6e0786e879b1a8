"""Frames of a skinned drawing, one draw order per frame.

A frame is drawn part by part, back to front in the frame's order, each part over the ones
behind it (premultiplied "over"): the project's rasteriser (:func:`neuralpuppet.render.rasterize`,
stage 1: the face per pixel centre and its barycentrics) followed by the interpolation of the
rest positions of the face's corners (the texture coordinates) and a bilinear lookup of the
premultiplied drawing there, done here in numpy on the covered pixels only
(:func:`neuralpuppet.render.render` runs every stage over the whole frame and takes one draw
order per batch: 100 frames of char1 took 18 s through it against 9 s this way, and its
antialiasing, there for silhouette gradients, is not needed when the drawing's own alpha
edge is the silhouette). The mesh
reaches a pixel past the mask, so the silhouette is the drawing's own alpha edge, sampled
bilinearly: soft, not the staircase of triangle edges.

The label map takes, per pixel, the top-most part whose alpha there exceeds 0.5 (0 background),
as gbot's label maps do.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Canvas:
    """One fixed framing for every frame: frame pixel = (texture pixel - origin) * scale.

    Attributes:
        origin: (x0, y0) texture pixels at the frame's top-left corner.
        scale: frame pixels per texture pixel.
        size: (W, H) of the frames.
    """

    origin: tuple[float, float]
    scale: float
    size: tuple[int, int]

    def to_frame(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, float) - np.asarray(self.origin)) * self.scale


def fit_canvas(points: np.ndarray, max_size: int, margin: float = 0.04) -> Canvas:
    """The canvas that holds every point (..., 2) of every frame with a margin, its longest
    side at most ``max_size`` pixels (scale at most 1: never magnified)."""
    p = np.asarray(points, float).reshape(-1, 2)
    lo, hi = p.min(0), p.max(0)
    pad = margin * float((hi - lo).max()) + 2.0
    lo, hi = np.floor(lo - pad), np.ceil(hi + pad)
    ext = hi - lo
    s = min(1.0, float(max_size) / float(ext.max()))
    size = (int(np.ceil(ext[0] * s)), int(np.ceil(ext[1] * s)))
    return Canvas((float(lo[0]), float(lo[1])), s, size)


def texture_atlas(texture: np.ndarray, scale: float) -> np.ndarray:
    """(Ha, Wa, 4) float32 premultiplied RGBA in [0, 1] of the drawing, area-filtered to
    ``scale`` (texture coordinates are normalised, so the filtered atlas takes the same ones)."""
    import cv2

    a = texture.astype(np.float32) / 255.0
    a[..., :3] *= a[..., 3:]
    if scale < 0.999:
        H, W = texture.shape[:2]
        a = cv2.resize(a, (max(1, round(W * scale)), max(1, round(H * scale))), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(a)


def bilinear(atlas: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup, border texels repeated.

    Args:
        atlas: (Ha, Wa, C) float.
        uv: (M, 2) normalised coordinates (texel (r, c) centred at ((c + .5) / Wa, (r + .5) / Ha)).

    Returns:
        (M, C) float.
    """
    Ha, Wa = atlas.shape[:2]
    x = uv[:, 0] * Wa - 0.5
    y = uv[:, 1] * Ha - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None].astype(atlas.dtype), (y - y0)[:, None].astype(atlas.dtype)
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    xa, xb = np.clip(x0, 0, Wa - 1), np.clip(x0 + 1, 0, Wa - 1)
    ya, yb = np.clip(y0, 0, Ha - 1), np.clip(y0 + 1, 0, Ha - 1)
    return ((atlas[ya, xa] * (1 - fx) + atlas[ya, xb] * fx) * (1 - fy)
            + (atlas[yb, xa] * (1 - fx) + atlas[yb, xb] * fx) * fy)


def render_frames(vertices_px: np.ndarray, faces: np.ndarray, uv: np.ndarray, face_part: np.ndarray,
                  part_layers: np.ndarray, atlas: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Render N frames.

    Args:
        vertices_px: (N, V, 2) frame pixels.
        faces: (F, 3) int64; uv (V, 2) in [0, 1]; face_part (F,) int64.
        part_layers: (N, K) int64 draw layer of each part per frame (higher = in front).
        atlas: (Ha, Wa, 4) premultiplied (:func:`texture_atlas`).
        size: (W, H).

    Returns:
        rgba (N, H, W, 4) uint8 straight alpha, labels (N, H, W) uint8 (part + 1, 0 background).
    """
    import torch

    from neuralpuppet.render.rasterize import rasterize
    from neuralpuppet.utils.images import unpremultiply

    W, H = size
    N = len(vertices_px)
    K = int(np.asarray(part_layers).shape[1])
    pieces = []  # per part: its faces, its vertices, its faces on them
    for k in range(K):
        fk = np.nonzero(face_part == k)[0]
        used = np.unique(faces[fk])
        pieces.append((fk, used, torch.as_tensor(np.searchsorted(used, faces[fk]), dtype=torch.int64)))
    corner_uv = uv[faces]  # (F, 3, 2)
    rgba = np.zeros((N, H, W, 4), np.uint8)
    labels = np.zeros((N, H, W), np.uint8)
    for n in range(N):
        img = np.zeros((H, W, 4), np.float32)
        for k in np.argsort(part_layers[n], kind="stable"):  # back to front, premultiplied "over"
            fk, used, local = pieces[k]
            if len(fk) == 0:
                continue
            v = vertices_px[n, used]  # (Vk, 2)
            x0, y0 = np.maximum(np.floor(v.min(0)).astype(int), 0)
            x1, y1 = np.minimum(np.ceil(v.max(0)).astype(int) + 1, (W, H))
            if x1 <= x0 or y1 <= y0:
                continue
            box = np.array([x1 - x0, y1 - y0], float)
            vt = torch.as_tensor((v - (x0, y0)) / box, dtype=torch.float64)[None]  # the part's box only
            frags = rasterize(vt, local, torch.zeros(len(fk), dtype=torch.int64), y1 - y0, x1 - x0)
            fid = frags.face_id[0].numpy()
            rows, cols = np.nonzero(fid)
            face = fk[fid[rows, cols] - 1]
            bary = frags.bary[0].numpy()[rows, cols]  # (M, 3)
            col = bilinear(atlas, np.einsum("mk,mkc->mc", bary, corner_uv[face]))  # (M, 4) premultiplied
            rows, cols = rows + y0, cols + x0
            img[rows, cols] = col + (1.0 - col[:, 3:]) * img[rows, cols]
            top = col[:, 3] > 0.5
            labels[n, rows[top], cols[top]] = k + 1
        rgba[n] = unpremultiply(img)
    return rgba, labels
