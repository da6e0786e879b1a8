"""As-rigid-as-possible regularisation (paper Eq. 2) and the joints loss (Eq. 3).

ARAP (Sorkine and Alexa 2007) in 2D, within each part of the puppet:

    L_reg = sum_i sum_{j in N(i)} w_ij || (v_i - v_j) - R_i (\\hat v_i - \\hat v_j) ||^2       (2)

with \\hat v the rest vertices, v the deformed ones, w_ij the cotangent weights of the rest
mesh and R_i the rotation that best maps the rest one-ring of i onto the deformed one. (The
paper's text swaps which symbol is "before" and "after"; the energy is the same up to
which side R_i multiplies, and we follow Sorkine and Alexa.) In 2D, R_i has a closed form:
with a_ij = \\hat v_i - \\hat v_j and b_ij = v_i - v_j,

    c_i = sum_j w_ij (a_ij . b_ij),   s_i = sum_j w_ij (a_ij x b_ij),
    R_i = [[cos, -sin], [sin, cos]] with (cos, sin) = (c_i, s_i) / ||(c_i, s_i)||,

which minimises the energy of vertex i over rotations (the 2D case of the SVD solution).
R_i depends on v; by the envelope theorem the gradient of L_reg is the same whether R_i is
treated as a constant or not, and we let autograd differentiate through it.

Because puppet triangles never straddle two parts, the edges of the rest mesh only connect
vertices of the same part, so "within each part" is automatic. A part drawn in several pieces
(two eyes on one layer) has one mesh a piece; :func:`tie_edges` adds a few edges from each
smaller piece to the largest (beyond the paper), so that the pieces keep their places
relative to each other and the part moves as one.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from neuralpuppet.errors import InputError


def cotangent_weights(vertices: np.ndarray, faces: np.ndarray, clamp_min: float | None = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Cotangent weights of the undirected edges of a triangle mesh.

    For an edge (i, j) with opposite angles alpha and beta in its one or two triangles,
    ``w_ij = (cot alpha + cot beta) / 2`` (one term only on a boundary edge).

    Args:
        vertices: (V, 2) float rest positions.
        faces: (F, 3) int triangle indices.
        clamp_min: lower bound for the weights; cotangent weights go negative across
            obtuse angles, which makes ARAP indefinite, so by default they are clamped at 0.
            ``None`` keeps the raw values.

    Returns:
        edges: (E, 2) int64 undirected edges with ``edges[:, 0] < edges[:, 1]``, sorted.
        weights: (E,) float64.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if f.size == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.float64)
    acc: dict[tuple[int, int], float] = {}
    for k in range(3):
        # angle at corner k is opposite the edge (k+1, k+2)
        i, j, o = f[:, (k + 1) % 3], f[:, (k + 2) % 3], f[:, k]
        e1 = v[i] - v[o]
        e2 = v[j] - v[o]
        dot = (e1 * e2).sum(1)
        cross = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        cot = dot / np.maximum(cross, 1e-12)
        lo, hi = np.minimum(i, j), np.maximum(i, j)
        for a, b, c in zip(lo.tolist(), hi.tolist(), cot.tolist()):
            acc[(a, b)] = acc.get((a, b), 0.0) + 0.5 * c
    keys = sorted(acc)
    edges = np.asarray(keys, dtype=np.int64).reshape(-1, 2)
    weights = np.asarray([acc[k] for k in keys], dtype=np.float64)
    if clamp_min is not None:
        weights = np.maximum(weights, clamp_min)
    return edges, weights


def tie_edges(vertices: np.ndarray, faces: np.ndarray, vertex_part: np.ndarray, ties: int = 3) -> np.ndarray:
    """Edges that tie the pieces of a part drawn in several pieces to its largest piece.

    From each smaller piece, ``ties`` of its vertices spread over it (farthest-point order,
    starting nearest the largest piece) are joined to their nearest vertex of the largest
    piece: with two or more ties, the pieces' relative position and turn are held.

    Returns:
        (T, 2) int64 edges, ``edges[:, 0] < edges[:, 1]`` (empty for parts in one piece).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components as cc

    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    part = np.asarray(vertex_part, np.int64)
    V = len(v)
    if V == 0 or len(f) == 0:
        return np.zeros((0, 2), np.int64)
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    _, comp = cc(coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(V, V)), directed=False)
    out = []
    for k in np.unique(part):
        comps = np.unique(comp[part == k])
        if len(comps) < 2:
            continue
        sizes = [(comp == c).sum() for c in comps]
        main = np.nonzero(comp == comps[int(np.argmax(sizes))])[0]
        for c in comps:
            piece = np.nonzero(comp == c)[0]
            if c == comps[int(np.argmax(sizes))]:
                continue
            d = np.linalg.norm(v[piece][:, None] - v[main][None], axis=-1)  # (n, m)
            chosen = [int(np.argmin(d.min(1)))]
            while len(chosen) < min(ties, len(piece)):
                far = np.linalg.norm(v[piece][:, None] - v[piece][chosen][None], axis=-1).min(1)
                chosen.append(int(np.argmax(far)))
            for i in chosen:
                a, b = int(piece[i]), int(main[np.argmin(d[i])])
                out.append((min(a, b), max(a, b)))
    return np.asarray(sorted(set(out)), np.int64).reshape(-1, 2)


@dataclass(frozen=True, eq=False)
class ArapTerms:
    """What ARAP needs of the rest mesh, as tensors.

    Attributes:
        rest: (V, 2) rest vertices \\hat v in the coordinates the energy is measured in.
        src: (2E,) int64 vertex i of each directed edge (both directions of every edge).
        dst: (2E,) int64 vertex j.
        weight: (2E,) cotangent weight w_ij.
        num_vertices: V.
        rest_edges: (2E, 2) rest edge vectors \\hat v_i - \\hat v_j (derived, cached).
    """

    rest: torch.Tensor
    src: torch.Tensor
    dst: torch.Tensor
    weight: torch.Tensor
    num_vertices: int

    @functools.cached_property
    def rest_edges(self) -> torch.Tensor:
        return self.rest[self.src] - self.rest[self.dst]

    @staticmethod
    def from_mesh(rest: np.ndarray, faces: np.ndarray, device="cpu", dtype=torch.float32, clamp_min: float | None = 0.0,
                  vertex_part: np.ndarray | None = None) -> "ArapTerms":
        """The terms of a rest mesh; with ``vertex_part``, parts in several pieces are tied
        (:func:`tie_edges`, each tie weighted as the part's median cotangent weight)."""
        edges, w = cotangent_weights(rest, faces, clamp_min=clamp_min)
        if vertex_part is not None:
            ties = tie_edges(rest, faces, vertex_part)
            if len(ties):
                part = np.asarray(vertex_part)
                tw = [float(np.median(w[part[edges[:, 0]] == part[t[0]]])) if len(w) else 1.0 for t in ties]
                edges = np.concatenate([edges, ties])
                w = np.concatenate([w, np.asarray(tw)])
        src = np.concatenate([edges[:, 0], edges[:, 1]])
        dst = np.concatenate([edges[:, 1], edges[:, 0]])
        ww = np.concatenate([w, w])
        return ArapTerms(
            rest=torch.as_tensor(rest, dtype=dtype, device=device),
            src=torch.as_tensor(src, device=device),
            dst=torch.as_tensor(dst, device=device),
            weight=torch.as_tensor(ww, dtype=dtype, device=device),
            num_vertices=len(rest),
        )

    def to(self, device=None, dtype=None) -> "ArapTerms":
        dtype = dtype or self.rest.dtype
        return ArapTerms(self.rest.to(device, dtype), self.src.to(device), self.dst.to(device),
                         self.weight.to(device, dtype), self.num_vertices)


def _deformed_edges(terms: ArapTerms, vertices: torch.Tensor) -> torch.Tensor:
    """(B, 2E, 2) deformed edge vectors v_i - v_j of every directed edge."""
    return vertices.index_select(1, terms.src) - vertices.index_select(1, terms.dst)


def rotate2d(points: torch.Tensor, c, s) -> torch.Tensor:
    """Points (..., 2) turned by the angle whose cosine and sine are ``c`` and ``s``.

    ``c`` and ``s`` are floats or tensors broadcast against the points' leading dimensions.
    """
    return torch.stack([c * points[..., 0] - s * points[..., 1], s * points[..., 0] + c * points[..., 1]], -1)


def _rotations_from_edges(terms: ArapTerms, b: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    a = terms.rest_edges  # (2E, 2) rest edges
    w = terms.weight
    dot = w * (a * b).sum(-1)  # (B, 2E)
    cross = w * (a[:, 0] * b[..., 1] - a[:, 1] * b[..., 0])  # (B, 2E)
    B, V = b.shape[0], terms.num_vertices
    cs = b.new_zeros(B, V, 2).index_add(1, terms.src, torch.stack([dot, cross], -1))
    norm = torch.sqrt((cs * cs).sum(-1, keepdim=True) + eps)
    ident = cs.new_tensor([1.0, 0.0])
    return torch.where(norm > 1e-5, cs / norm, ident)


def optimal_rotations(terms: ArapTerms, vertices: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Per-vertex optimal rotations R_i of Eq. 2 in closed form.

    Args:
        vertices: (B, V, 2) deformed vertices.

    Returns:
        (B, V, 2) the (cos, sin) of each R_i; an isolated vertex gets the identity.
    """
    return _rotations_from_edges(terms, _deformed_edges(terms, vertices), eps)


def arap_energy(terms: ArapTerms, vertices: torch.Tensor, reduction: str = "mean_vertex") -> torch.Tensor:
    """ARAP energy of Eq. 2 for a batch of deformed meshes.

    Args:
        terms: rest mesh terms (:meth:`ArapTerms.from_mesh`).
        vertices: (B, V, 2) deformed vertices, same units as ``terms.rest``.
        reduction: "sum" (Eq. 2 as written, per mesh), "mean_vertex" (Eq. 2 divided by V,
            the default: it makes the weight independent of mesh resolution), or "none"
            (per-vertex energies).

    Returns:
        (B,) energies, or (B, V) for reduction "none".
    """
    if vertices.ndim != 3 or vertices.shape[1:] != (terms.num_vertices, 2):
        raise InputError(f"vertices must be (B, {terms.num_vertices}, 2), got {tuple(vertices.shape)}")
    if reduction not in ("sum", "mean_vertex", "none"):
        raise InputError(f"unknown reduction {reduction!r} (sum, mean_vertex or none)")
    b = _deformed_edges(terms, vertices)  # (B, 2E, 2)
    rot = _rotations_from_edges(terms, b).index_select(1, terms.src)  # (B, 2E, 2) R_i of each edge's i
    c, s = rot[..., 0], rot[..., 1]
    a = terms.rest_edges  # (2E, 2)
    ra = rotate2d(a, c, s)  # (B, 2E, 2)
    per_edge = terms.weight * ((b - ra) ** 2).sum(-1)  # (B, 2E)
    if reduction == "none":
        return vertices.new_zeros(vertices.shape[0], terms.num_vertices).index_add(1, terms.src, per_edge)
    total = per_edge.sum(1)
    return total if reduction == "sum" else total / terms.num_vertices


def joints_energy(vertices: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
    """Joints loss of Eq. 3: sum_i ||p_i - q_i||^2 per mesh.

    Args:
        vertices: (B, V, 2).
        joints: (J, 2) int64 vertex pairs (p, q).

    Returns:
        (B,) energies (zero when there are no joints).
    """
    if joints.numel() == 0:
        return vertices.new_zeros(vertices.shape[0])
    d = vertices[:, joints[:, 0]] - vertices[:, joints[:, 1]]  # (B, J, 2)
    return (d * d).sum((1, 2))
