"""Inverse rendering with no network: fit a puppet's vertices to a target image.

Used to check that the renderer's gradients can pull a displaced limb back (issue 3,
correctness 3) and by ``benchmarks/inverse_render.py``. The loss is coarse to fine: the
rendered and target colour and mask are compared after a Gaussian blur whose width shrinks
from ``sigmas[0]`` to 0 pixels, so that a limb far from its target first feels it through
the blur and then locks on through the antialiased edges. An as-rigid-as-possible term
(one rotation per vertex, fitted in closed form from its one-ring, as in Sorkine & Alexa
2007) and the puppet's hinge joints keep the parts from tearing or folding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from neuralpuppet.render.renderer import PuppetRenderer


@dataclass(frozen=True)
class FitResult:
    mean_error_px: float  # mean vertex distance to the ground truth, reference pixels
    max_error_px: float
    part_errors_px: dict[str, float]
    vertices: np.ndarray  # (V, 2) fitted, reference pixels
    final_loss: float


def _blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    if sigma <= 0:
        return x
    r = int(math.ceil(3 * sigma))
    k = torch.exp(-0.5 * (torch.arange(-r, r + 1, dtype=x.dtype) / sigma) ** 2)
    k = (k / k.sum()).to(x.device)
    C = x.shape[1]
    x = F.pad(x, (r, r, r, r), mode="replicate")
    x = F.conv2d(x, k.view(1, 1, 1, -1).expand(C, 1, 1, -1), groups=C)
    return F.conv2d(x, k.view(1, 1, -1, 1).expand(C, 1, -1, 1), groups=C)


def _edges(faces: np.ndarray) -> np.ndarray:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    return np.concatenate([e, e[:, ::-1]])  # both directions: (i, j) for every one-ring


def arap_energy(v: torch.Tensor, v0: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """sum_ij |(v_j - v_i) - R_i (v0_j - v0_i)|^2, R_i the best rotation of vertex i's one-ring.

    Args: v, v0 (V, 2); edges (E, 2) int64 directed. Returns a scalar.
    """
    i, j = edges[:, 0], edges[:, 1]
    e, e0 = v[j] - v[i], v0[j] - v0[i]  # (E, 2)
    V = v.shape[0]
    with torch.no_grad():  # the rotation is a minimiser: its derivative does not enter
        dot = torch.zeros(V, dtype=v.dtype).index_add(0, i, (e * e0).sum(1))
        crs = torch.zeros(V, dtype=v.dtype).index_add(0, i, e0[:, 0] * e[:, 1] - e0[:, 1] * e[:, 0])
        ang = torch.atan2(crs, dot)
    c, s = torch.cos(ang)[i], torch.sin(ang)[i]
    re0 = torch.stack([c * e0[:, 0] - s * e0[:, 1], s * e0[:, 0] + c * e0[:, 1]], 1)
    return ((e - re0) ** 2).sum()


def fit_vertices(puppet, target_vertices: np.ndarray, size: int = 128, steps: int = 300,
                 sigmas: tuple[float, ...] = (6.0, 3.0, 1.5, 0.0), lr: float = 0.6, w_arap: float = 0.05,
                 w_joint: float = 0.5, seed: int = 0) -> FitResult:
    """Gradient descent on the vertex positions, from the rest pose, to match a target render.

    Args:
        puppet: the :class:`~neuralpuppet.puppet.model.Puppet`.
        target_vertices: (V, 2) ground-truth positions in reference pixels; the target image
            is their render (colour over white and mask) at ``size``.
        size: render size in pixels (square).
        steps: Adam steps, split evenly over ``sigmas``.
        lr: Adam learning rate in pixels per step (at ``size``).

    Returns:
        :class:`FitResult` with errors in reference pixels.
    """
    torch.manual_seed(seed)
    W, H = puppet.image_size
    scale = torch.tensor([W, H], dtype=torch.float64)
    r = PuppetRenderer(puppet, dtype=torch.float64)
    with torch.no_grad():
        tgt = r(torch.as_tensor(target_vertices / np.array([W, H]))[None], size)
        target = torch.cat([tgt.rgb, tgt.mask], 1)  # (1, 4, S, S)
    v0 = torch.as_tensor(puppet.vertices, dtype=torch.float64)  # (V, 2) px
    v = v0.clone().requires_grad_()
    edges = torch.as_tensor(_edges(puppet.faces))
    joints = torch.as_tensor(puppet.joints, dtype=torch.int64).reshape(-1, 2)
    joint_rest = v0[joints[:, 0]] - v0[joints[:, 1]]
    px = size / max(W, H)  # render pixels per reference pixel
    opt = torch.optim.Adam([v], lr=lr / px)
    per = max(1, steps // len(sigmas))
    loss = torch.zeros(())
    for step in range(per * len(sigmas)):
        sigma = sigmas[min(step // per, len(sigmas) - 1)]
        for g in opt.param_groups:  # restart the step size at each level, decay within it
            g["lr"] = lr / px * (0.25 + 0.75 * (1 - (step % per) / per))
        opt.zero_grad()
        out = r((v / scale)[None], size)
        img = torch.cat([out.rgb, out.mask], 1)
        data = ((_blur(img, sigma) - _blur(target, sigma)) ** 2).sum() / (size * size) * 1e3
        reg = w_arap * arap_energy(v, v0, edges) + w_joint * (((v[joints[:, 0]] - v[joints[:, 1]]) - joint_rest) ** 2).sum()
        loss = data + reg
        loss.backward()
        opt.step()
    vf = v.detach().numpy()
    err = np.linalg.norm(vf - target_vertices, axis=1)
    parts = {n: float(err[puppet.vertex_part == k].mean()) for k, n in enumerate(puppet.part_names)}
    return FitResult(float(err.mean()), float(err.max()), parts, vf, float(loss.detach()))
