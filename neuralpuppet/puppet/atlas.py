"""The texture atlas I_uv: translated copies of the part textures (paper Figure 1b).

Each part gets a tile: the bounding box of its mask plus ``pad`` pixels. Inside the mask the
tile holds the part's texture with alpha 255; around it the part's own edge colours are
spread outward (nearest-pixel fill, alpha 0), so bilinear sampling near a part's border
never picks up another part's colours. Tiles are packed on shelves without overlap.

A vertex (x, y) of part k (reference pixels) has the UV
``((x - x0_k + ax_k) / Wa, (y - y0_k + ay_k) / Ha)`` where (x0_k, y0_k) is the tile's origin
in the reference frame and (ax_k, ay_k) its place in the atlas; both images use the
pixel-centre convention, so texel centres line up with pixel centres.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage


@dataclass(frozen=True)
class AtlasTile:
    """Where one part's texture lies, in the reference frame and in the atlas (pixels).

    The tile covers reference pixels ``[x0, x0 + width) x [y0, y0 + height)`` (which may
    reach outside the frame) and atlas pixels ``[ax, ax + width) x [ay, ay + height)``.
    """

    part: int
    x0: int
    y0: int
    width: int
    height: int
    ax: int
    ay: int

    def to_json(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_json(d: dict) -> "AtlasTile":
        return AtlasTile(**{k: int(d[k]) for k in ("part", "x0", "y0", "width", "height", "ax", "ay")})


def _crop(img: np.ndarray, x0: int, y0: int, w: int, h: int) -> np.ndarray:
    """Crop with zero fill outside the image."""
    H, W = img.shape[:2]
    out = np.zeros((h, w) + img.shape[2:], dtype=img.dtype)
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x0 + w, W), min(y0 + h, H)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = img[sy0:sy1, sx0:sx1]
    return out


def make_tile(texture: np.ndarray, mask: np.ndarray, x0: int, y0: int, w: int, h: int, keep_alpha: bool) -> np.ndarray:
    """(h, w, 4) uint8 tile: texture inside the mask (alpha 255), edge colours spread outside.

    Args:
        texture: (H, W, 4) uint8 full-frame texture of the part.
        mask: (H, W) bool.
        keep_alpha: keep the texture's own alpha (when below 128) outside the mask: the
            soft edges of a layer. Alpha >= 128 is then exactly the mask.
    """
    tex = _crop(texture, x0, y0, w, h)
    m = _crop(mask, x0, y0, w, h)
    soft = np.where(tex[..., 3] < 128, tex[..., 3], 0) if keep_alpha else 0
    alpha = np.where(m, 255, soft).astype(np.uint8)  # >= 128 exactly on the mask
    tile = tex.copy()
    tile[..., 3] = alpha
    known = alpha > 0
    if known.any() and not known.all():
        _, (iy, ix) = ndimage.distance_transform_edt(~known, return_indices=True)
        tile[..., :3] = tex[iy, ix, :3]
    return tile


def pack_atlas(
    textures: list[np.ndarray], masks: list[np.ndarray], pad: int = 4, keep_alpha: list[bool] | None = None
) -> tuple[np.ndarray, list[AtlasTile]]:
    """Pack one tile per part into an atlas.

    Args:
        textures: per part (H, W, 4) uint8 full-frame texture.
        masks: per part (H, W) bool non-empty amodal mask.
        pad: pixels of edge colour around each mask bounding box.
        keep_alpha: per part, keep the texture alpha outside the mask (layered inputs).

    Returns:
        atlas (Ha, Wa, 4) uint8 and one :class:`AtlasTile` per part, in part order.
    """
    keep_alpha = keep_alpha or [False] * len(masks)
    boxes = []
    for k, (tex, m) in enumerate(zip(textures, masks)):
        region = m | (tex[..., 3] > 0) if keep_alpha[k] else m
        ys, xs = np.nonzero(region)
        x0, y0 = int(xs.min()) - pad, int(ys.min()) - pad
        boxes.append((k, x0, y0, int(xs.max()) + 1 + pad - x0, int(ys.max()) + 1 + pad - y0))
    total = sum(w * h for _, _, _, w, h in boxes)
    Wa = max(max(w for *_, w, _h in boxes), int(math.ceil(math.sqrt(total) * 1.15)))
    placed = {}
    x = y = shelf_h = 0
    for k, x0, y0, w, h in sorted(boxes, key=lambda b: (-b[4], b[0])):
        if x + w > Wa:
            x, y, shelf_h = 0, y + shelf_h, 0
        placed[k] = AtlasTile(k, x0, y0, w, h, x, y)
        x += w
        shelf_h = max(shelf_h, h)
    Ha = y + shelf_h
    Wa = max(t.ax + t.width for t in placed.values())
    atlas = np.zeros((Ha, Wa, 4), dtype=np.uint8)
    tiles = [placed[k] for k in range(len(masks))]
    for t in tiles:
        atlas[t.ay : t.ay + t.height, t.ax : t.ax + t.width] = make_tile(
            textures[t.part], masks[t.part], t.x0, t.y0, t.width, t.height, keep_alpha[t.part]
        )
    return atlas, tiles


def vertex_uvs(vertices: np.ndarray, vertex_part: np.ndarray, tiles: list[AtlasTile], atlas_size: tuple[int, int]) -> np.ndarray:
    """(V, 2) float64 UVs of reference-frame vertices (V, 2) through their part's tile."""
    Wa, Ha = atlas_size
    shift = np.array([[t.ax - t.x0, t.ay - t.y0] for t in tiles], dtype=np.float64)  # (P, 2)
    return (vertices + shift[vertex_part]) / np.array([Wa, Ha], dtype=np.float64)


def part_masks_from_atlas(atlas: np.ndarray, tiles: list[AtlasTile], image_size: tuple[int, int]) -> np.ndarray:
    """(P, H, W) bool part masks recovered from the atlas alpha (>= 128) and the tiles."""
    W, H = image_size
    out = np.zeros((len(tiles), H, W), dtype=bool)
    for t in tiles:
        a = atlas[t.ay : t.ay + t.height, t.ax : t.ax + t.width, 3] >= 128
        sx0, sy0 = max(t.x0, 0), max(t.y0, 0)
        sx1, sy1 = min(t.x0 + t.width, W), min(t.y0 + t.height, H)
        if sx1 > sx0 and sy1 > sy0:
            out[t.part, sy0:sy1, sx0:sx1] = a[sy0 - t.y0 : sy1 - t.y0, sx0 - t.x0 : sx1 - t.x0]
    return out
