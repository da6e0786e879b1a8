"""Look-alike parts fitted the wrong way round, and the move that trades them (beyond the paper).

Two parts drawn alike (gbot's two legs, brawler's two gloved hands) can each take the other's
place in a frame: the image loss (Eq. 1) pulls a leg onto whichever leg drawing it overlaps,
so a network that once fitted the legs crossed the other way keeps them so, on whole
stretches of an animation (gbot's walk and run: each leg where the rig puts the other, 12-18
px off, every other part within a pixel). The right explanation is a lower loss: on four such
gbot frames the rig's own pose of the puppet, settled by 30 vertex steps, scores 166-217
against the wrong fit's 229-362. But no gradient and none of the limb search's turns lead from
one to the other: the legs would have to pass through each other.

:func:`trade_places` builds that other explanation directly: each part of a pair takes the
other's place in rest shape (its centroid where the other's fitted centroid is, turned as the
other is turned from its rest), with what hangs from it moved along; each is then turned about
its own centre on a fine grid (the pair's rest drawings seldom point the same way: gbot's legs
differ by 10-34 degrees) and the pose settles with vertex steps. :func:`twin_pass` keeps it
for a frame only where it ends with a lower loss than the fit it started from after the same
number of steps, so a frame fitted right stays right (on two gbot frames fitted right, the
traded pose ends 145-215 above their own after 60 steps; on four fitted the wrong way round,
the traded legs' centroids lie 0.4-4.0 px from the rig's after 30 steps instead of 9-17 px,
and three of the four end lower after 60).

Which pairs: :func:`look_alike_pairs`, two parts of about the same size whose rest shapes,
laid on each other by their centroids (and turned by up to 45 degrees), overlap by at least
``min_iou`` and whose drawings have about the same colours (mean absolute difference of the
per-channel mean and spread of the part's reference pixels at most ``max_colour``), neither
hung below the other. Measured
(IoU / colour): gbot's legs 0.84 / 0.105 (its arms 0.64 / 0.173: not a pair), brawler's
gloves 0.68 / 0.023 (a glove and the big foot 0.72 / 0.194: not a pair).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from neuralpuppet.deform.arap import rotate2d
from neuralpuppet.deform.descent import VERTEX_LR, refine_adam
from neuralpuppet.deform.rigid import part_centres, rigid_pose, rotate_about

if TYPE_CHECKING:
    from neuralpuppet.deform.search import KinematicTree
    from neuralpuppet.deform.stage import DeformationModel

#: turns of each traded part about its own centre, degrees (every 7.5 up to 45, both ways)
TRADE_ANGLES = tuple(float(a) for a in np.arange(-45.0, 45.1, 7.5) if a != 0.0)
#: the side, in pixels, at which the parts' rest shapes are compared
COMPARE_SIDE = 128
#: turns tried when laying one part's rest shape on another's, degrees: drawings turned more
#: than the angle grid of :data:`TRADE_ANGLES` from each other are not taken for twins
ALIGN_ANGLES = tuple(float(a) for a in np.arange(-45.0, 45.1, 5.0))


def _fill_part(puppet, face_part: np.ndarray, k: int, scale: float, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: part ``k``'s rest triangles, scaled by ``scale``, filled (1/4 px precision)."""
    import cv2

    m = np.zeros(shape, np.uint8)
    tri = np.asarray(puppet.vertices)[np.asarray(puppet.faces)[face_part == k]] * scale  # (T, 3, 2)
    cv2.fillPoly(m, [np.round(t * 4).astype(np.int32) for t in tri], 1, shift=2)  # 2 fraction bits
    return m.astype(bool)


def _part_masks(puppet, side: int = COMPARE_SIDE) -> list[np.ndarray]:
    """Each part's rest triangles filled at ``side`` pixels for the reference's longer side."""
    W, H = puppet.image_size
    s = side / max(W, H)
    shape = (int(np.ceil(H * s)) + 1, int(np.ceil(W * s)) + 1)
    face_part = np.asarray(puppet.face_part)
    return [_fill_part(puppet, face_part, k, s, shape) for k in range(len(puppet.part_names))]


def _aligned_iou(a: np.ndarray, b: np.ndarray, angles=ALIGN_ANGLES) -> tuple[float, float]:
    """Best IoU of mask ``a`` turned about its centroid by one of ``angles`` (degrees, the
    canvas's sense: x right, y down) and moved onto ``b``'s centroid; and that angle."""
    pa = np.argwhere(a)[:, ::-1].astype(np.float64)  # (n, 2) x, y
    pb = np.argwhere(b)[:, ::-1]
    if len(pa) == 0 or len(pb) == 0:
        return 0.0, 0.0
    ca, cb = pa.mean(0), pb.mean(0)
    best, best_angle = 0.0, 0.0
    for ang in angles:
        t = np.deg2rad(ang)
        q = (pa - ca) @ np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]]) + cb
        q = np.unique(np.round(q).astype(np.int64), axis=0)
        ok = (q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] < b.shape[1]) & (q[:, 1] < b.shape[0])
        inter = int(b[q[ok, 1], q[ok, 0]].sum())
        iou = inter / (len(q) + len(pb) - inter)
        if iou > best + 1e-9:
            best, best_angle = iou, float(ang)
    return best, best_angle


def _colour_signature(puppet, k: int, face_part: np.ndarray) -> np.ndarray | None:
    """(6,) mean and spread of part ``k``'s opaque reference pixels (RGB in [0, 1])."""
    ref = np.asarray(puppet.reference)
    sel = _fill_part(puppet, face_part, k, 1.0, ref.shape[:2]) & (ref[..., 3] > 127)
    if not sel.any():
        return None
    px = ref[sel, :3].astype(np.float64) / 255.0
    return np.concatenate([px.mean(0), px.std(0)])


def look_alike_pairs(puppet, tree: KinematicTree | None = None, min_iou: float = 0.65, max_colour: float = 0.15,
                     min_area_ratio: float = 0.6) -> list[tuple[int, int, float]]:
    """Pairs of parts drawn alike enough to be fitted in each other's place (module doc).

    With ``tree``, a part and a part hung below it (an upper arm and its forearm, the torso
    and the head) are never a pair: they cannot trade places along their chain.

    Returns:
        ``(a, b, turn)`` with a < b: ``turn`` (radians) lays ``a``'s rest drawing best on ``b``'s.
    """
    masks = _part_masks(puppet)
    face_part = np.asarray(puppet.face_part)
    areas = [int(m.sum()) for m in masks]
    colours: dict[int, np.ndarray | None] = {}
    vpart = np.asarray(puppet.vertex_part)
    pairs = []
    for a in range(len(masks)):
        for b in range(a + 1, len(masks)):
            if tree is not None and (tree.moves[a][vpart == b].any() or tree.moves[b][vpart == a].any()):
                continue
            if min(areas[a], areas[b]) < min_area_ratio * max(areas[a], areas[b], 1):
                continue
            iou, turn = _aligned_iou(masks[a], masks[b])
            if iou < min_iou:
                continue
            for k in (a, b):
                if k not in colours:
                    colours[k] = _colour_signature(puppet, k, face_part)
            if colours[a] is None or colours[b] is None:
                continue
            if float(np.abs(colours[a] - colours[b]).mean()) <= max_colour:
                pairs.append((a, b, float(np.deg2rad(turn))))
    return pairs


def trade_places(model: DeformationModel, vertices: torch.Tensor, a: int, b: int,
                 tree: KinematicTree, turn: float = 0.0) -> torch.Tensor:
    """(B, V, 2) fits with parts ``a`` and ``b`` in each other's place (rigid, rest shapes).

    Part ``a`` gets ``b``'s fitted centroid and ``b``'s turn from its rest, plus ``turn``
    (radians: the turn that lays ``a``'s rest drawing on ``b``'s), and ``b`` gets ``a``'s, less
    ``turn``; the parts hung below each (``tree.moves``) follow their part's rigid motion.
    """
    P = model.puppet
    dev = vertices.device
    vpart = torch.as_tensor(np.asarray(P.vertex_part), device=dev)
    rest = model.rest_pose(1)[0].to(vertices)
    pose = {k: rigid_pose(rest[vpart == k], vertices[:, vpart == k]) for k in (a, b)}
    out = vertices.clone()
    for k, other, extra in ((a, b, turn), (b, a, -turn)):
        own = vpart == k
        th_new, c_new = pose[other]
        th_new = th_new + extra
        th_old, c_old = pose[k]
        below = torch.as_tensor(tree.moves[k], device=dev) & ~own
        if bool(below.any()):  # what hangs from k: k's old pose -> k's new pose
            d = (th_new - th_old)[:, None]
            out[:, below] = c_new[:, None] + rotate2d(vertices[:, below] - c_old[:, None], torch.cos(d), torch.sin(d))
        r = rest[own] - rest[own].mean(0)
        out[:, own] = c_new[:, None] + rotate2d(r[None], torch.cos(th_new)[:, None], torch.sin(th_new)[:, None])
    return out


@torch.no_grad()
def _turn_each(model: DeformationModel, vertices: torch.Tensor, images, masks, parts, tree: KinematicTree,
               angles=TRADE_ANGLES, passes: int = 2) -> torch.Tensor:
    """Each of ``parts`` (with what hangs from it) turned about its own centre by the best of
    ``angles`` per frame (or not), ``passes`` times in turn."""
    dev = vertices.device
    vpart = torch.as_tensor(np.asarray(model.puppet.vertex_part), device=dev)
    v = vertices.clone()
    best = model.frame_losses(v, images, masks)
    for _ in range(passes):
        for k in parts:
            moving = torch.as_tensor(tree.moves[k], device=dev)
            start = v.clone()
            centre = part_centres(start, vpart == k)
            for ang in angles:
                cand = rotate_about(start, moving, centre, float(np.deg2rad(ang)))
                cost = model.frame_losses(cand, images, masks)
                better = cost < best
                if bool(better.any()):
                    v[better] = cand[better]
                    best = torch.where(better, cost, best)
    return v


def twin_pass(model: DeformationModel, vertices: torch.Tensor, images: torch.Tensor, masks: torch.Tensor | None,
              pairs, tree: KinematicTree, steps: int, batch_size: int = 32) -> torch.Tensor:
    """The fits, or for each frame the look-alike pair traded (:func:`trade_places`, turned,
    ``steps`` vertex steps) where that ends lower than the fit after the same ``steps``.

    Args:
        vertices: (B, V, 2) fits (the network's, or the limb search's).
        pairs: from :func:`look_alike_pairs`.

    Returns:
        (B, V, 2); every frame has had ``steps`` vertex steps, from its fit or a traded pose.
    """
    out = []
    for i in range(0, len(vertices), batch_size):
        v = vertices[i:i + batch_size].detach()
        x = images[i:i + batch_size]
        m = None if masks is None else masks[i:i + batch_size]
        best_v = refine_adam(model, v, x, m, steps, VERTEX_LR)
        with torch.no_grad():
            best = model.frame_losses(best_v, x, m)
        for a, b, turn in pairs:
            cand = _turn_each(model, trade_places(model, v, a, b, tree, turn), x, m, (a, b), tree)
            cand = refine_adam(model, cand, x, m, steps, VERTEX_LR)
            with torch.no_grad():
                cost = model.frame_losses(cand, x, m)
            better = cost < best
            best_v = torch.where(better[:, None, None], cand, best_v)
            best = torch.where(better, cost, best)
        out.append(best_v)
    return torch.cat(out)
