"""Letting the frames confirm the joints (beyond the paper).

A joint is made where two parts overlap in the reference frame, but an overlap is not proof
of a hinge: a cut-out character's hand may lie over its body in the reference and fly free of
it in an attack. A hinge there glues the hand to the body: the joints term (Eq. 3) pulls the
two joint vertices together, the limb search only turns the hand about the hinge, and the
pose augmentation never shows the hand anywhere else. The network's fits do not say so
plainly either: the joints term is a soft pull, so a fit may keep the hand at the body where
the drawing shows it far away (a hand rendered away from where it is drawn gets no gradient
towards it), or hold the hinge open a few pixels, torn between the two.

So the frames are asked directly. Once, at ``TrainConfig.release_at`` of training, for every
joint and every training frame, the child part (with what hangs from it) is moved two ways
from the network's fit, scoring each candidate by the frame's loss without that joint:

* hinged: put back on the hinge (moved so that its joint vertex meets the parent's), then
  turned about it (the limb search's angles) or not;
* free: left where the fit holds it, placed where its drawing matches the frame best (the
  limb search's template matching, anywhere in the frame), or shifted on a grid (up to 36 px
  at 128), then turned about its own centre.

The frame shows the parts apart when the best free move lowers that loss below the best
hinged one by more than ``gain`` per pixel of the part (a hand put back where it is drawn
lowers the loss by about 1 to 2 per pixel of the hand, in the loss's 128 px units: its colour
where the background was expected, and the background where it was drawn; the part's share
of a frame's loss is what counts, not the frame's, or a small hand would never be worth its
hinge) and leaves the hinge open by more than
``gap_px`` pixels of the training canvas and more than the child part's own radius (the RMS
distance of its vertices from their centre: a gap smaller than the part is a fit's jitter,
not a hand thrown away). A joint whose parts more than
``fraction`` of the training frames (and at least 3 of them) show apart is **released**
(a child part under 20 canvas pixels, too small to be found, keeps its hinge): its joints term is dropped and
its child part becomes free (the search shifts and turns it, the augmentation moves it). The
decision, with every joint's figures, is written to ``RUN/joints.json`` and kept in the
checkpoint, so a resumed run and every command that loads the run use the same joints.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from neuralpuppet.deform.losses import REFERENCE_SIDE
from neuralpuppet.puppet.skeleton import kinematic_tree
from neuralpuppet.utils import run_folder

if TYPE_CHECKING:
    from neuralpuppet.deform.stage import DeformationModel

JOINTS_FILE = run_folder.JOINTS  # RUN/joints.json
#: shifts of the free candidates, pixels of a 128 px canvas: 8 directions at 4 distances
FREE_SHIFTS = tuple((r * np.cos(a), r * np.sin(a)) for r in (6.0, 12.0, 24.0, 36.0)
                    for a in np.deg2rad(np.arange(0, 360, 45)))


@dataclass(frozen=True)
class JointReview:
    """What the frames said about each joint of the puppet.

    Attributes:
        released: indices into the puppet's joints of those released.
        apart: (J, N) bool, frame n shows joint j's parts apart.
        gaps: (J, N) how far the best free move opened the hinge, pixels of the training canvas.
        gains: (J, N) loss drop of the best free move below the best hinged one, per pixel of the part.
        gap_px, fraction, gain: the rule's thresholds.
    """

    released: tuple[int, ...]
    apart: np.ndarray
    gaps: np.ndarray
    gains: np.ndarray
    gap_px: float
    fraction: float
    gain: float

    def to_json(self, puppet) -> dict:
        rows = []
        for j, (p, q) in enumerate(np.asarray(puppet.joints).reshape(-1, 2)):
            rows.append({"parts": [puppet.part_names[puppet.vertex_part[p]], puppet.part_names[puppet.vertex_part[q]]],
                         "released": j in self.released,
                         "frames_apart": round(float(self.apart[j].mean()), 4) if self.apart.shape[1] else None,
                         "free_gap_median_px": round(float(np.median(self.gaps[j])), 3) if self.gaps.shape[1] else None,
                         "free_gain_per_px_median": round(float(np.median(self.gains[j])), 4) if self.gains.shape[1] else None,
                         "free_gain_per_px_p90": round(float(np.percentile(self.gains[j], 90)), 4) if self.gains.shape[1] else None})
        return {"rule": (f"released when, in more than {100 * self.fraction:g} % of the training frames (and at least "
                         f"{MIN_FRAMES_APART}), moving the child part freely lowers the frame's loss by more than "
                         f"{self.gain:g} per pixel of the part below turning it about the hinge and opens the hinge by more than "
                         f"{self.gap_px:g} canvas px and more than the part's radius"),
                "joints": rows}


def joint_gaps(vertices: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
    """(J, B) distance between the two vertices of each joint, reference-canvas pixels.

    Args:
        vertices: (B, V, 2) normalised fits; joints: (J, 2) int64 vertex pairs.
    """
    if len(joints) == 0:
        return vertices.new_zeros(0, len(vertices))
    d = vertices[:, joints[:, 0]] - vertices[:, joints[:, 1]]  # (B, J, 2)
    return (d.norm(dim=-1) * REFERENCE_SIDE).T


#: a joint is released only when at least this many frames show its parts apart
MIN_FRAMES_APART = 3
#: a child part smaller than this (canvas pixels) cannot be told apart from noise in a frame
MIN_PART_AREA_PX = 20.0


def decide(apart: np.ndarray, fraction: float, min_frames: int = MIN_FRAMES_APART) -> tuple[int, ...]:
    """The joints (rows of the (J, N) bool ``apart``) shown apart in more than ``fraction`` of
    the frames, and in at least ``min_frames`` of them."""
    a = np.asarray(apart, bool).reshape(len(apart), -1)
    share = a.mean(1) if a.shape[1] else np.zeros(len(a))
    return tuple(int(j) for j in np.nonzero((share > fraction) & (a.sum(1) >= min_frames))[0])


@torch.no_grad()
def review_joints(model: DeformationModel, fits: torch.Tensor, images: torch.Tensor, masks: torch.Tensor | None,
                  gap_px: float = 3.0, fraction: float = 0.1, gain: float = 0.5, batch_size: int = 32,
                  angles=None) -> JointReview:
    """Ask the frames about every joint (see the module doc).

    Args:
        model: a :class:`~neuralpuppet.deform.stage.DeformationModel`.
        fits: (N, V, 2) normalised fits of the training frames (the network's).
        images, masks: (N, 3, S, S), (N, 1, S, S) the frames.

    Returns:
        :class:`JointReview`.
    """
    from neuralpuppet.deform.search import (
        DEFAULT_ANGLES,
        match_part,
        part_centres,
        rotate_about,
    )
    from neuralpuppet.geometry.mesh import signed_areas

    P = model.puppet
    all_joints = np.asarray(P.joints, np.int64).reshape(-1, 2)
    J, N = len(all_joints), len(fits)
    apart = np.zeros((J, N), bool)
    gaps = np.zeros((J, N))
    gains = np.zeros((J, N))
    if J == 0 or N == 0:
        return JointReview((), apart, gaps, gains, gap_px, fraction, gain)
    tree = kinematic_tree(P)  # with every joint: the child of each joint is the part hung from it
    vpart = np.asarray(P.vertex_part)
    dev = fits.device
    vp = torch.as_tensor(vpart, device=dev)
    angles = [np.deg2rad(a) for a in (angles or DEFAULT_ANGLES)]
    for j, (p, q) in enumerate(all_joints):
        a, b = int(vpart[p]), int(vpart[q])
        child = b if tree.parent.get(b) == a else a if tree.parent.get(a) == b else None
        if child is None:  # a joint the tree does not use (a cycle of joints): nothing hangs from it
            continue
        pivot = int(tree.pivot[child])
        other = int(q if pivot == p else p)
        moving = torch.as_tensor(tree.moves[child], device=dev)
        own = model.rest_pose(1)[0][vp == child] * model.canvas_size
        radius = float((own - own.mean(0)).norm(dim=-1).pow(2).mean().sqrt())  # canvas px
        rest_px = model.rest_pose(1)[0].detach().cpu().numpy().astype(np.float64) * model.canvas_size
        canvas_area = float(np.abs(signed_areas(rest_px, P.faces[P.face_part == child])).sum())
        if canvas_area < MIN_PART_AREA_PX:  # too small to be found in a frame: the hinge stays
            continue
        area = canvas_area * (REFERENCE_SIDE / model.canvas_size) ** 2  # the image loss's unit (Eq. 1)
        without = torch.as_tensor(np.delete(all_joints, j, axis=0), device=dev)
        for i in range(0, N, batch_size):
            v = fits[i:i + batch_size]
            x = images[i:i + batch_size]
            m = None if masks is None else masks[i:i + batch_size]
            # hinged: the child put back on the hinge (the joints term is a soft pull, so a fit may
            # hold the hinge open where the part is drawn away), then turned about it, or not
            closed = v.clone()
            closed[:, moving] += (v[:, other] - v[:, pivot])[:, None]
            hinged = model.frame_losses(closed, x, m, joints=without)
            for ang in angles:
                hinged = torch.minimum(hinged, model.frame_losses(rotate_about(closed, moving, closed[:, pivot], ang),
                                                                  x, m, joints=without))
            # free: the best place (template match anywhere, or a shift), then the best turn there
            free = model.frame_losses(v, x, m, joints=without)
            best = v
            shifted = []
            for dx, dy in FREE_SHIFTS:
                cand = v.clone()
                cand[:, moving] += torch.tensor([dx, dy], dtype=v.dtype, device=dev) / REFERENCE_SIDE
                shifted.append(cand)
            for cand in match_part(model, v, x, child, tree.moves[child]) + shifted:
                cost = model.frame_losses(cand, x, m, joints=without)
                better = cost < free
                free = torch.where(better, cost, free)
                best = torch.where(better[:, None, None], cand, best)
            shifted = best
            for ang in angles:
                cand = rotate_about(shifted, moving, part_centres(shifted, vp == child), ang)
                cost = model.frame_losses(cand, x, m, joints=without)
                better = cost < free
                free = torch.where(better, cost, free)
                best = torch.where(better[:, None, None], cand, best)
            gap = (best[:, pivot] - v[:, other]).norm(dim=-1) * model.canvas_size
            rel = (hinged - free) / max(area, 1.0)  # per pixel of the part
            sl = slice(i, i + len(v))
            gains[j, sl] = rel.cpu().numpy()
            gaps[j, sl] = gap.cpu().numpy()
            apart[j, sl] = ((rel > gain) & (gap > max(gap_px, radius))).cpu().numpy()
    return JointReview(decide(apart, fraction), apart, gaps, gains, float(gap_px), float(fraction), float(gain))


__all__ = ["JOINTS_FILE", "FREE_SHIFTS", "JointReview", "joint_gaps", "decide", "review_joints"]
