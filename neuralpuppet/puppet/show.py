"""Preview images of a puppet: wireframe over the reference frame, and the atlas.

:func:`draw_wireframe` is the reusable piece (training previews draw deformed meshes with
it); :func:`preview` makes the ``neuralpuppet puppet show`` picture.
"""

from __future__ import annotations

import cv2
import numpy as np

from neuralpuppet.puppet.model import Puppet
from neuralpuppet.utils.images import checkerboard, part_colours


def _flatten(image: np.ndarray) -> np.ndarray:
    """(H, W, 3|4) uint8 -> (H, W, 3) uint8, RGBA composited over a checkerboard."""
    img = np.asarray(image)
    if img.ndim == 2:
        return np.repeat(img[..., None], 3, axis=2)
    if img.shape[2] == 3:
        return img.copy()
    a = img[..., 3:4] / 255.0
    bg = checkerboard(*img.shape[:2])
    return np.round(img[..., :3] * a + bg * (1 - a)).astype(np.uint8)


def draw_wireframe(
    image: np.ndarray,
    vertices_px: np.ndarray,
    faces: np.ndarray,
    vertex_part: np.ndarray,
    joints: np.ndarray | None = None,
    *,
    scale: float = 1.0,
    labels: list[str] | None = None,
    fill_alpha: float = 0.2,
    outline_only: bool = False,
) -> np.ndarray:
    """Draw a layered mesh over an image.

    Args:
        image: (H, W, 3) or (H, W, 4) uint8 (RGBA is composited over a checkerboard).
        vertices_px: (V, 2) float positions in the image's pixels (x right, y down, pixel
            centres at +0.5), e.g. a deformed puppet's vertices times the image size.
        faces: (F, 3) int vertex indices.
        vertex_part: (V,) int part of each vertex; parts are drawn back to front in their
            colour (:func:`part_colours`).
        joints: optional (J, 2) int vertex pairs; drawn as circles at the first vertex.
        scale: the output is the image upscaled by this factor (nearest), lines stay thin.
        labels: optional name of each part; "k name" is written at each part's centre.
        fill_alpha: opacity of the faces' part-coloured fill (0 = edges only).
        outline_only: draw only each part's outline (its boundary edges), not every triangle:
            legible over a small frame with a fine mesh.

    Returns:
        (round(H * scale), round(W * scale), 3) uint8 RGB.
    """
    base = _flatten(image)
    H, W = base.shape[:2]
    Ho, Wo = int(round(H * scale)), int(round(W * scale))
    out = cv2.resize(base, (Wo, Ho), interpolation=cv2.INTER_NEAREST) if (Ho, Wo) != (H, W) else base.copy()
    verts = np.asarray(vertices_px, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    vpart = np.asarray(vertex_part, dtype=np.int64)
    n_parts = int(vpart.max()) + 1 if len(vpart) else 0
    colours = part_colours(max(n_parts, 1))
    shift = 4
    pts = np.round((verts * scale - 0.5) * (1 << shift)).astype(np.int32)  # cv2 pixel-index space
    fpart = vpart[faces[:, 0]] if len(faces) else np.zeros(0, dtype=np.int64)
    for k in range(n_parts):
        fk = faces[fpart == k]
        if not len(fk):
            continue
        col = tuple(int(c) for c in colours[k])
        tris = [pts[f].reshape(-1, 1, 2) for f in fk]
        if fill_alpha > 0:
            layer = out.copy()
            cv2.fillPoly(layer, tris, col, lineType=cv2.LINE_AA, shift=shift)
            out = cv2.addWeighted(layer, fill_alpha, out, 1 - fill_alpha, 0)
        if outline_only:
            e = np.sort(np.concatenate([fk[:, [0, 1]], fk[:, [1, 2]], fk[:, [2, 0]]]), axis=1)
            uniq, count = np.unique(e, axis=0, return_counts=True)
            segs = [pts[b].reshape(-1, 1, 2) for b in uniq[count == 1]]
            cv2.polylines(out, segs, False, col, 1, lineType=cv2.LINE_AA, shift=shift)
        else:
            cv2.polylines(out, tris, True, col, 1, lineType=cv2.LINE_AA, shift=shift)
    r = max(2, int(round(1.5 * max(scale, 1.0))))
    if joints is not None:
        for p, q in np.asarray(joints, dtype=np.int64).reshape(-1, 2):
            c = tuple(int(v) for v in np.round(verts[p] * scale - 0.5).astype(int))
            cv2.circle(out, c, r + 1, (0, 0, 0), -1, lineType=cv2.LINE_AA)
            cv2.circle(out, c, r, (255, 255, 255), -1, lineType=cv2.LINE_AA)
    if labels is not None:
        font_scale = 0.35 * max(1.0, scale / 2)
        for k in range(n_parts):
            sel = vpart == k
            if not sel.any():
                continue
            cx, cy = verts[sel].mean(0) * scale
            text = f"{k} {labels[k]}" if k < len(labels) else str(k)
            (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, font_scale, 1)
            org = (int(cx - tw / 2), int(cy + th / 2))
            cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, font_scale, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, font_scale, tuple(int(c) for c in colours[k]), 1, cv2.LINE_AA)
    return out


def _titled(img: np.ndarray, title: str) -> np.ndarray:
    bar = np.full((22, img.shape[1], 3), 255, dtype=np.uint8)
    cv2.putText(bar, title, (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, img], axis=0)


def preview(puppet: Puppet, scale: float | None = None) -> np.ndarray:
    """The ``puppet show`` picture: wireframe over the reference | atlas with the UV mesh.

    Args:
        scale: upscaling of both panels; None picks one so the reference is ~512 px tall.

    Returns:
        (H', W', 3) uint8 RGB.
    """
    W, H = puppet.image_size
    if scale is None:
        scale = max(1.0, min(8.0, 512.0 / max(H, 1)))
    left = draw_wireframe(
        puppet.reference, puppet.vertices, puppet.faces, puppet.vertex_part, puppet.joints,
        scale=scale, labels=list(puppet.part_names),
    )
    Ha, Wa = puppet.atlas.shape[:2]
    right = draw_wireframe(
        puppet.atlas, puppet.uvs * np.array([Wa, Ha]), puppet.faces, puppet.vertex_part, None,
        scale=scale, fill_alpha=0.0,
    )
    left = _titled(left, f"{len(puppet.part_names)} parts, {puppet.num_vertices} vertices, "
                         f"{puppet.num_faces} triangles, {len(puppet.joints)} joints")
    right = _titled(right, f"atlas {Wa}x{Ha}")
    h = max(left.shape[0], right.shape[0])
    pad = lambda im: np.pad(im, ((0, h - im.shape[0]), (0, 0), (0, 0)), constant_values=255)  # noqa: E731
    gap = np.full((h, 8, 3), 255, dtype=np.uint8)
    return np.concatenate([pad(left), gap, pad(right)], axis=1)
