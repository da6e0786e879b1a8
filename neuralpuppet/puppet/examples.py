"""A small synthetic layered character, for tests, demos and benchmarks (no files)."""

from __future__ import annotations

import cv2
import numpy as np

# name, colour (RGB), back to front
TOY_PARTS = (
    ("arm_back", (200, 120, 60)),
    ("leg_back", (60, 60, 160)),
    ("leg_front", (80, 80, 200)),
    ("torso", (220, 60, 60)),
    ("tail", (240, 180, 40)),
    ("head", (250, 210, 170)),
    ("hat", (40, 140, 60)),
    ("arm_front", (230, 150, 80)),
)


def toy_character(size: int = 128, seed: int | None = None) -> tuple[np.ndarray, list[tuple[str, np.ndarray]], list[np.ndarray]]:
    """An 8-part character with amodal (overlapping) masks and flat colours.

    Args:
        size: width and height in pixels (shapes scale with it).
        seed: jitter the shapes a little (None = the canonical character).

    Returns:
        reference (size, size, 4) uint8 RGBA (composite, transparent background),
        parts [(name, (size, size) bool amodal mask)] back to front,
        textures [(size, size, 4) uint8 RGBA full layer] back to front.
    """
    rng = np.random.default_rng(seed)
    s = size / 128.0

    def j(v: float) -> int:
        return int(round((v + (rng.uniform(-2, 2) if seed is not None else 0.0)) * s))

    def blank() -> np.ndarray:
        return np.zeros((size, size), np.uint8)

    def limb(p0, p1, width) -> np.ndarray:
        m = blank()
        cv2.line(m, (j(p0[0]), j(p0[1])), (j(p1[0]), j(p1[1])), 1, max(2, int(round(width * s))))
        return m

    shapes = {}
    shapes["arm_back"] = limb((58, 52), (36, 78), 9)
    shapes["leg_back"] = limb((56, 80), (50, 114), 11)
    shapes["leg_front"] = limb((72, 80), (80, 114), 11)
    m = blank()
    cv2.ellipse(m, (j(64), j(64)), (j(18), j(26)), 0, 0, 360, 1, -1)
    shapes["torso"] = m
    m = blank()
    cv2.fillPoly(m, [np.array([[j(78), j(72)], [j(108), j(62)], [j(112), j(70)], [j(80), j(82)]], np.int32)], 1)
    shapes["tail"] = m
    m = blank()
    cv2.circle(m, (j(64), j(30)), j(16), 1, -1)
    cv2.circle(m, (j(64), j(30)), j(5), 0, -1)  # a hole (an eye socket), to exercise holes
    shapes["head"] = m
    m = blank()
    cv2.fillPoly(m, [np.array([[j(48), j(20)], [j(80), j(20)], [j(64), j(4)]], np.int32)], 1)
    shapes["hat"] = m
    shapes["arm_front"] = limb((70, 52), (94, 74), 9)

    parts, textures = [], []
    for name, colour in TOY_PARTS:
        mask = shapes[name].astype(bool)
        tex = np.zeros((size, size, 4), np.uint8)
        tex[mask] = (*colour, 255)
        # a darker outline band, like an inked cartoon
        edge = mask & ~cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        tex[edge, :3] = (np.asarray(colour) * 0.4).astype(np.uint8)
        parts.append((name, mask))
        textures.append(tex)
    ref = np.zeros((size, size, 4), np.uint8)
    for tex in textures:
        a = tex[..., 3:] > 0
        ref = np.where(a, tex, ref)
    return ref, parts, textures
