"""The puppet's skeleton: its parts as a tree hung from the joints, and its look-alike parts.

One home for both rules (numpy only, no torch), used by the build (which joints a label map's
overlaps become, :func:`~neuralpuppet.puppet.build.kinematic_parents`), by the deformation model
(:meth:`~neuralpuppet.deform.stage.DeformationModel.kinematic_tree`), the limb search, the pose
augmentation, the joints' review and the engines' bones:

* :func:`hang_parts` is the tree rule: one tree per connected group of parts, rooted at its
  part with the most neighbours (ties: the larger part), breadth first, each part hung from a
  part one hinge nearer the root (ties: the heavier link, then the part reached first);
* :func:`kinematic_tree` is that tree over a puppet's joints (:class:`KinematicTree`);
* :func:`look_alike_pairs` are the look-alike parts: two parts drawn alike enough to be fitted
  in each other's place (gbot's legs, brawler's gloves), which the test-time fit and training
  try traded (:mod:`neuralpuppet.deform.look_alike`). A pair: two parts of about the same size
  whose rest shapes, laid on each other by their centroids (and turned by up to 45 degrees),
  overlap by at least ``min_iou`` and whose drawings have about the same colours (mean absolute
  difference of the per-channel mean and spread of the part's reference pixels at most
  ``max_colour``), neither hung below the other. Measured (IoU / colour): gbot's legs
  0.84 / 0.105 (its arms 0.64 / 0.173: not a pair), brawler's gloves 0.68 / 0.023 (a glove and
  the big foot 0.72 / 0.194: not a pair).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def hang_parts(adjacency: list[dict[int, tuple[float, object]]], sizes) -> tuple[list[int], dict, dict, list[int]]:
    """The tree rule: hang the parts from each other along their links.

    Args:
        adjacency: per part ``a``, ``{b: (weight, payload)}`` for each part ``b`` linked to it
            (``payload``: what the link from ``a`` to ``b`` carries, e.g. ``b``'s hinge vertex).
        sizes: (K,) each part's size (vertices or pixels); parts of size 0 are left out.

    Returns:
        order: the parts, each tree's root first and its parts breadth first (the main tree,
            of the part with the most links, first; within a level, in the order reached);
        parent: part -> the part it hangs from (None for a root);
        via: part -> the payload of the link it hangs by;
        roots: the roots, in ``order``.
    """
    K = len(sizes)
    ranked = sorted(range(K), key=lambda k: (-len(adjacency[k]), -sizes[k]))
    parent: dict[int, int | None] = {}
    via: dict[int, object] = {}
    order: list[int] = []
    roots: list[int] = []
    for r in ranked:  # the main tree, then one tree per part no link reaches
        if r in parent or sizes[r] == 0:
            continue
        roots.append(r)
        parent[r] = None
        order.append(r)
        level = [r]
        while level:
            reached: dict[int, tuple[float, int, object]] = {}  # child -> (weight, parent, payload), in reach order
            for u in level:
                for v in sorted(adjacency[u]):
                    if v in parent:
                        continue
                    w, payload = adjacency[u][v]
                    if v not in reached or w > reached[v][0]:
                        reached[v] = (w, u, payload)
            for v, (_, u, payload) in reached.items():
                parent[v], via[v] = u, payload
            order.extend(reached)
            level = list(reached)
    return order, parent, via, roots


@dataclass(frozen=True)
class KinematicTree:
    """The parts as a tree hung from the joints.

    Attributes:
        root: index of the root part (most joints; ties broken by vertex count).
        order: (K,) every part index: each tree root first and its parts breadth first, the
            main tree (``root``'s) first.
        parent: dict part -> parent part (None for a root).
        pivot: dict part -> vertex index of its hinge with its parent (a vertex of the part).
        moves: dict part -> (V,) bool, the vertices of the part and of every part below it.
        roots: the roots, ``root`` first, then the free parts (parts no joint reaches from
            ``root``, larger first), each with its own tree.
    """

    root: int
    order: tuple[int, ...]
    parent: dict
    pivot: dict
    moves: dict
    roots: tuple[int, ...] = ()

    @property
    def limbs(self) -> tuple[int, ...]:
        """The parts with a parent (hinged), in ``order``."""
        return tuple(k for k in self.order if self.parent.get(k) is not None)

    @property
    def free(self) -> tuple[int, ...]:
        """The roots other than ``root``: parts that float free of the main tree."""
        return tuple(self.roots[1:])


def kinematic_tree(puppet, joints: np.ndarray | None = None) -> KinematicTree:
    """The tree of parts (:func:`hang_parts`) over the puppet's joints (pairs of vertices of two
    parts); each part's size is its vertex count, and a part hangs by the first joint listed.

    ``joints``: (J, 2) the joints to use instead of the puppet's (a run that released some,
    :mod:`neuralpuppet.deform.joints`)."""
    part = np.asarray(puppet.vertex_part)
    K = len(puppet.part_names)
    adj: list[dict[int, tuple[float, int]]] = [{} for _ in range(K)]  # a -> {b: (0, vertex of b at the hinge a-b)}
    for p, q in np.asarray(puppet.joints if joints is None else joints).reshape(-1, 2):
        a, b = int(part[p]), int(part[q])
        adj[a].setdefault(b, (0.0, int(q)))
        adj[b].setdefault(a, (0.0, int(p)))
    order, parent, pivot, roots = hang_parts(adj, np.bincount(part, minlength=K))
    children = {k: [c for c in order if parent.get(c) == k] for k in order}

    def below(k: int) -> list[int]:
        out = [k]
        for c in children[k]:
            out += below(c)
        return out

    moves = {k: np.isin(part, below(k)) for k in order}
    return KinematicTree(roots[0], tuple(order), parent, pivot, moves, tuple(roots))


#: the side, in pixels, at which the parts' rest shapes are compared
COMPARE_SIDE = 128
#: turns tried when laying one part's rest shape on another's, degrees: drawings turned more
#: than the trade's angle grid (:data:`~neuralpuppet.deform.look_alike.TRADE_ANGLES`) from each
#: other are not taken for look-alikes
ALIGN_ANGLES = tuple(float(a) for a in np.arange(-45.0, 45.1, 5.0))


def _fill_part(puppet, face_part: np.ndarray, k: int, scale: float, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: part ``k``'s rest triangles, scaled by ``scale``, filled (1/4 px precision)."""
    import cv2

    m = np.zeros(shape, np.uint8)
    tri = np.asarray(puppet.vertices)[np.asarray(puppet.faces)[face_part == k]] * scale  # (T, 3, 2)
    cv2.fillPoly(m, [np.round(t * 4).astype(np.int32) for t in tri], 1, shift=2)  # 2 fraction bits
    return m.astype(bool)


def _part_masks(puppet, side: int = COMPARE_SIDE) -> list[np.ndarray]:
    """Each part's rest triangles filled at ``side`` pixels for the reference's longer side."""
    W, H = puppet.image_size
    s = side / max(W, H)
    shape = (int(np.ceil(H * s)) + 1, int(np.ceil(W * s)) + 1)
    face_part = np.asarray(puppet.face_part)
    return [_fill_part(puppet, face_part, k, s, shape) for k in range(len(puppet.part_names))]


def _aligned_iou(a: np.ndarray, b: np.ndarray, angles=ALIGN_ANGLES) -> tuple[float, float]:
    """Best IoU of mask ``a`` turned about its centroid by one of ``angles`` (degrees, the
    canvas's sense: x right, y down) and moved onto ``b``'s centroid; and that angle."""
    pa = np.argwhere(a)[:, ::-1].astype(np.float64)  # (n, 2) x, y
    pb = np.argwhere(b)[:, ::-1]
    if len(pa) == 0 or len(pb) == 0:
        return 0.0, 0.0
    ca, cb = pa.mean(0), pb.mean(0)
    best, best_angle = 0.0, 0.0
    for ang in angles:
        t = np.deg2rad(ang)
        q = (pa - ca) @ np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]]) + cb
        q = np.unique(np.round(q).astype(np.int64), axis=0)
        ok = (q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] < b.shape[1]) & (q[:, 1] < b.shape[0])
        inter = int(b[q[ok, 1], q[ok, 0]].sum())
        iou = inter / (len(q) + len(pb) - inter)
        if iou > best + 1e-9:
            best, best_angle = iou, float(ang)
    return best, best_angle


def _colour_signature(puppet, k: int, face_part: np.ndarray) -> np.ndarray | None:
    """(6,) mean and spread of part ``k``'s opaque reference pixels (RGB in [0, 1])."""
    ref = np.asarray(puppet.reference)
    sel = _fill_part(puppet, face_part, k, 1.0, ref.shape[:2]) & (ref[..., 3] > 127)
    if not sel.any():
        return None
    px = ref[sel, :3].astype(np.float64) / 255.0
    return np.concatenate([px.mean(0), px.std(0)])


def look_alike_pairs(puppet, tree: KinematicTree | None = None, min_iou: float = 0.65, max_colour: float = 0.15,
                     min_area_ratio: float = 0.6) -> list[tuple[int, int, float]]:
    """Pairs of parts drawn alike enough to be fitted in each other's place (the module doc).

    With ``tree``, a part and a part hung below it (an upper arm and its forearm, the torso
    and the head) are never a pair: they cannot trade places along their chain.

    Returns:
        ``(a, b, turn)`` with a < b: ``turn`` (radians) lays ``a``'s rest drawing best on ``b``'s.
    """
    masks = _part_masks(puppet)
    face_part = np.asarray(puppet.face_part)
    areas = [int(m.sum()) for m in masks]
    colours: dict[int, np.ndarray | None] = {}
    vpart = np.asarray(puppet.vertex_part)
    pairs = []
    for a in range(len(masks)):
        for b in range(a + 1, len(masks)):
            if tree is not None and (tree.moves[a][vpart == b].any() or tree.moves[b][vpart == a].any()):
                continue
            if min(areas[a], areas[b]) < min_area_ratio * max(areas[a], areas[b], 1):
                continue
            iou, turn = _aligned_iou(masks[a], masks[b])
            if iou < min_iou:
                continue
            for k in (a, b):
                if k not in colours:
                    colours[k] = _colour_signature(puppet, k, face_part)
            if colours[a] is None or colours[b] is None:
                continue
            if float(np.abs(colours[a] - colours[b]).mean()) <= max_colour:
                pairs.append((a, b, float(np.deg2rad(turn))))
    return pairs
