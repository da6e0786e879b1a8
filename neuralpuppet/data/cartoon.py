"""Synthetic puppets for the renderer's tests, benchmarks and the inverse-rendering script.

:func:`make_cartoon_puppet` builds a six-part character (legs, body, arms, head; back to
front) as triangle grids and a fan, with a procedurally painted atlas (flat fills, dark
outlines, a few features), without the puppet builder or any data set.
:func:`pose_vertices` articulates it by rotating parts about their hinges, so that ground
truth poses are known exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from neuralpuppet.puppet.model import Puppet
from neuralpuppet.utils.images import unpremultiply

PART_NAMES = ("leg_l", "leg_r", "body", "arm_l", "arm_r", "head")


@dataclass(frozen=True)
class _Limb:
    name: str
    start: tuple[float, float]  # hinge, reference pixels at 128 x 128
    end: tuple[float, float]
    width: float
    fill: tuple[int, int, int]


_LIMBS = {
    "leg_l": _Limb("leg_l", (57.0, 80.0), (52.0, 118.0), 11.0, (60, 80, 170)),
    "leg_r": _Limb("leg_r", (71.0, 80.0), (76.0, 118.0), 11.0, (60, 80, 170)),
    "arm_l": _Limb("arm_l", (47.0, 46.0), (33.0, 80.0), 9.0, (235, 180, 140)),
    "arm_r": _Limb("arm_r", (81.0, 46.0), (95.0, 80.0), 9.0, (235, 180, 140)),
}
_BODY = ((48.0, 40.0), (80.0, 86.0), (220, 60, 60))  # top-left, bottom-right, fill
_HEAD = ((64.0, 26.0), 15.0, (240, 200, 160))  # centre, radius, fill
_OUTLINE = (30, 25, 40)

# hinge (in rest reference pixels) about which each part rotates, and its parent
HINGES = {
    "body": (64.0, 84.0),
    "head": (64.0, 41.0),
    "arm_l": _LIMBS["arm_l"].start,
    "arm_r": _LIMBS["arm_r"].start,
    "leg_l": _LIMBS["leg_l"].start,
    "leg_r": _LIMBS["leg_r"].start,
}


def _grid(nu: int, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """(nu+1)(nv+1) grid vertices in [0,1]^2 and 2 nu nv triangles (alternating diagonals)."""
    u, v = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    pts = np.stack([u.ravel(), v.ravel()], 1)
    tris = []
    for i in range(nu):
        for j in range(nv):
            a, b = i * (nv + 1) + j, (i + 1) * (nv + 1) + j
            c, d = b + 1, a + 1
            tris += [(a, b, c), (a, c, d)] if (i + j) % 2 == 0 else [(a, b, d), (b, c, d)]
    return pts, np.asarray(tris, dtype=np.int64)


def _fan(rings: int, segments: int) -> tuple[np.ndarray, np.ndarray]:
    """Disc of radius 1: a centre vertex and ``rings`` rings of ``segments`` vertices."""
    pts = [(0.0, 0.0)]
    for k in range(1, rings + 1):
        rad = k / rings
        for s in range(segments):
            a = 2 * math.pi * (s + 0.5 * (k % 2)) / segments
            pts.append((rad * math.cos(a), rad * math.sin(a)))
    tris = [(0, 1 + s, 1 + (s + 1) % segments) for s in range(segments)]
    for k in range(1, rings):
        o0, o1 = 1 + (k - 1) * segments, 1 + k * segments
        for s in range(segments):
            s1 = (s + 1) % segments
            if k % 2:  # outer ring shifted forward by half a step
                tris += [(o0 + s, o1 + s, o0 + s1), (o0 + s1, o1 + s, o1 + s1)]
            else:
                tris += [(o0 + s, o1 + s, o1 + (s - 1) % segments), (o0 + s, o0 + s1, o1 + s)]
    return np.asarray(pts), np.asarray(tris, dtype=np.int64)


def _orient_ccw(pts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    p = pts[tris]
    area = (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1]) - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1])
    tris = tris.copy()
    tris[area < 0] = tris[area < 0][:, [0, 2, 1]]
    return tris


def _paint_rect(tile: np.ndarray, m: int, w: float, h: float, fill, outline: float = 1.6) -> None:
    Ht, Wt, _ = tile.shape
    yy, xx = np.mgrid[0:Ht, 0:Wt] + 0.5
    x, y = xx - m, yy - m
    inside = (x >= -0.5) & (x <= w + 0.5) & (y >= -0.5) & (y <= h + 0.5)
    edge = np.minimum(np.minimum(x, w - x), np.minimum(y, h - y))
    tile[inside] = (*fill, 255)
    tile[inside & (edge < outline)] = (*_OUTLINE, 255)


def make_cartoon_puppet(cell: float = 4.0, image_size: int = 128) -> Puppet:
    """A six-part cartoon character at ``image_size`` x ``image_size``.

    Args:
        cell: target triangle edge length in reference pixels at 128 x 128 (3.0 gives about
            800 triangles, 4.0 about 500, 8.0 about 150).
        image_size: reference frame size; the layout scales with it.

    Returns:
        A :class:`Puppet` with parts ``PART_NAMES`` (back to front), hinge joints between
        each limb/head and the body, and a reference frame rendered by this renderer.
    """
    s = image_size / 128.0
    m = 3  # texel margin around each tile
    verts, faces, uvs, vpart, tiles, hinge_vertex = [], [], [], [], [], {}
    atlas_x = 0
    nv_total = 0

    def add(part, pts_px, tris, uv_px, tile):
        nonlocal atlas_x, nv_total
        k = PART_NAMES.index(part)
        verts.append(pts_px)
        faces.append(_orient_ccw(pts_px, tris) + nv_total)
        uvs.append(uv_px + np.array([atlas_x, 0.0]))
        vpart.append(np.full(len(pts_px), k, dtype=np.int64))
        tiles.append((atlas_x, tile))
        atlas_x += tile.shape[1]
        nv_total += len(pts_px)

    for part in PART_NAMES:
        if part in _LIMBS:
            L = _LIMBS[part]
            a, b = np.array(L.start) * s, np.array(L.end) * s
            length, w = float(np.linalg.norm(b - a)), L.width * s
            d = (b - a) / length
            n = np.array([-d[1], d[0]])
            nu = max(2, round(length / (cell * s)))
            nvv = max(2, 2 * round(w / (2 * cell * s)))  # even: a centre line through the hinge
            g, tris = _grid(nu, nvv)
            along, across = g[:, 0] * length, (g[:, 1] - 0.5) * w
            pts = a + along[:, None] * d + across[:, None] * n
            tile = np.zeros((int(math.ceil(w)) + 2 * m, int(math.ceil(length)) + 2 * m, 4), np.uint8)
            _paint_rect(tile, m, length, w, L.fill)
            # a cuff band near the far end
            tile[m + 1:m + int(w), m + int(length * 0.78):m + int(length * 0.84)] = (*_OUTLINE, 255)
            uv_px = np.stack([m + along, m + across + w / 2], 1)
            hinge_vertex[part] = nv_total + nvv // 2  # along=0, across=0
            add(part, pts, tris, uv_px, tile)
        elif part == "body":
            (x0, y0), (x1, y1), fill = _BODY
            x0, y0, x1, y1 = x0 * s, y0 * s, x1 * s, y1 * s
            w, h = x1 - x0, y1 - y0
            g, tris = _grid(max(2, round(w / (cell * s))), max(2, round(h / (cell * s))))
            pts = np.array([x0, y0]) + g * np.array([w, h])
            tile = np.zeros((int(math.ceil(h)) + 2 * m, int(math.ceil(w)) + 2 * m, 4), np.uint8)
            _paint_rect(tile, m, w, h, fill)
            for k in range(3):  # buttons
                cy, cx = m + h * (0.25 + 0.2 * k), m + w / 2
                yy, xx = np.mgrid[0:tile.shape[0], 0:tile.shape[1]] + 0.5
                tile[(yy - cy) ** 2 + (xx - cx) ** 2 < (2.2 * s) ** 2] = (*_OUTLINE, 255)
            tile[m + int(h * 0.85):m + int(h * 0.85) + max(2, int(2 * s)), m:m + int(w) + 1] = (*_OUTLINE, 255)  # belt
            uv_px = m + g * np.array([w, h])
            add(part, pts, tris, uv_px, tile)
        else:  # head
            (cx, cy), R, fill = _HEAD
            cx, cy, R = cx * s, cy * s, R * s
            rings = max(2, round(R / (cell * s)))
            segs = max(8, round(2 * math.pi * R / (cell * s)))
            g, tris = _fan(rings, segs)
            pts = np.array([cx, cy]) + g * R
            size_t = int(math.ceil(2 * R)) + 2 * m
            tile = np.zeros((size_t, size_t, 4), np.uint8)
            yy, xx = np.mgrid[0:size_t, 0:size_t] + 0.5
            rr = np.hypot(xx - (m + R), yy - (m + R))
            tile[rr <= R + 0.5] = (*fill, 255)
            tile[(rr <= R + 0.5) & (rr > R - 1.6 * s)] = (*_OUTLINE, 255)
            for ex in (-0.38, 0.38):
                tile[np.hypot(xx - (m + R + ex * R), yy - (m + R * 0.8)) < 2.3 * s] = (*_OUTLINE, 255)
            mouth = (np.abs(np.hypot(xx - (m + R), yy - (m + R * 0.9)) - 0.55 * R) < 1.0 * s) & (yy > m + R * 1.25)
            tile[mouth] = (150, 30, 40, 255)
            uv_px = m + R + g * R
            add(part, pts, tris, uv_px, tile)

    Ha = max(t.shape[0] for _, t in tiles)
    atlas = np.zeros((Ha, atlas_x, 4), np.uint8)
    for x, t in tiles:
        atlas[: t.shape[0], x:x + t.shape[1]] = t
    V = np.concatenate(verts)
    UV = np.concatenate(uvs) / np.array([atlas_x, Ha], dtype=np.float64)
    Fc = np.concatenate(faces)
    VP = np.concatenate(vpart)

    # joints: the hinge vertex of each limb / head and the nearest body vertex
    body = np.nonzero(VP == PART_NAMES.index("body"))[0]
    joints = []
    for part in ("leg_l", "leg_r", "arm_l", "arm_r"):
        p = hinge_vertex[part]
        joints.append((p, body[np.argmin(np.linalg.norm(V[body] - V[p], axis=1))]))
    head = np.nonzero(VP == PART_NAMES.index("head"))[0]
    hp = np.array(HINGES["head"]) * s
    joints.append((head[np.argmin(np.linalg.norm(V[head] - hp, axis=1))],
                   body[np.argmin(np.linalg.norm(V[body] - hp, axis=1))]))
    puppet = Puppet(
        part_names=PART_NAMES, vertices=V, faces=Fc, uvs=UV, vertex_part=VP,
        joints=np.asarray(joints, dtype=np.int64), atlas=atlas,
        reference=np.zeros((image_size, image_size, 4), np.uint8), image_size=(image_size, image_size),
        meta={"builder": "neuralpuppet.data.cartoon.make_cartoon_puppet", "cell": cell},
    )
    return _with_reference(puppet)


def _with_reference(puppet: Puppet) -> Puppet:
    import torch

    from neuralpuppet.render.renderer import PuppetRenderer

    W, H = puppet.image_size
    with torch.no_grad():
        out = PuppetRenderer(puppet, dtype=torch.float64)(
            torch.as_tensor(puppet.normalized_vertices()[None]), (H, W), background=None)
    ref = unpremultiply(out.rgba[0].permute(1, 2, 0).numpy(), eps=1e-12)  # straight alpha for the file
    return Puppet(part_names=puppet.part_names, vertices=puppet.vertices, faces=puppet.faces, uvs=puppet.uvs,
                  vertex_part=puppet.vertex_part, joints=puppet.joints, atlas=puppet.atlas, reference=ref,
                  image_size=puppet.image_size, meta=puppet.meta)


def _rot(theta: float) -> np.ndarray:
    c, s_ = math.cos(theta), math.sin(theta)
    return np.array([[c, -s_], [s_, c]])


def pose_vertices(puppet: Puppet, angles: dict[str, float] | None = None,
                  shift: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Articulate the cartoon puppet.

    Each part is rotated by ``angles[part]`` (degrees, clockwise on screen since y is down)
    about its hinge; then the whole character (body and, through it, every other part) is
    rotated by ``angles['body']`` about the hips and shifted by ``shift`` pixels.

    Returns:
        (V, 2) float64 vertex positions in reference pixels.
    """
    angles = angles or {}
    s = puppet.image_size[0] / 128.0
    V = puppet.vertices.copy()
    for k, part in enumerate(puppet.part_names):
        if part == "body" or not angles.get(part):
            continue
        sel = puppet.vertex_part == k
        h = np.array(HINGES[part]) * s
        V[sel] = (V[sel] - h) @ _rot(math.radians(angles[part])).T + h
    h = np.array(HINGES["body"]) * s
    V = (V - h) @ _rot(math.radians(angles.get("body", 0.0))).T + h
    return V + np.asarray(shift, dtype=np.float64) * s


# Ground-truth frames for inverse rendering: name -> (angles in degrees, shift in pixels)
FRAMES: dict[str, tuple[dict[str, float], tuple[float, float]]] = {
    "arm_r_up_35": ({"arm_r": -35.0}, (0.0, 0.0)),
    "legs_swing": ({"leg_l": 18.0, "leg_r": -15.0}, (0.0, 0.0)),
    "head_tilt_shift": ({"head": 14.0}, (3.0, -2.0)),
    "body_lean": ({"body": 8.0, "arm_l": 10.0}, (0.0, 0.0)),
    "arm_l_up_100": ({"arm_l": 100.0}, (0.0, 0.0)),  # hand moves ~55 px, arm is 9 px wide
    "arm_r_overhead_150": ({"arm_r": -150.0}, (0.0, 0.0)),
    "wave_and_kick": ({"arm_r": -80.0, "leg_l": 35.0, "head": -10.0}, (0.0, 0.0)),
}


def limb_displacement(puppet: Puppet, posed: np.ndarray, part: str) -> tuple[float, float]:
    """(max vertex displacement, limb width) in reference pixels for a limb part."""
    sel = puppet.vertex_part == puppet.part_names.index(part)
    disp = float(np.linalg.norm(posed[sel] - puppet.vertices[sel], axis=1).max())
    return disp, _LIMBS[part].width * puppet.image_size[0] / 128.0 if part in _LIMBS else float("nan")


def tiny_scene(dtype=None, seed: int = 0):
    """Two overlapping textured quads (4 triangles, layers 0 and 1) for gradchecks.

    Returns:
        dict with vertices (1, 8, 2) normalised, faces (4, 3), uvs (8, 2), face_layer (4,),
        atlas (4, 6, 6) premultiplied (smooth random colours, alpha 1), as torch tensors.
    """
    import torch

    dtype = dtype or torch.float64
    g = torch.Generator().manual_seed(seed)
    quad_a = [[0.13, 0.17], [0.71, 0.12], [0.77, 0.66], [0.18, 0.73]]
    quad_b = [[0.41, 0.37], [0.93, 0.44], [0.86, 0.91], [0.38, 0.84]]
    v = torch.tensor([quad_a + quad_b], dtype=dtype)
    faces = torch.tensor([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    uv_q = [[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.1, 0.9]]
    uvs = torch.tensor(uv_q + uv_q, dtype=dtype) * torch.tensor([0.5, 1.0], dtype=dtype)
    uvs[4:, 0] += 0.5
    rgb = torch.rand(3, 6, 6, generator=g, dtype=dtype) * 0.8 + 0.1
    atlas = torch.cat([rgb, torch.ones(1, 6, 6, dtype=dtype)], 0)
    return {"vertices": v, "faces": faces, "uvs": uvs, "face_layer": torch.tensor([0, 0, 1, 1]), "atlas": atlas}


def _single_thread():
    """Generator behind the tests' ``single_thread`` fixture: torch and numba on one thread.

    On a machine shared with other jobs a two-thread parallel region waits for whichever
    thread was descheduled, which made the tiny renders of the tests 10x slower; correctness
    does not depend on the thread count (the job split into row bands still runs).
    """
    import numba
    import torch

    old_t, old_n = torch.get_num_threads(), numba.get_num_threads()
    torch.set_num_threads(1)
    numba.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(old_t)
        numba.set_num_threads(old_n)
