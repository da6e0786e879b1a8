"""Limb search: escaping the local minima of large articulations (beyond the paper).

The image loss (Eq. 1) only pulls a part towards the drawing where the rendered part and the
drawn one overlap. A limb that is drawn raised above the head while the fit holds it down by
the side (behind the body, where it renders nothing) gets no gradient towards the right pose:
on the procedural benchmark character (``benchmarks/deform_synth.py``) this was the largest error of the trained network (the
front arm wrong in 35 of 80 frames, 36 px off on average there; every other part within 1 px).

The search tries discrete rotations of each part, with everything hung below it, about the
hinge joint that ties it to its parent, and keeps a rotation where it lowers the frame's loss:

1. the puppet's joints make a tree of parts (:func:`~neuralpuppet.puppet.skeleton.kinematic_tree`); the root is the part
   with the most joints (the torso), each other part hangs from the part it was reached from;
   parts that no joint reaches (a floating hand) are roots of their own, free parts;
2. first the whole character turns about the root's centre (a spin, a body lying on its
   back); where some parts float free, the main tree (the root and what hangs from it) then
   moves on its own, as a free part does: to where the root's drawing matches the frame best
   (:func:`match_part`, turned), on a grid of shifts, and turned about the root's centre,
   leaving the free parts where they are (a dancer spinning on planted feet: on brawler, whose
   hands and feet float, the `dance` test frames were fitted with the body turned 20 degrees
   where it lies at 85, upright where it is turned 136; trained and fitted with these moves,
   brawler's honest test frames went from PCK@0.05 89.2 to 91.7 % from the reference and
   81.3 to 85.5 % between test pairs, ``benchmarks/real.py``, docs/results.md); then each free
   part goes where its drawing matches the frame best
   (:func:`match_part`: a hand thrown far from the body in an attack), moves on a grid of
   shifts (``shifts``, canvas pixels) and turns about its own centre, then the
   limbs are visited root-outwards; for each move the candidates in ``angles`` (degrees)
   are tried on all frames at once (one batched rendering per candidate) and each frame
   keeps the best; the parts below follow, so a whole arm turns about the shoulder;
3. the rotations are rigid per part and leave every hinge closed, so L_reg (Eq. 2) and
   L_joints (Eq. 3) do not change and the comparison is of the full loss of Eq. 4 per frame
   (:meth:`~neuralpuppet.deform.stage.DeformationModel.frame_losses`).

:func:`search_and_fit` alternates the search with a few gradient steps on the vertices,
which settle the rotated parts (the elbow of an arm turned about the shoulder). It is used by
:func:`~neuralpuppet.deform.fit.fit_frames` (``fit_mode="search"``) at test time and by
training (``TrainConfig.search_at``) to give the network pseudo-targets for frames it fits
into such a minimum. After its rounds it also tries each pair of look-alike parts traded
(:mod:`neuralpuppet.deform.look_alike`: two legs fitted on each other's drawing).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from neuralpuppet.deform.arap import rotate2d
from neuralpuppet.deform.descent import VERTEX_LR, fit_adam
from neuralpuppet.deform.model import frozen
from neuralpuppet.deform.rigid import part_centres, rigid_pose, rotate_about
from neuralpuppet.deform.look_alike import look_alike_trade
from neuralpuppet.puppet.skeleton import KinematicTree

if TYPE_CHECKING:
    from neuralpuppet.deform.stage import DeformationModel

#: candidate rotations in degrees (every 30 degrees but 0)
DEFAULT_ANGLES = (-150.0, -120.0, -90.0, -60.0, -30.0, 30.0, 60.0, 90.0, 120.0, 150.0, 180.0)
#: candidate shifts of a free part, in pixels of a 128 px canvas: 8 directions at 3 distances
DEFAULT_SHIFTS = tuple((r * np.cos(a), r * np.sin(a)) for r in (6.0, 12.0, 24.0)
                       for a in np.deg2rad(np.arange(0, 360, 45)))


def search_moves(tree: KinematicTree, vertex_part: np.ndarray, angles=DEFAULT_ANGLES, shifts=DEFAULT_SHIFTS,
                 canvas: float = 128.0) -> list[tuple]:
    """The moves of one search pass, in order: ``(what, part, mask, kind, value)``.

    ``kind`` "turn" (``value`` radians about ``what``: "centre" of ``part``'s vertices or its
    hinge "pivot") or "shift" (``value`` a normalised (dx, dy)); ``mask`` (V,) bool, the
    vertices that move.
    """
    part = np.asarray(vertex_part)
    every = np.ones(len(part), bool)
    moves = [("centre", tree.root, every, "turn", float(np.deg2rad(a))) for a in angles]
    # with free parts, the main tree also moves on its own, as each free part does (a spin with
    # the feet planted): where it is first, then how it is turned
    for r in (tree.root, *tree.free) if tree.free else ():
        moves += [("centre", r, tree.moves[r], "shift", (dx / canvas, dy / canvas)) for dx, dy in shifts]
        moves += [("centre", r, tree.moves[r], "turn", float(np.deg2rad(a))) for a in angles]
    for k in tree.limbs:
        moves += [("pivot", k, tree.moves[k], "turn", float(np.deg2rad(a))) for a in angles]
    return moves


#: turns of a free part's template in :func:`match_part`, degrees
MATCH_ANGLES = tuple(range(0, 360, 30))


def _rigid_fit(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The rotation (cos, sin) and translation that best map (B, n, 2) ``a`` onto ``b`` (2D Procrustes)."""
    ca, cb = a.mean(1, keepdim=True), b.mean(1, keepdim=True)
    x, y = a - ca, b - cb
    dot = (x * y).sum((1, 2))
    cross = (x[..., 0] * y[..., 1] - x[..., 1] * y[..., 0]).sum(1)
    th = torch.atan2(cross, dot)[:, None]  # (B, 1)
    c, s_ = torch.cos(th), torch.sin(th)
    t = cb - rotate2d(ca, c, s_)
    return c, s_, t


@torch.no_grad()
def match_part(model: DeformationModel, vertices: torch.Tensor, images: torch.Tensor, part: int, moving: np.ndarray,
               angles=MATCH_ANGLES) -> list[torch.Tensor]:
    """Where a free part is drawn: template matching of the part's own rendering in each frame.

    The part alone, in its rest shape turned by each of ``angles``, is rendered once; OpenCV's
    masked squared-difference matching (``cv2.matchTemplate``) finds, in every frame, the
    place each turned template fits best, however far that is from the current fit (the
    limb search's shifts only reach 24 px). Each is a candidate: the part placed there
    rigidly, with what hangs from it moved along (the rigid motion that takes the part there).

    Args:
        vertices: (B, V, 2) current fits; images: (B, 3, S, S) the frames.
        part: the part; moving: (V,) bool its vertices and those of the parts below it.

    Returns:
        one (B, V, 2) candidate per angle.
    """
    import cv2

    P = model.puppet
    S = model.canvas_size
    dev = vertices.device
    vpart = torch.as_tensor(np.asarray(P.vertex_part), device=dev)
    own = vpart == part
    rest = model.rest_pose(1)[0].to(vertices)  # (V, 2)
    centre = rest[own].mean(0)
    T = len(angles)
    posed = torch.full((T, rest.shape[0], 2), -4.0, dtype=vertices.dtype, device=dev)  # the rest off the canvas
    for i, a in enumerate(angles):
        r = np.deg2rad(a)
        posed[i, own] = 0.5 + rotate2d(rest[own] - centre, float(np.cos(r)), float(np.sin(r)))  # at the centre
    out = model.renderer(posed, S, background=None)
    alpha = out.mask[:, 0].cpu().numpy()  # (T, S, S)
    bg = np.asarray(model.background, np.float32)
    rgb = out.rgba[:, :3].permute(0, 2, 3, 1).cpu().numpy() + (1 - alpha[..., None]) * bg  # over the background
    frames = images.permute(0, 2, 3, 1).cpu().numpy().astype(np.float32)
    cands = []
    for i in range(T):
        ys, xs = np.nonzero(alpha[i] > 0.05)
        if len(ys) == 0:
            cands.append(vertices.clone())
            continue
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        tpl = np.ascontiguousarray(rgb[i, y0:y1, x0:x1].astype(np.float32))
        msk = np.ascontiguousarray(np.repeat(alpha[i, y0:y1, x0:x1, None], 3, 2).astype(np.float32))
        shift = torch.zeros(len(frames), 2, dtype=vertices.dtype, device=dev)
        for b, f in enumerate(frames):
            score = np.nan_to_num(cv2.matchTemplate(f, tpl, cv2.TM_SQDIFF, mask=msk), nan=np.inf, posinf=np.inf)
            _, _, (bx, by), _ = cv2.minMaxLoc(score)
            fx, fy = _subpixel(score, bx, by)
            shift[b] = torch.tensor([(fx - x0) / S, (fy - y0) / S], dtype=vertices.dtype)
        target = posed[i, own][None] + shift[:, None]  # (B, n, 2) the part where it was found
        c, s_, t = _rigid_fit(vertices[:, own], target)
        cand = vertices.clone()
        cand[:, torch.as_tensor(moving, device=dev)] = rotate2d(vertices[:, torch.as_tensor(moving, device=dev)], c, s_) + t
        cand[:, own] = target
        cands.append(cand)
    return cands


def _subpixel(score: np.ndarray, x: int, y: int) -> tuple[float, float]:
    """The minimum of a match score map refined by a parabola through it and its two
    neighbours along each axis (the usual sub-pixel step; a border minimum stays as it is)."""
    def vertex(lo, mid, hi):
        d = lo - 2 * mid + hi
        return 0.0 if not np.isfinite(d) or d <= 0 else float(np.clip(0.5 * (lo - hi) / d, -0.5, 0.5))

    H, W = score.shape
    dx = vertex(score[y, x - 1], score[y, x], score[y, x + 1]) if 0 < x < W - 1 else 0.0
    dy = vertex(score[y - 1, x], score[y, x], score[y + 1, x]) if 0 < y < H - 1 else 0.0
    return x + dx, y + dy


def _groups(moves: list[tuple]) -> list[list[tuple]]:
    """Consecutive moves of the same part and kind: alternatives, tried from one pose."""
    out: list[list[tuple]] = []
    for m in moves:
        if out and (out[-1][0][0], out[-1][0][1], out[-1][0][3]) == (m[0], m[1], m[3]):
            out[-1].append(m)
        else:
            out.append([m])
    return out


def apply_move(vertices: torch.Tensor, move: tuple, tree: KinematicTree, vertex_part: torch.Tensor) -> torch.Tensor:
    """One move of :func:`search_moves` applied to (B, V, 2) vertices (a new tensor)."""
    what, k, mask, kind, value = move
    moving = torch.as_tensor(mask, device=vertices.device)
    if kind == "shift":
        out = vertices.clone()
        out[:, moving] += torch.as_tensor(value, dtype=vertices.dtype, device=vertices.device)
        return out
    pivot = vertices[:, tree.pivot[k]] if what == "pivot" else part_centres(vertices, vertex_part == k)
    return rotate_about(vertices, moving, pivot, value)


def limb_search(model: DeformationModel, vertices: torch.Tensor, images: torch.Tensor, masks: torch.Tensor | None = None,
                angles=DEFAULT_ANGLES, tree: KinematicTree | None = None, batch_size: int = 32,
                shifts=DEFAULT_SHIFTS) -> tuple[torch.Tensor, torch.Tensor]:
    """One pass of the search: the whole character's turns, the main tree's place and turns
    (where parts float free), the free parts' turns and shifts, and every limb's turns (see
    the module doc).

    Args:
        model: a :class:`~neuralpuppet.deform.stage.DeformationModel`.
        vertices: (B, V, 2) normalised fits to start from.
        images: (B, 3, S, S) frames in [0, 1]; masks (B, 1, S, S) or None, as for the loss.
        angles: candidate rotations in degrees.

    Returns:
        vertices (B, V, 2) after the pass and their per-frame losses (B,); a frame's loss never
        rises (a rotation is kept only where it lowers it).
    """
    tree = tree or model.kinematic_tree()
    dev = vertices.device
    vpart = torch.as_tensor(np.asarray(model.puppet.vertex_part), device=dev)
    moves = search_moves(tree, model.puppet.vertex_part, angles, shifts)
    out_v, out_c = [], []
    for i in range(0, len(vertices), batch_size):
        v = vertices[i:i + batch_size].detach().clone()
        x = images[i:i + batch_size]
        m = None if masks is None else masks[i:i + batch_size]
        best = model.frame_losses(v, x, m)
        for group in _groups(moves):  # the candidates of one move start from the same pose
            if group[0][3] == "shift":  # a free part (or the main tree): first where its drawing matches best
                k = group[0][1]
                for cand in match_part(model, v.clone(), x, k, tree.moves[k]):
                    cost = model.frame_losses(cand, x, m)
                    better = cost < best
                    if bool(better.any()):
                        v[better] = cand[better]
                        best = torch.where(better, cost, best)
            start = v.clone()
            for move in group:
                cand = apply_move(start, move, tree, vpart)
                cost = model.frame_losses(cand, x, m)
                better = cost < best
                if bool(better.any()):
                    v[better] = cand[better]
                    best = torch.where(better, cost, best)
        out_v.append(v)
        out_c.append(best)
    return torch.cat(out_v), torch.cat(out_c)


def rigidify(model: DeformationModel, vertices: torch.Tensor) -> torch.Tensor:
    """Each part of (B, V, 2) fits replaced by its rest shape under the best rigid motion.

    Per part, the rotation and translation that best map the rest vertices onto the fitted
    ones in the least-squares sense (2D Procrustes, closed form). A fit whose parts are also
    bent or squashed (a network output trying to cover a limb it put in the wrong place) is
    then a clean articulated pose, whose rotated limbs can land on the drawing.
    """
    rest = model.network.decoder.rest.to(vertices)
    part = torch.as_tensor(np.asarray(model.puppet.vertex_part), device=vertices.device)
    out = vertices.clone()
    for k in range(len(model.puppet.part_names)):
        sel = part == k
        if int(sel.sum()) < 2:
            continue
        th, q0 = rigid_pose(rest[sel], vertices[:, sel])  # (B,), (B, 2)
        a = rest[sel] - rest[sel].mean(0)  # (n, 2)
        out[:, sel] = q0[:, None] + rotate2d(a[None], torch.cos(th)[:, None], torch.sin(th)[:, None])
    return out


def search_and_fit(model: DeformationModel, vertices: torch.Tensor, images: torch.Tensor, masks: torch.Tensor | None = None,
                      rounds: int = 2, fit_steps: int = 30, angles=DEFAULT_ANGLES,
                      rigid_start: bool = False, look_alikes: bool = True) -> torch.Tensor:
    """``rounds`` times: :func:`limb_search`, then ``fit_steps`` vertex steps; then, where
    the puppet has look-alike parts (``look_alikes``, :func:`~neuralpuppet.puppet.skeleton.look_alike_pairs`),
    each frame also tries them traded (:func:`~neuralpuppet.deform.look_alike.look_alike_trade`,
    ``2 * fit_steps`` vertex steps, kept where that ends lower).

    The look-alike trade, measured on gbot by ``benchmarks/real.py`` (a default run's 44 honest test
    frames at 128 px, the same network): PCK@0.05 from the reference 95.2 -> 98.3 %, between test pairs 91.5 ->
    95.6 %, rendered L2 2220 -> 2073 (its legs were fitted the wrong way round on whole
    stretches of the side-on animations).

    With ``rigid_start``, the first round also searches from the :func:`rigidify`-ed fit and
    each frame keeps whichever of the two ends with the lower loss. Measured on the 24 test
    frames of the procedural benchmark (``benchmarks/deform_synth.py``): from a network trained without the search it takes
    the error from 1.20 % to 0.71 % (0.56 to 0.89 s a frame on one core); from a network trained
    with it (the default) it does not help (0.94 % without, 1.11 % with), so it is off by default.

    On the procedural benchmark (24 test frames, 128 px, 30 steps a round) it took the fits of
    a network trained without the search from 2.23 % to 1.20 % mean template-point error
    (PCK@0.05 0.89 to 0.95), and those of one trained with it from 1.61 % to 0.94 %.

    Returns:
        (B, V, 2) vertices.
    """
    with frozen(model.network):
        tree = model.kinematic_tree()
        v = vertices.detach()
        for r in range(rounds):
            cand, _ = limb_search(model, v, images, masks, angles, tree)
            if fit_steps:
                cand = fit_adam(model, cand, images, masks, fit_steps, VERTEX_LR)
            if r == 0 and rigid_start:  # also search from the rigidified fit; keep the better per frame
                alt, _ = limb_search(model, rigidify(model, v), images, masks, angles, tree)
                if fit_steps:
                    alt = fit_adam(model, alt, images, masks, fit_steps, VERTEX_LR)
                better = model.frame_losses(alt, images, masks) < model.frame_losses(cand, images, masks)
                cand = torch.where(better[:, None, None], alt, cand)
            v = cand
        if look_alikes and fit_steps:
            pairs = model.look_alike_pairs()
            if pairs:
                v = look_alike_trade(model, v, images, masks, pairs, tree, 2 * fit_steps)
    return v
