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
differ by 10-34 degrees) and the pose settles with vertex steps. :func:`look_alike_trade` keeps it
for a frame only where it ends with a lower loss than the fit it started from after the same
number of steps, so a frame fitted right stays right (on two gbot frames fitted right, the
traded pose ends 145-215 above their own after 60 steps; on four fitted the wrong way round,
the traded legs' centroids lie 0.4-4.0 px from the rig's after 30 steps instead of 9-17 px,
and three of the four end lower after 60).

Which pairs: :func:`~neuralpuppet.puppet.skeleton.look_alike_pairs` (the puppet's skeleton).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from neuralpuppet.deform.arap import rotate2d
from neuralpuppet.deform.descent import VERTEX_LR, fit_adam
from neuralpuppet.deform.rigid import part_centres, rigid_pose, rotate_about
from neuralpuppet.puppet.skeleton import KinematicTree

if TYPE_CHECKING:
    from neuralpuppet.deform.stage import DeformationModel

#: turns of each traded part about its own centre, degrees (every 7.5 up to 45, both ways)
TRADE_ANGLES = tuple(float(a) for a in np.arange(-45.0, 45.1, 7.5) if a != 0.0)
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


def look_alike_trade(model: DeformationModel, vertices: torch.Tensor, images: torch.Tensor, masks: torch.Tensor | None,
              pairs, tree: KinematicTree, steps: int, batch_size: int = 32) -> torch.Tensor:
    """The fits, or for each frame the look-alike pair traded (:func:`trade_places`, turned,
    ``steps`` vertex steps) where that ends lower than the fit after the same ``steps``.

    Args:
        vertices: (B, V, 2) fits (the network's, or the limb search's).
        pairs: from :func:`~neuralpuppet.puppet.skeleton.look_alike_pairs`.

    Returns:
        (B, V, 2); every frame has had ``steps`` vertex steps, from its fit or a traded pose.
    """
    out = []
    for i in range(0, len(vertices), batch_size):
        v = vertices[i:i + batch_size].detach()
        x = images[i:i + batch_size]
        m = None if masks is None else masks[i:i + batch_size]
        best_v = fit_adam(model, v, x, m, steps, VERTEX_LR)
        with torch.no_grad():
            best = model.frame_losses(best_v, x, m)
        for a, b, turn in pairs:
            cand = _turn_each(model, trade_places(model, v, a, b, tree, turn), x, m, (a, b), tree)
            cand = fit_adam(model, cand, x, m, steps, VERTEX_LR)
            with torch.no_grad():
                cost = model.frame_losses(cand, x, m)
            better = cost < best
            best_v = torch.where(better[:, None, None], cand, best_v)
            best = torch.where(better, cost, best)
        out.append(best_v)
    return torch.cat(out)
