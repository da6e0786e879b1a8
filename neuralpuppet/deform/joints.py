"""Letting the frames confirm the joints (beyond the paper).

A joint is made where two parts overlap in the reference frame, but an overlap is not proof
of a hinge: a cut-out character's hand may lie over its body in the reference and fly free of
it in an attack. A hinge there glues the hand to the body: the joints term (Eq. 3) pulls the
two joint vertices together, the limb search only turns the hand about the hinge, and the
pose augmentation never shows the hand anywhere else.

The joints term is soft (a 5 px gap at 128 px costs about 60, the image term of one frame is
in the hundreds), so a network trained for a while with every joint still shows where the
frames pull two parts apart. Once, at ``TrainConfig.release_at`` of training, the network
fits every training frame and the gap between the two vertices of each joint is measured in
pixels of the 128 px reference canvas: a joint whose gap exceeds ``gap_px`` in more than
``fraction`` of the frames is **released** (its joints term is dropped, and its child part
becomes free: the search shifts and turns it, the augmentation moves it). The decision is
written to ``RUN/joints.json`` with each joint's gaps, and kept in the checkpoint, so a
resumed run and every command that loads the run use the same joints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from neuralpuppet.deform.losses import REFERENCE_SIDE

JOINTS_FILE = "joints.json"


@dataclass(frozen=True)
class JointReview:
    """What the frames said about each joint of the puppet.

    Attributes:
        released: indices into the puppet's joints of those released.
        gaps: (J, N) float gap of each joint in each training frame, reference-canvas pixels.
        gap_px, fraction: the rule's thresholds.
    """

    released: tuple[int, ...]
    gaps: np.ndarray
    gap_px: float
    fraction: float

    def to_json(self, puppet) -> dict:
        rows = []
        for j, (p, q) in enumerate(np.asarray(puppet.joints).reshape(-1, 2)):
            g = self.gaps[j]
            rows.append({"parts": [puppet.part_names[puppet.vertex_part[p]], puppet.part_names[puppet.vertex_part[q]]],
                         "released": j in self.released,
                         "gap_median_px": round(float(np.median(g)), 3) if g.size else None,
                         "gap_p90_px": round(float(np.percentile(g, 90)), 3) if g.size else None,
                         "frames_apart": round(float(np.mean(g > self.gap_px)), 4) if g.size else None})
        return {"rule": f"released when the gap exceeds {self.gap_px:g} px (128 px canvas) in more than "
                        f"{100 * self.fraction:g} % of the training frames", "joints": rows}


def joint_gaps(vertices: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
    """(J, B) distance between the two vertices of each joint, reference-canvas pixels.

    Args:
        vertices: (B, V, 2) normalised fits; joints: (J, 2) int64 vertex pairs.
    """
    if len(joints) == 0:
        return vertices.new_zeros(0, len(vertices))
    d = vertices[:, joints[:, 0]] - vertices[:, joints[:, 1]]  # (B, J, 2)
    return (d.norm(dim=-1) * REFERENCE_SIDE).T


def review_joints(gaps: np.ndarray, gap_px: float = 3.0, fraction: float = 0.1) -> JointReview:
    """Release the joints whose (J, N) gaps exceed ``gap_px`` in more than ``fraction`` of the frames."""
    g = np.asarray(gaps, float).reshape(len(gaps), -1)
    apart = (g > gap_px).mean(1) if g.shape[1] else np.zeros(len(g))
    return JointReview(tuple(int(j) for j in np.nonzero(apart > fraction)[0]), g, float(gap_px), float(fraction))


__all__ = ["JOINTS_FILE", "JointReview", "joint_gaps", "review_joints"]
