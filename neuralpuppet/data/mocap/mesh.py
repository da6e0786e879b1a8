"""The drawing's triangle mesh and its skinning: linear-blend skinning with smooth weights.

Why linear-blend skinning rather than ARAP with the joints as handles (AnimatedDrawings'
choice): the ground truth must be exact and cheap to check, and LBS is one closed form,
``v_n = sum_b w_vb T_nb v``, with the posed skeleton's bone maps ``T_nb`` (rigid, so bone
lengths stay), vectorised over all frames in one product, with no per-frame solve; and with
point handles only, ARAP leaves the turn of what lies past the last joint of a chain free
(a hand drawn past the wrist joint, the head around the neck joint), where a bone map fixes
it. The weights are smooth across each joint (a vertex blends its nearest bone with the bones
that share a joint with it, by how much nearer it is to its own), so an elbow or a knee
bends inside one drawn limb instead of breaking, and only bones joined in the skeleton blend.
"Nearest" is measured inside the drawing, along the mesh (AnimatedDrawings takes the straight
distance to the bone segments): a head with a hand drawn beside it, or a flank under an arm,
stays with its own bone instead of being torn along with the other.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from neuralpuppet.errors import InputError


#: about this many triangles over the drawing (part boundaries follow triangle edges: finer
#: triangles give smoother ones; 3000 cost about 10 % more time than 1500)
TARGET_FACES = 3000


@dataclass(frozen=True, eq=False)
class SkinnedMesh:
    """The drawing's mesh. V vertices, F faces, J joints (bones by distal joint).

    Attributes:
        vertices: (V, 2) float64 rest positions in texture pixels.
        faces: (F, 3) int64, counter-clockwise.
        face_part: (F,) int64 part of each face: the part of the bone nearest its corners on
            average, distances measured inside the drawing (:func:`bone_distances`).
        weights: (V, J) float64 skinning weights, rows sum to 1 (zero for zero-length bones).
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_part: np.ndarray
    weights: np.ndarray


def segment_distances(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P, S) distance of each point (P, 2) to each segment a (S, 2) -> b (S, 2)."""
    d = b - a  # (S, 2)
    L2 = np.maximum((d * d).sum(-1), 1e-12)
    t = np.clip(((points[:, None] - a[None]) * d[None]).sum(-1) / L2, 0.0, 1.0)  # (P, S)
    q = a[None] + t[..., None] * d[None]
    return np.linalg.norm(points[:, None] - q, axis=-1)


def bone_distances(vertices: np.ndarray, faces: np.ndarray, a: np.ndarray, b: np.ndarray, seed_px: float) -> np.ndarray:
    """Distance from every vertex to every bone *inside the drawing*: along mesh edges from the
    vertices within ``seed_px`` of the bone's segment (the 3 nearest where none is), which start
    at their straight distance to it.

    Measured through the drawing, a head is far from a hand raised beside it and a flank from
    the arm above it, though both are near in a straight line; that is what keeps them from
    following each other's bones.

    Returns:
        (V, B) float64 pixels.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    V, B = len(vertices), len(a)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(e, 1), axis=0)
    d = segment_distances(vertices, a, b)  # (V, B) straight
    rows, cols, vals = [e[:, 0]], [e[:, 1]], [np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)]
    for k in range(B):  # node V + k: the bone, joined to its seed vertices
        seeds = np.nonzero(d[:, k] <= seed_px)[0]
        if len(seeds) == 0:
            seeds = np.argsort(d[:, k])[:3]
        rows.append(np.full(len(seeds), V + k))
        cols.append(seeds)
        vals.append(d[seeds, k] + 1e-9)
    G = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(V + B, V + B)).tocsr()
    dist = dijkstra(G, directed=False, indices=np.arange(V, V + B))  # (B, V + B)
    out = dist[:, :V].T
    return np.where(np.isfinite(out), out, 1e9)


def main_piece(mask: np.ndarray, rest: np.ndarray, names, where: str) -> np.ndarray:
    """The mask's largest 8-connected piece; every joint must lie on it.

    Raises:
        InputError: a joint outside it.
    """
    from neuralpuppet.geometry.polygon import mask_pieces

    labels, sizes = mask_pieces(mask)
    piece = labels == (int(np.argmax(sizes)) + 1)
    H, W = mask.shape
    for n, (x, y) in zip(names, rest):
        c, r = min(max(int(np.floor(x)), 0), W - 1), min(max(int(np.floor(y)), 0), H - 1)
        if not piece[r, c]:
            raise InputError(f"{where}: joint {n!r} at ({x:g}, {y:g}) lies outside the mask's main piece")
    return piece


def build_mesh(mask: np.ndarray, rest: np.ndarray, parents: np.ndarray, bone_part: np.ndarray,
               edge_px: float | None = None, blend: float = 0.35, trim: np.ndarray | None = None) -> SkinnedMesh:
    """Triangulate the mask (the project's conforming Delaunay refinement) and skin it.

    Args:
        mask: (H, W) bool, one piece (the mesh covers it and one pixel more).
        rest: (J, 2) joint rest positions; parents (J,) with -1 at the root.
        bone_part: (J,) the part of each bone (by distal joint).
        edge_px: target edge length (default: about :data:`TARGET_FACES` triangles over the mask).
        blend: width of the blend at a joint, as a share of the mean bone length.
        trim: (J,) share of each bone (by distal joint) left out at its proximal end when
            measuring distances to it (default none).
    """
    from neuralpuppet.geometry.polygon import mask_to_polygon
    from neuralpuppet.geometry.triangulate import triangulate_polygon

    area = float(mask.sum())
    # the refinement's circumradius bound gives about twice the faces of equilateral tiling at h
    h = edge_px or float(np.clip(1.4 * np.sqrt(area / TARGET_FACES * 4.0 / np.sqrt(3.0)), 3.0, 32.0))
    from scipy import ndimage

    # a pixel past the mask all round: the silhouette is the drawing's alpha edge, not triangle edges
    poly = mask_to_polygon(ndimage.binary_dilation(mask, np.ones((3, 3), bool)), simplify_px=1.0)
    tri = triangulate_polygon(poly, target_edge_px=h, min_angle_deg=25.0)
    V, F = tri.vertices.astype(np.float64), tri.faces.astype(np.int64)
    J = len(parents)
    bones = np.array([j for j in range(J) if parents[j] >= 0 and np.hypot(*(rest[j] - rest[parents[j]])) > 1e-9])
    if len(bones) == 0:
        raise InputError("the skeleton has no bone of non-zero length")
    a, b = rest[parents[bones]], rest[bones]
    t0 = np.zeros(len(bones)) if trim is None else np.asarray(trim, float)[bones]
    g = bone_distances(V, F, a + t0[:, None] * (b - a), b, seed_px=0.75 * h)  # (V, B) inside the drawing
    face_part = bone_part[bones[np.argmin(g[F].mean(1), 1)]]

    # bones that share a joint position (the root and a hip drawn at one point count as one joint)
    ends = np.stack([a, b], 1)  # (B, 2, 2)
    gap = np.linalg.norm(ends[:, None, :, None] - ends[None, :, None, :], axis=-1).min((-1, -2))  # (B, B)
    adjacent = gap < 0.5
    own = np.argmin(g, 1)
    r = blend * float(np.mean(np.linalg.norm(b - a, axis=-1)))
    w = np.exp(-(((g - g[np.arange(len(V)), own][:, None]) / r) ** 2)) * adjacent[own]  # (V, B)
    w[w < 1e-4] = 0.0
    w /= w.sum(1, keepdims=True)
    weights = np.zeros((len(V), J))
    weights[:, bones] = w
    return SkinnedMesh(V, F, face_part, weights)


def skin(mesh: SkinnedMesh, bones: np.ndarray) -> np.ndarray:
    """Posed vertices: ``v_n = sum_b w_vb (A_nb [v; 1])``.

    Args:
        bones: (N, J, 2, 3) bone maps (:class:`~neuralpuppet.data.mocap.rig.Pose`).

    Returns:
        (N, V, 2) float64 texture pixels.
    """
    M = np.einsum("vb,nbij->nvij", mesh.weights, bones)  # (N, V, 2, 3)
    return np.einsum("nvij,vj->nvi", M[..., :2], mesh.vertices) + M[..., 2]
