"""User-constrained deformation (paper section 4.2, Eq. 7-9) and the vertex-space comparison.

The user picks control points p_i on a frame and gives them targets p_i^trg. The puppet is
fitted to the frame (v = D(E(x))), each control point is located on the top-most triangle
under it and written with barycentric coordinates, p_i(v) = sum_k b_ik v_{f_i k}. Then

    L_user   = sum_i || p_i(v) - p_i^trg ||^2                                   (7)
    L_deform = L_user + alpha_1 L_reg + alpha_2 L_joints                          (8)

is minimised over the latent z, v = D(z), starting from z_0 = E(x) (Eq. 9 uses plain
gradient descent). The comparison of the paper's Figure 6 (right) minimises the same energy
directly over the vertices, with no learned prior.

Units (stated so alpha_1 = 25 and alpha_2 = 50 mean one thing): L_user is measured in the
unit the user drags in, squared pixels, of the 128 x 128 reference canvas that L_rec is also
measured at (:data:`~neuralpuppet.deform.losses.REFERENCE_SIDE`; a control point 3 px from
its target on a 128 px canvas adds 9, the same relative miss on a 64 px canvas adds 36), so
the balance of the terms does not change with the canvas size;
L_reg and L_joints are measured in the Neural Mesh Renderer's [-1, 1] image coordinates, as in
training (:func:`neuralpuppet.deform.losses.nmr_coordinates`): L_reg is
``arap_energy(model.arap, nmr(v), reduction="sum")`` (Eq. 2 against the puppet's rest pose, as
in training) and L_joints is ``joints_energy(nmr(v), joints)`` (Eq. 3). With all three terms in
NMR units (an earlier version) the paper's weights outweighed any drag: on the 128 px demo run
the minimum of Eq. 8 left the control points 8.3 of their 11 px from the targets; with L_user in
pixels, the same alphas meet them to about 0.4 px and still pick, among the poses of the
learned manifold that meet them, the most rigid one.

Solver. Gauss-Newton (Levenberg-Marquardt) on z, the default: with the rotations R_i held,
Eq. 8 is quadratic in the vertices, v = D(z) is linearised with the decoder's closed-form
Jacobian (:meth:`~neuralpuppet.deform.model.Decoder.jacobian`), and each iteration solves a
(Z, Z) system; the rotations are then refitted (the local step of ARAP), which can only lower
the energy. A step that does not lower Eq. 8 is retried with more damping. It stops when every
control point is within ``tolerance_px`` of its target, when Eq. 8 drops by less than
``min_improvement`` (relative), or after ``steps`` iterations. Plain gradient descent with the
paper's eta = 3e-4 and 2-5 iterations (``optimizer="gd"``, Eq. 9 literally) does not move the
control points measurably; Adam (``"adam"``, lr 0.1) and L-BFGS (``"lbfgs"``) are offered and
reach the same minima more slowly. The vertex-space solve uses ARAP's local-global iteration
(exact linear solves) on the same energy. ``benchmarks/deform.py`` measures them all.

Everything takes and returns tensors, so an interactive front end can call
:func:`constrained_deformation` on every mouse move.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch

from neuralpuppet.deform.arap import (
    ArapTerms,
    arap_energy,
    joints_energy,
    optimal_rotations,
    rotate2d,
)
from neuralpuppet.deform.losses import REFERENCE_SIDE, nmr_coordinates
from neuralpuppet.geometry.locate import locate_points
from neuralpuppet.deform.model import frozen
from neuralpuppet.errors import InputError

if TYPE_CHECKING:
    from neuralpuppet.deform.stage import DeformationModel

#: the paper's weights of Eq. 8
ALPHA_REG = 25.0
ALPHA_JOINTS = 50.0
#: how far off the canvas a target may lie, in canvas sizes (a puppet dragged further than this
#: is a typing error, and 1e30 px overflows the solve)
TARGET_REACH = 3.0
#: L_user's unit: pixels of the 128 x 128 reference canvas (see the module doc)
USER_UNIT = float(REFERENCE_SIDE)


class Controls(NamedTuple):
    """Control points fixed to the mesh.

    Attributes:
        face: (N,) int64 face of the top-most triangle under each point.
        bary: (N, 3) float32 barycentric coordinates in that face.
    """

    face: torch.Tensor
    bary: torch.Tensor


@dataclass(frozen=True)
class ConstrainedResult:
    """Outcome of a constrained solve.

    Attributes:
        vertices: (1, V, 2) float32 normalised canvas coordinates.
        z: (1, Z) float32 latent (None for the vertex-space solve).
        positions: (N, 2) float32 achieved control-point positions, normalised.
        distance_px: (N,) float32 distance of each control point to its target, canvas pixels.
        iterations: optimiser iterations used.
        seconds: wall-clock time of the solve.
        energy: dict of the final terms (user, reg, joints, total), floats.
    """

    vertices: torch.Tensor
    z: torch.Tensor | None
    positions: torch.Tensor
    distance_px: torch.Tensor
    iterations: int
    seconds: float
    energy: dict


def locate_controls(model: DeformationModel, vertices: torch.Tensor, points_canvas_px, labels=None) -> Controls:
    """Locate control points on the fitted puppet (top-most part, barycentric coordinates).

    Args:
        model: a :class:`~neuralpuppet.deform.stage.DeformationModel`.
        vertices: (V, 2) or (1, V, 2) fitted vertices, normalised canvas coordinates.
        points_canvas_px: (N, 2) points in canvas pixels (x right, y down).
        labels: optional (N,) names of the points for error messages (e.g. as the user gave them).

    Raises:
        InputError: a point lies outside the character (the message names it).
    """
    S = model.canvas_size
    v = torch.as_tensor(vertices).detach().reshape(-1, 2).cpu().numpy().astype(np.float64) * S
    p = np.asarray(points_canvas_px, dtype=np.float64).reshape(-1, 2)
    if len(p) == 0:
        raise InputError("no control points given")
    face, bary = locate_points(v, model.puppet.faces, model.puppet.face_part, p)
    for i in np.nonzero(face < 0)[0]:
        name = labels[i] if labels is not None else f"at canvas ({p[i, 0]:.1f}, {p[i, 1]:.1f}) px"
        raise InputError(f"control point {i + 1} {name} is outside the character: pick a point on the drawing")
    dev = model.device
    return Controls(torch.as_tensor(face, dtype=torch.long, device=dev),
                    torch.as_tensor(bary, dtype=torch.float32, device=dev))


def control_positions(faces: torch.Tensor, controls: Controls, vertices: torch.Tensor) -> torch.Tensor:
    """p_i(v) of Eq. 7: (B, V, 2) vertices -> (B, N, 2) control-point positions."""
    tri = vertices[:, faces[controls.face]]  # (B, N, 3, 2)
    return (controls.bary[None, :, :, None] * tri).sum(2)


def user_loss(positions: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """L_user of Eq. 7: sum_i ||p_i(v) - p_i^trg||^2 per pose.

    Args:
        positions: (B, N, 2) control-point positions p_i(v) (:func:`control_positions`),
            normalised canvas coordinates; targets: (N, 2) the same.

    Returns:
        (B,) squared distances summed over the points, in pixels of the 128 px reference
        canvas (``USER_UNIT``; see the module doc).
    """
    return (((positions - targets[None]) * USER_UNIT) ** 2).sum((1, 2))


def latent_gradient_step(z: torch.Tensor, eta: float) -> torch.Tensor:
    """Eq. 9 as printed: z <- z - eta * grad_z L_deform, in place on ``z`` (whose ``.grad``
    holds the gradient of Eq. 8). ``optimizer="gd"`` of :func:`constrained_deformation`; the
    default solve (Gauss-Newton, :func:`_gauss_newton`) is beyond the paper."""
    with torch.no_grad():
        z.add_(z.grad, alpha=-eta)
    return z


def arap_terms(model: DeformationModel, rest: str = "start", v0: torch.Tensor | None = None) -> ArapTerms:
    """The ARAP terms L_reg is measured with.

    Args:
        rest: "rest" measures Eq. 2 against the puppet's rest pose, exactly as in training;
            "start" against the fitted pose ``v0`` (the shape being edited, as in ARAP
            editing: the fit is then a minimum of L_reg, and only the user's drag moves it).
            Same edges and cotangent weights (of the puppet's rest mesh) either way.
        v0: (1, V, 2) or (V, 2) normalised starting vertices, needed for "start".
    """
    if rest == "rest":
        return model.arap
    if rest != "start":
        raise InputError(f"rest must be 'start' or 'rest', got {rest!r}")
    if v0 is None:
        raise InputError("arap_terms: rest='start' needs the starting vertices v0")
    a = model.arap
    start = nmr_coordinates(torch.as_tensor(v0).detach().reshape(-1, 2)).to(a.rest)
    return ArapTerms(start, a.src, a.dst, a.weight, a.num_vertices)


def deform_energy(model: DeformationModel, vertices: torch.Tensor, controls: Controls, targets: torch.Tensor,
                  alpha_1: float = ALPHA_REG, alpha_2: float = ALPHA_JOINTS,
                  arap: ArapTerms | None = None) -> dict[str, torch.Tensor]:
    """The terms of Eq. 8 for (B, V, 2) normalised vertices and (N, 2) normalised targets.

    ``arap`` defaults to ``model.arap`` (Eq. 2 against the rest pose); see :func:`arap_terms`.

    Returns:
        dict of (B,) tensors: user (Eq. 7, squared pixels of the 128 px reference canvas), reg (Eq. 2) and joints
        (Eq. 3) in NMR [-1, 1] units, total (Eq. 8); see the module doc.
    """
    faces = model.renderer.faces
    user = user_loss(control_positions(faces, controls, vertices), targets)  # Eq. 7
    v = nmr_coordinates(vertices)
    reg = arap_energy(arap if arap is not None else model.arap, v, reduction="sum")
    jl = joints_energy(v, model.joints)
    return {"user": user, "reg": reg, "joints": jl, "total": user + alpha_1 * reg + alpha_2 * jl}


def _check_targets(controls: Controls, targets) -> torch.Tensor:
    t = torch.as_tensor(targets, dtype=torch.float32, device=controls.bary.device).reshape(-1, 2)
    if t.shape[0] != controls.face.shape[0]:
        raise InputError(f"{t.shape[0]} targets for {controls.face.shape[0]} control points")
    if not bool(torch.isfinite(t).all()):
        raise InputError("targets must be finite")
    off = ((t < -TARGET_REACH) | (t > 1 + TARGET_REACH)).any(1)
    if bool(off.any()):
        i = int(off.nonzero()[0, 0])
        raise InputError(f"target {i + 1} ({float(t[i, 0]):g}, {float(t[i, 1]):g} in canvas sizes) is more than "
                         f"{TARGET_REACH:g} canvas sizes off the canvas")
    return t


def _distances_px(model: DeformationModel, controls: Controls, vertices: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """(N,) distance of each control point of (1, V, 2) vertices to its target, canvas pixels."""
    p = control_positions(model.renderer.faces, controls, vertices.detach())[0]
    return (p - targets).norm(dim=-1) * model.canvas_size


def _solve(var: torch.Tensor, to_vertices, model: DeformationModel, controls, targets, arap, alpha_1, alpha_2, steps, lr,
           optimizer: str, tolerance_px: float, min_improvement: float, patience: int = 5):
    """Shared optimisation loop over ``var`` ((1, Z) or (1, V, 2)); returns (var, iterations).

    Stops after ``steps`` iterations, once every control point is within ``tolerance_px``, or
    when L_deform has not dropped by ``min_improvement`` (relative) below its best for
    ``patience`` iterations.
    """
    if optimizer == "adam":
        opt = torch.optim.Adam([var], lr=lr)
    elif optimizer == "gd":  # Eq. 9
        opt = None
    else:  # "lbfgs" (constrained_deformation checked the name)
        opt = torch.optim.LBFGS([var], lr=lr, max_iter=1, history_size=20, line_search_fn="strong_wolfe")

    best, since, it = float("inf"), 0, 0

    def stop(v, val) -> bool:
        """Within tolerance, or stalled; updates the stall counter."""
        nonlocal best, since
        if float(_distances_px(model, controls, v, targets).max()) <= tolerance_px:
            return True
        if val < best * (1 - min_improvement):
            best, since = val, 0
        else:
            since += 1
        return min_improvement > 0 and since >= patience

    if optimizer == "lbfgs":
        def closure():
            opt.zero_grad(set_to_none=True)
            e = deform_energy(model, to_vertices(var), controls, targets, alpha_1, alpha_2, arap)["total"].sum()
            e.backward()
            return e

        for it in range(1, steps + 1):
            opt.step(closure)
            with torch.no_grad():
                v = to_vertices(var)
                val = float(deform_energy(model, v, controls, targets, alpha_1, alpha_2, arap)["total"].sum())
            if stop(v, val):
                break
        return var, it
    # first-order methods: one forward and backward per iteration; the check uses the iterate
    # the forward pass was at, and the loop ends there (before stepping away from it)
    for it in range(steps + 1):
        v = to_vertices(var)
        e = deform_energy(model, v, controls, targets, alpha_1, alpha_2, arap)["total"].sum()
        if stop(v, float(e.detach())) or it == steps:
            break
        var.grad = None
        e.backward()
        if opt is None:
            latent_gradient_step(var, lr)
        else:
            opt.step()
    return var, it


def _result(model: DeformationModel, vertices, z, controls, targets, arap, alpha_1, alpha_2, iterations, t0) -> ConstrainedResult:
    with torch.no_grad():
        pos = control_positions(model.renderer.faces, controls, vertices)[0]
        terms = deform_energy(model, vertices, controls, targets, alpha_1, alpha_2, arap)
    dist = (pos - targets).norm(dim=-1) * model.canvas_size
    return ConstrainedResult(vertices.detach(), None if z is None else z.detach(), pos.detach(), dist.detach(),
                             iterations, time.perf_counter() - t0, {k: float(v[0]) for k, v in terms.items()})


def constrained_deformation(model: DeformationModel, z0: torch.Tensor, controls: Controls, targets, alpha_1: float = ALPHA_REG,
                            alpha_2: float = ALPHA_JOINTS, steps: int = 20, lr: float | None = None,
                            optimizer: str = "gauss-newton", tolerance_px: float = 0.25,
                            min_improvement: float = 1e-3, rest: str = "rest") -> ConstrainedResult:
    """Minimise L_deform (Eq. 8) over the latent z, starting from z_0 = E(x) (Eq. 9).

    Args:
        model: a :class:`~neuralpuppet.deform.stage.DeformationModel`.
        z0: (1, Z) float32 starting latent (``model.network.encode(x)``).
        controls: from :func:`locate_controls` on ``D(z0)`` or on the fit z0 was projected from
            (the same mesh: barycentric coordinates hold on either).
        targets: (N, 2) target positions, normalised canvas coordinates (pixels / S).
        alpha_1, alpha_2: weights of L_reg and L_joints (the paper's 25 and 50; units in the
            module doc).
        steps: most iterations (default 20 for Gauss-Newton, which needs 2-8; give Adam 50+).
        lr: step size of the first-order methods; default 0.1 for Adam, the paper's 3e-4 for
            "gd", 1 for L-BFGS. Gauss-Newton has none (its damping adapts).
        optimizer: "gauss-newton" (default), "adam", "gd" (Eq. 9 literally) or "lbfgs".
        tolerance_px: stop once every control point is this close to its target (canvas px).
        min_improvement: stop when L_deform drops by less than this fraction (Gauss-Newton: in
            one iteration; first-order methods: below their best for 5 iterations); 0 disables.
        rest: what L_reg measures rigidity against: "rest" (the puppet's rest pose, as in
            training; default) or "start" (the fit D(z0)); see :func:`arap_terms`.

    Returns:
        :class:`ConstrainedResult` with z (1, Z) and vertices (1, V, 2).
    """
    if steps < 0:
        raise InputError(f"steps must be >= 0, got {steps}")
    optimizers = ("gauss-newton", "adam", "gd", "lbfgs")
    if optimizer not in optimizers:
        raise InputError(f"optimizer must be one of {', '.join(optimizers)}, got {optimizer!r}")
    targets = _check_targets(controls, targets)
    net = model.network
    z0 = torch.as_tensor(z0, dtype=torch.float32, device=model.device).reshape(1, -1)
    lr = lr if lr is not None else {"adam": 0.1, "gd": 3e-4, "lbfgs": 1.0}.get(optimizer, 0.1)
    t0 = time.perf_counter()
    was_training = net.training
    net.eval()
    try:
        with frozen(net):
            z = z0.detach().clone().requires_grad_(optimizer != "gauss-newton")
            with torch.no_grad():
                arap = arap_terms(model, rest, net.decode(z) if rest == "start" else None)
            it = 0
            if steps and optimizer == "gauss-newton":
                with torch.no_grad():
                    eq = _Eq8(model, controls, targets, arap, alpha_1, alpha_2)
                    z, it = _gauss_newton(model, z, eq, controls, targets, steps, tolerance_px, min_improvement)
            elif steps:
                z, it = _solve(z, net.decode, model, controls, targets, arap, alpha_1, alpha_2, steps, lr, optimizer,
                               tolerance_px, min_improvement)
            with torch.no_grad():
                v = net.decode(z)
    finally:
        net.train(was_training)
    return _result(model, v, z, controls, targets, arap, alpha_1, alpha_2, it, t0)


class _Eq8:
    """Eq. 8 as a quadratic in the NMR vertices x (V, 2) once the rotations R_i are held.

    E(x) = sum_c x_c^T A x_c - 2 b_c^T x_c + const  (c = x, y), with

    A = alpha_1 sum_e w_e (e_i - e_j)(e_i - e_j)^T + alpha_2 sum_joints (e_p - e_q)(e_p - e_q)^T
        + u B^T B,
    b = alpha_1 sum_e w_e (e_i - e_j) (R_i r_ij)^T + u B^T t,

    B (N, V) the control points' barycentric rows, t (N, 2) the targets (NMR), r_ij the rest
    edges and u = (USER_UNIT / 2)^2 converting L_user to squared reference pixels. With R_i the optimal rotations of
    x, E(x) is exactly ``deform_energy(...)["total"]`` (tested). float64 on the CPU.
    """

    def __init__(self, model: DeformationModel, controls: Controls, targets: torch.Tensor, arap: ArapTerms,
                 alpha_1: float, alpha_2: float):
        a = arap.to("cpu", torch.float64)
        V = a.num_vertices
        self.arap, self.alpha_1 = a, float(alpha_1)
        self.user_weight = (USER_UNIT / 2.0) ** 2
        w = a.weight * self.alpha_1
        src, dst = a.src, a.dst
        A = torch.zeros(V, V, dtype=torch.float64)

        def add_pairs(i, k, weight):  # A += sum weight (e_i - e_k)(e_i - e_k)^T
            A.index_put_((i, i), weight, accumulate=True)
            A.index_put_((k, k), weight, accumulate=True)
            A.index_put_((i, k), -weight, accumulate=True)
            A.index_put_((k, i), -weight, accumulate=True)

        add_pairs(src, dst, w)
        j = model.joints.cpu()
        if j.numel():
            add_pairs(j[:, 0], j[:, 1], torch.full((len(j),), float(alpha_2), dtype=torch.float64))
        B = torch.zeros(len(controls.face), V, dtype=torch.float64)  # (N, V)
        B.scatter_(1, model.renderer.faces.cpu()[controls.face.cpu()], controls.bary.cpu().double())
        t = nmr_coordinates(targets.detach().cpu().double())  # (N, 2)
        self.A = A + self.user_weight * (B.T @ B)
        self.b_user = self.user_weight * (B.T @ t)  # (V, 2)
        self.c_user = self.user_weight * float((t * t).sum())
        self._w = w

    def rhs(self, x: torch.Tensor) -> tuple[torch.Tensor, float]:
        """b (V, 2) and the constant of E for the rotations fitted to x (V, 2)."""
        a = self.arap
        rot = optimal_rotations(a, x[None])[0]  # (V, 2) cos, sin
        r = rotate2d(a.rest_edges, rot[a.src, 0], rot[a.src, 1])  # R_i r_ij (2E, 2)
        wr = self._w[:, None] * r
        b = torch.zeros_like(x).index_add_(0, a.src, wr).index_add_(0, a.dst, -wr) + self.b_user
        return b, float((self._w * (r * r).sum(1)).sum()) + self.c_user

    def energy(self, x: torch.Tensor) -> tuple[float, torch.Tensor]:
        """E(x) with the optimal rotations of x, and its b."""
        b, const = self.rhs(x)
        return float((x * (self.A @ x)).sum() - 2.0 * (b * x).sum()) + const, b


def _gauss_newton(model: DeformationModel, z0: torch.Tensor, eq: _Eq8, controls: Controls, targets: torch.Tensor, steps: int,
                  tolerance_px: float, min_improvement: float, damping: float = 1e-4) -> tuple[torch.Tensor, int]:
    """Levenberg-Marquardt on z for Eq. 8; see the module doc. Returns z (1, Z) and iterations."""
    dec = model.network.decoder
    dev = z0.device

    def vertices(z):  # (Z,) float64 -> NMR (V, 2) float64 on the CPU
        return nmr_coordinates(dec(z.to(dev, torch.float32)[None])[0].double().cpu())

    def met(x) -> bool:
        v = ((x + 1) / 2).to(dev, torch.float32)[None]
        return float(_distances_px(model, controls, v, targets).max()) <= tolerance_px

    z = z0.detach().reshape(-1).double().cpu()
    x = vertices(z)
    e, b = eq.energy(x)
    mu, it = damping, 0
    for it in range(1, steps + 1):
        if met(x):
            return z[None].float().to(dev), it - 1
        J = 2.0 * dec.jacobian(z.to(dev, torch.float32)).double().cpu()  # d x / d z (V, 2, Z)
        Jc = J.permute(1, 0, 2)  # (2, V, Z)
        AJ = eq.A @ Jc  # (2, V, Z)
        H = (Jc.transpose(1, 2) @ AJ).sum(0)  # (Z, Z)
        g = (AJ.transpose(1, 2) @ x.T[:, :, None]).sum(0)[:, 0] - (Jc.transpose(1, 2) @ b.T[:, :, None]).sum(0)[:, 0]
        diag = H.diagonal().clamp(min=1e-12)
        accepted = False
        for _ in range(8):  # raise the damping until the step lowers Eq. 8
            dz = torch.linalg.solve(H + mu * torch.diag(diag), -g)
            zn = z + dz
            xn = vertices(zn)
            en, bn = eq.energy(xn)
            if en < e:
                accepted = True
                break
            mu *= 10.0
        if not accepted:
            break
        improvement = (e - en) / max(abs(e), 1e-30)
        z, x, e, b = zn, xn, en, bn
        mu = max(mu / 10.0, 1e-9)
        if improvement < min_improvement:
            break
    return z[None].float().to(dev), it


def vertex_space_deformation(model: DeformationModel, v0: torch.Tensor, controls: Controls, targets, alpha_1: float = ALPHA_REG,
                             alpha_2: float = ALPHA_JOINTS, steps: int = 100, rest: str = "rest",
                             tolerance: float = 1e-4, damping: float = 1e-6) -> ConstrainedResult:
    """The paper's comparison (Figure 6, right): the same energy (Eq. 8) minimised over the vertices.

    No learned prior: only ARAP and the joints keep the mesh together, so the deformation
    stays local. The solver is ARAP's own local-global iteration (Sorkine and Alexa 2007):
    with the rotations R_i fixed, Eq. 8 is quadratic in v and its minimiser is one linear
    solve with a (V, V) matrix that does not change (Cholesky-factored once); then the
    rotations are refitted (:func:`~neuralpuppet.deform.arap.optimal_rotations`). Each
    iteration lowers Eq. 8; it stops when the vertices move less than ``tolerance``.

    Args:
        v0: (1, V, 2) or (V, 2) starting vertices (the fit D(E(x))), normalised.
        steps: most local-global iterations.
        rest: "rest" (default, Eq. 2 as in training) or "start" (against ``v0``).
        tolerance: stop when no vertex moved more than this (NMR units: 1e-4 is 0.006 px at
            S = 128) in an iteration.
        damping: a tiny pull towards ``v0`` (times I) so parts tied to nothing stay put.

    Returns:
        :class:`ConstrainedResult` with z None.
    """
    if steps < 0:
        raise InputError(f"steps must be >= 0, got {steps}")
    targets = _check_targets(controls, targets)
    dev = model.device
    v0 = torch.as_tensor(v0, dtype=torch.float32, device=dev).reshape(1, -1, 2)
    t0 = time.perf_counter()
    arap = arap_terms(model, rest, v0)
    eq = _Eq8(model, controls, targets, arap, alpha_1, alpha_2)
    V = eq.A.shape[0]
    L = torch.linalg.cholesky(eq.A + damping * torch.eye(V, dtype=torch.float64))
    x = nmr_coordinates(v0[0].detach().cpu().double())  # (V, 2) NMR units
    x0 = x.clone()
    it = 0
    for it in range(1, steps + 1):
        b, _ = eq.rhs(x)  # local step: rotations fitted to x
        new = torch.cholesky_solve(b + damping * x0, L)  # global step
        moved = float((new - x).abs().max())
        x = new
        if moved < tolerance:
            break
    verts = ((x + 1) / 2).to(dev, torch.float32)[None]
    return _result(model, verts, None, controls, targets, arap, alpha_1, alpha_2, it, t0)
