"""As-rigid-as-possible deformation of a mesh by handles (Sorkine and Alexa 2007), the plain
deformation AnimatedDrawings moves a drawing with: no learned prior, only the rigidity of
each one-ring and the handles.

Minimise, over the vertices x (V, 2) of one rest mesh r,

    E(x) = sum_i sum_{j in N(i)} w_ij || (x_i - x_j) - R_i (r_i - r_j) ||^2

subject to the handles, points fixed to the mesh by barycentric coordinates and moved
exactly to their targets: ``sum_k b_hk x_{f_h k} = t_h`` (a handle on a vertex is a point
with the barycentric coordinates (1, 0, 0)). The local-global solve: with the rotations R_i
held, E is quadratic and its constrained minimiser is one sparse KKT system (the cotangent
Laplacian bordered by the handles), factored once; then each R_i is refitted to x (the 2D
closed form of :mod:`neuralpuppet.deform.arap`). Each iteration lowers E; the handles are met
to rounding at every iteration.

The puppet's own deformation (:mod:`neuralpuppet.apps.constrain`) minimises the same kind
of energy over the learned pose space instead; :mod:`neuralpuppet.apps.animate` compares
the two.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from neuralpuppet.deform.arap import cotangent_weights
from neuralpuppet.errors import InputError

#: the smallest edge weight, as a share of the mean cotangent weight: cotangent weights are 0
#: or negative across obtuse angles, which could cut the mesh apart or make E indefinite
MIN_WEIGHT = 0.05


@dataclass(frozen=True, eq=False)
class ArapHandles:
    """A factored ARAP-with-handles system of one rest mesh and one set of handles.

    V vertices, E undirected edges, H handles.

    Attributes:
        rest: (V, 2) float64 rest positions.
        edges: (E, 2) int64 undirected edges; weight: (E,) float64 their weights.
        handle_face: (H,) int64 face of each handle; handle_bary: (H, 3) float64.
        faces: (F, 3) int64.
        solve: the factored KKT matrix's solve, (V + H, 2) -> (V + H, 2).
    """

    rest: np.ndarray
    faces: np.ndarray
    edges: np.ndarray
    weight: np.ndarray
    handle_face: np.ndarray
    handle_bary: np.ndarray
    solve: object

    @property
    def num_handles(self) -> int:
        return len(self.handle_face)


def arap_handles(rest: np.ndarray, faces: np.ndarray, handle_face: np.ndarray, handle_bary: np.ndarray) -> ArapHandles:
    """Build and factor the system (once per mesh and handle set; the targets come later).

    Args:
        rest: (V, 2) rest vertices; faces: (F, 3) int triangles.
        handle_face: (H,) int face of each handle; handle_bary: (H, 3) its barycentric coordinates.

    Raises:
        InputError: no handles, a handle's face out of range, a piece of the mesh no handle
            holds, or handles that contradict each other (two on one point).
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components
    from scipy.sparse.linalg import splu

    r = np.asarray(rest, np.float64).reshape(-1, 2)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    hf = np.asarray(handle_face, np.int64).reshape(-1)
    hb = np.asarray(handle_bary, np.float64).reshape(-1, 3)
    V, H = len(r), len(hf)
    if H == 0:
        raise InputError("ARAP needs at least one handle")
    if len(hb) != H:
        raise InputError(f"{H} handle faces but {len(hb)} barycentric rows")
    if (hf < 0).any() or (hf >= len(f)).any():
        raise InputError(f"handle faces must lie in 0..{len(f) - 1}")
    edges, w = cotangent_weights(r, f, clamp_min=None)
    w = np.maximum(w, MIN_WEIGHT * max(float(np.abs(w).mean()), 1e-12))
    i, j = edges[:, 0], edges[:, 1]
    # E counts each undirected edge from both ends: L = 2 sum_e w_e (e_i - e_j)(e_i - e_j)^T
    L = sp.coo_matrix((np.concatenate([-w, -w, w, w]) * 2.0,
                       (np.concatenate([i, j, i, j]), np.concatenate([j, i, i, j]))), shape=(V, V)).tocsr()
    n_comp, comp = connected_components(sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(V, V)), directed=False)
    held = np.unique(comp[f[hf, 0]])
    if len(held) < n_comp:
        raise InputError(f"the mesh has {n_comp} pieces and the handles hold only {len(held)}: every piece needs a handle")
    C = sp.coo_matrix((hb.reshape(-1), (np.repeat(np.arange(H), 3), f[hf].reshape(-1))), shape=(H, V)).tocsr()
    K = sp.bmat([[L, C.T], [C, None]], format="csc")
    try:
        lu = splu(K)
    except RuntimeError as e:  # singular: two handles on one point, or on a line that leaves a piece free
        raise InputError(f"the handles do not determine the deformation ({e}): give handles at distinct points") from None
    return ArapHandles(r, f, edges, w, hf, hb, lu.solve)


def fit_rotations(system: ArapHandles, x: np.ndarray) -> np.ndarray:
    """(V, 2) (cos, sin) of the rotation R_i that best maps each rest one-ring onto x's."""
    r, (i, j), w = system.rest, system.edges.T, system.weight
    a = r[i] - r[j]  # rest edges (E, 2)
    b = x[i] - x[j]  # deformed edges
    dot = w * (a * b).sum(1)
    cross = w * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    V = len(r)
    c = np.bincount(i, dot, V) + np.bincount(j, dot, V)  # the edge seen from both ends: same a.b, a x b
    s = np.bincount(i, cross, V) + np.bincount(j, cross, V)
    n = np.hypot(c, s)
    ok = n > 1e-300
    return np.stack([np.where(ok, c / np.where(ok, n, 1), 1.0), np.where(ok, s / np.where(ok, n, 1), 0.0)], 1)


def _rhs(system: ArapHandles, rot: np.ndarray) -> np.ndarray:
    """b (V, 2) of the global step: sum_j w_ij (R_i + R_j)(r_i - r_j)."""
    r, (i, j), w = system.rest, system.edges.T, system.weight
    a = r[i] - r[j]
    c = rot[i, 0] + rot[j, 0]
    s = rot[i, 1] + rot[j, 1]
    ra = w[:, None] * np.stack([c * a[:, 0] - s * a[:, 1], s * a[:, 0] + c * a[:, 1]], 1)  # (E, 2)
    V = len(r)
    b = np.zeros((V, 2))
    np.add.at(b, i, ra)
    np.add.at(b, j, -ra)
    return b


def arap_energy_np(system: ArapHandles, x: np.ndarray) -> float:
    """E(x) with the rotations fitted to x (both ends of every edge)."""
    rot = fit_rotations(system, x)
    r, (i, j), w = system.rest, system.edges.T, system.weight
    a, b = r[i] - r[j], x[i] - x[j]
    e = 0.0
    for k in (i, j):
        c, s = rot[k, 0], rot[k, 1]
        ra = np.stack([c * a[:, 0] - s * a[:, 1], s * a[:, 0] + c * a[:, 1]], 1)
        e += float((w * ((b - ra) ** 2).sum(1)).sum())
    return e


def arap_deform(system: ArapHandles, targets: np.ndarray, init: np.ndarray | None = None, iterations: int = 30,
                tolerance: float = 1e-9) -> tuple[np.ndarray, int]:
    """Deform the rest mesh so that the handles reach ``targets``.

    Args:
        targets: (H, 2) handle targets, the rest's units.
        init: (V, 2) starting vertices (the previous frame's, for an animation), default the rest.
        iterations: most local-global iterations.
        tolerance: stop when no vertex moves more than this (the rest's units) in an iteration.

    Returns:
        (V, 2) float64 vertices, each handle exactly on its target (to rounding), and the
        iterations used.
    """
    t = np.asarray(targets, np.float64).reshape(-1, 2)
    if t.shape[0] != system.num_handles:
        raise InputError(f"{t.shape[0]} targets for {system.num_handles} handles")
    if not np.isfinite(t).all():
        raise InputError("handle targets must be finite")
    x = system.rest.copy() if init is None else np.asarray(init, np.float64).reshape(-1, 2).copy()
    V = len(x)
    it = 0
    for it in range(1, max(1, iterations) + 1):
        rot = fit_rotations(system, x)
        sol = system.solve(np.concatenate([_rhs(system, rot), t]))
        new = sol[:V]
        moved = float(np.abs(new - x).max())
        x = new
        if moved < tolerance:
            break
    return x, it
