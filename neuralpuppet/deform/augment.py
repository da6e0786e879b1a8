"""Pose augmentation: the template rendered in new poses as extra training pairs (beyond the paper).

The encoder of section 3.2 sees only the training frames (56 of the procedural benchmark's
80), and it learns them by heart: on that benchmark the trained network fitted its training
frames to 0.5 % mean template-point error but the test frames only to 1.6-1.9 %. Each test
frame combines limb angles that no training frame shows together.

The puppet itself can make more frames. A training pose (the network's current fit of a
training frame, or its limb-search pseudo-target) has each limb turned by a random angle about
its hinge with its parent (:func:`~neuralpuppet.puppet.skeleton.kinematic_tree`, root-outwards, so
a hand follows its forearm), the whole puppet gets a small random rigid motion, and the result
is rendered through the same renderer, over the frames' background. The renderer's image and
the vertices that made it are an exact pair: the encoder is taught to recover the vertices,
with a vertex loss in reference pixels like the pseudo-target term. No labels are involved;
every pair comes from the template and the network's own fits. Turns are rigid per part and
keep every hinge closed, so the new poses are as plausible to ARAP (Eq. 2) and the joints
term (Eq. 3) as the poses they came from.

Shapes: vertices are (B, V, 2) normalised to [0, 1] of the square canvas (rotations in these
coordinates are rotations in pixels).
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from neuralpuppet.deform.arap import rotate2d
from neuralpuppet.deform.rigid import rotate_about
from neuralpuppet.puppet.skeleton import KinematicTree


def articulate(vertices: torch.Tensor, tree: KinematicTree, limb_angles: torch.Tensor,
               global_angle: torch.Tensor, global_shift: torch.Tensor, free_angles: torch.Tensor | None = None,
               free_shifts: torch.Tensor | None = None, vertex_part=None) -> torch.Tensor:
    """Turn each limb about its hinge and each free part about its centre, move the free parts,
    then move the whole puppet rigidly.

    Args:
        vertices: (B, V, 2) poses to start from.
        tree: the puppet's kinematic tree.
        limb_angles: (B, len(tree.limbs)) radians, one per hinged part in ``tree.limbs``
            (positive turns clockwise on screen, as in :func:`~neuralpuppet.deform.search.rotate_about`).
        global_angle: (B,) radians, about the centroid of each pose.
        global_shift: (B, 2) normalised translation.
        free_angles, free_shifts: (B, len(tree.free)) radians and (B, len(tree.free), 2)
            normalised shifts of the free parts (with what hangs from them), or None.
        vertex_part: (V,) the puppet's vertex parts (needed with free parts: their centres).

    Returns:
        (B, V, 2) new poses; each part's shape is unchanged and every hinge stays where its two
        parts meet.
    """
    v = vertices
    if free_angles is not None and tree.free:
        from neuralpuppet.deform.search import part_centres

        vp = torch.as_tensor(vertex_part, device=v.device)
        for j, r in enumerate(tree.free):
            moving = torch.as_tensor(tree.moves[r], device=v.device)
            v = rotate_about(v, moving, part_centres(v, vp == r), free_angles[:, j])
            if free_shifts is not None:
                v = v.clone()
                v[:, moving] += free_shifts[:, j, None]
    for j, k in enumerate(tree.limbs):
        v = rotate_about(v, torch.as_tensor(tree.moves[k], device=v.device), v[:, tree.pivot[k]], limb_angles[:, j])
    centre = v.mean(1, keepdim=True)
    a = global_angle[:, None]
    return centre + rotate2d(v - centre, torch.cos(a), torch.sin(a)) + global_shift[:, None]


def random_poses(vertices: torch.Tensor, tree: KinematicTree, limb_degrees: float, global_degrees: float,
                 global_shift: float, generator: torch.Generator, vertex_part=None,
                 free_shift: float = 0.08) -> torch.Tensor:
    """:func:`articulate` with angles uniform in +-``limb_degrees`` per limb, +-``global_degrees``
    for the whole puppet and a shift uniform in +-``global_shift`` (normalised) per axis; free
    parts also turn by up to +-``limb_degrees`` about their centres and move by up to
    +-``free_shift`` per axis.

    The random numbers come from ``generator`` on the CPU, so a resumed run draws the same poses.
    """
    B, n = len(vertices), len(tree.limbs)

    def uniform(*shape):
        return (torch.rand(*shape, generator=generator) * 2 - 1).to(vertices)

    limb, glob, shift = uniform(B, n) * math.radians(limb_degrees), uniform(B) * math.radians(global_degrees), \
        uniform(B, 2) * global_shift
    free_a = free_s = None
    if tree.free and vertex_part is not None:
        free_a = uniform(B, len(tree.free)) * math.radians(limb_degrees)
        free_s = uniform(B, len(tree.free), 2) * free_shift
    return articulate(vertices, tree, limb, glob, shift, free_a, free_s, vertex_part)


def write_pose_sheet(path: Path, frames: torch.Tensor, poses: torch.Tensor) -> None:
    """A picture of the augmentation: each training frame above the new pose made from its fit.

    Args:
        frames: (B, 3, S, S) training frames in [0, 1]; poses: (B, 3, S, S) their augmented renderings.
    """
    from neuralpuppet.utils.images import contact_sheet
    from neuralpuppet.utils.images import to_uint8
    from neuralpuppet.utils.io import write_image

    n = len(frames)
    labels = [f"frame {i}" for i in range(n)] + [f"new pose {i}" for i in range(n)]
    write_image(path, contact_sheet(list(to_uint8(frames)) + list(to_uint8(poses)), columns=n, labels=labels))
