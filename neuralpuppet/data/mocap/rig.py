"""The character's 2D skeleton posed by a retargeted clip, and its body parts.

Bones are named by their distal joint (as AnimatedDrawings' configs name them). A bone
whose joint the clip drives (``char_joint_bvh_joints_mapping``) turns to the clip's projected
direction and keeps its drawn length; any other bone turns with the bone above it (a
shoulder with the torso, a hip with the root). The root moves by the clip's root motion.

Posing is a chain of rigid 2D maps, one per bone: ``T_j(x) = R(rho_j) (x - rest_p) + pose_p``
with p the bone's proximal joint, so each bone's two joints land exactly where the posed
skeleton has them and every bone length is kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from neuralpuppet.data.mocap.config import Character, RetargetConfig
from neuralpuppet.errors import InputError

#: part names for AnimatedDrawings' joint names: a bone is named by its distal joint
_FRIENDLY = {"torso": "torso", "neck": "head"}
_SUFFIXES = (("_elbow", "_upper_arm"), ("_hand", "_lower_arm"), ("_knee", "_upper_leg"), ("_foot", "_lower_leg"))


def topological_order(parents: np.ndarray) -> list[int]:
    """Joints with every parent before its children."""
    order, placed = [], set()
    while len(order) < len(parents):
        for j, p in enumerate(parents):
            if j not in placed and (p < 0 or p in placed):
                order.append(j)
                placed.add(j)
    return order


def check_character_names(char: Character, config: RetargetConfig) -> None:
    """Every character joint the retarget config names is in the skeleton.

    Raises:
        InputError: naming the joint and the field.
    """
    for name, field in config.char_joints():
        if name not in char.joint_names:
            raise InputError(f"{config.path}: {field} names character joint {name!r}, which "
                             f"{char.folder / 'char_cfg.yaml'} lacks (its joints: {', '.join(char.joint_names)})")
    for name in config.mapping:
        if char.parents[char.index(name)] < 0:
            raise InputError(f"{config.path}: char_joint_bvh_joints_mapping maps the root {name!r}, which ends no bone")


def driven_joints(char: Character, config: RetargetConfig) -> tuple[str, ...]:
    """The mapped character joints that the runtime checks keep, in skeleton order.

    ``("above", target, j1, j2)`` drops ``target`` when the drawn target is not above (to the
    left of, in image axes with y up) the line from j1 to j2, as AnimatedDrawings does for
    "tadpole" figures whose head is drawn below the shoulders.
    """
    keep = set(config.mapping)
    for _, target, j1, j2 in config.runtime_checks:
        a, b, t = (char.rest[char.index(n)] * np.array([1.0, -1.0]) for n in (j1, j2, target))
        test, vec = b - a, t - a
        angle = math.atan2(test[1], test[0])
        if math.sin(-angle) * vec[0] + math.cos(-angle) * vec[1] < 0:
            keep.discard(target)
    return tuple(n for n in char.joint_names if n in keep)


@dataclass(frozen=True, eq=False)
class Pose:
    """The posed skeleton. N frames, J joints (the character's order).

    Attributes:
        joints: (N, J, 2) float64 joint positions in texture pixels.
        rotation: (N, J) float64 radians, the turn of the bone ending at each joint (0 at the root).
        bones: (N, J, 2, 3) float64 rigid map of each bone (by distal joint; the root's is its
            translation): rest texture pixels -> posed texture pixels.
    """

    joints: np.ndarray
    rotation: np.ndarray
    bones: np.ndarray


def pose_skeleton(char: Character, mapped: tuple[str, ...], directions: np.ndarray, root_offset: np.ndarray) -> Pose:
    """Pose the character's skeleton.

    Args:
        char: the character.
        mapped: (M,) driven joint names.
        directions: (N, M, 2) unit image directions of the bones ending at ``mapped`` (NaN:
            keep the bone turned with its parent).
        root_offset: (N, 2) the root's motion in texture pixels.
    """
    N, J = len(root_offset), len(char.joint_names)
    col = {n: k for k, n in enumerate(mapped)}
    P = np.zeros((N, J, 2))
    rho = np.zeros((N, J))
    for j in topological_order(char.parents):
        p = char.parents[j]
        if p < 0:
            P[:, j] = char.rest[j] + root_offset
            continue
        bone = char.rest[j] - char.rest[p]
        rho[:, j] = rho[:, p]
        name = char.joint_names[j]
        if name in col and np.hypot(*bone) > 1e-9:
            d = directions[:, col[name]]
            ok = np.isfinite(d).all(-1)
            turn = np.arctan2(d[:, 1], d[:, 0]) - math.atan2(bone[1], bone[0])
            rho[:, j] = np.where(ok, turn, rho[:, p])
        c, s = np.cos(rho[:, j]), np.sin(rho[:, j])
        P[:, j] = P[:, p] + np.stack([c * bone[0] - s * bone[1], s * bone[0] + c * bone[1]], -1)
    A = np.zeros((N, J, 2, 3))
    for j in range(J):
        p = int(char.parents[j]) if char.parents[j] >= 0 else j  # the root's map: its translation
        c, s = np.cos(rho[:, j]), np.sin(rho[:, j])
        A[:, j, 0, 0], A[:, j, 0, 1], A[:, j, 1, 0], A[:, j, 1, 1] = c, -s, s, c
        A[:, j, :, 2] = P[:, p] - np.einsum("nij,j->ni", A[:, j, :, :2], char.rest[p])
    return Pose(P, rho, A)


@dataclass(frozen=True)
class Parts:
    """Body parts from the skeleton. K parts, J joints, G body-part (depth) groups.

    Attributes:
        names: (K,) part names, in label order (label k + 1 is part k).
        bone_part: (J,) int64 part of the bone ending at each joint, -1 for the root.
        part_group: (K,) int64 the depth group of each part.
        group_rank: (K,) int64 order of the part inside its group (later = in front).
    """

    names: tuple[str, ...]
    bone_part: np.ndarray
    part_group: np.ndarray
    group_rank: np.ndarray

    def layers(self, group_order: np.ndarray) -> np.ndarray:
        """(K,) int64 draw layer of each part (higher = in front) given the groups' ranks back
        to front ``group_order`` (G,)."""
        return np.asarray(group_order)[self.part_group] * (len(self.names) + 1) + self.group_rank


def part_name(joint: str) -> str:
    """The part name of the bone ending at ``joint``: torso, head, left_upper_arm, ..."""
    if joint in _FRIENDLY:
        return _FRIENDLY[joint]
    for old, new in _SUFFIXES:
        if joint.endswith(old):
            return joint[: -len(old)] + new
    return joint


def body_parts(char: Character, config: RetargetConfig, driven: tuple[str, ...]) -> Parts:
    """Split the skeleton's bones into parts: each driven bone (of length > 0) starts a part;
    any other bone joins the nearest driven bone above it in its own depth group, or else the
    group's driven bone nearest the root. A bone no group lists belongs to its parent bone's
    group (the first group for a bone from the root).
    """
    J = len(char.joint_names)
    order = topological_order(char.parents)
    group = np.full(J, -1, np.int64)
    for gi, g in enumerate(config.depth_groups):
        for n in g.char_joints:
            if group[char.index(n)] < 0:
                group[char.index(n)] = gi
    for j in order:
        if char.parents[j] >= 0 and group[j] < 0:
            p = char.parents[j]
            group[j] = group[p] if char.parents[p] >= 0 and group[p] >= 0 else 0
    depth = np.zeros(J, np.int64)
    for j in order:
        if char.parents[j] >= 0:
            depth[j] = depth[char.parents[j]] + 1
    length = np.array([np.hypot(*(char.rest[j] - char.rest[char.parents[j]])) if char.parents[j] >= 0 else 0.0
                       for j in range(J)])
    starts = [j for j in range(J) if char.parents[j] >= 0 and char.joint_names[j] in driven and length[j] > 1e-9]
    owner = np.full(J, -1, np.int64)
    for j in range(J):
        if char.parents[j] < 0:
            continue
        k = j
        while k >= 0 and char.parents[k] >= 0 and group[k] == group[j]:
            if k in starts:
                owner[j] = k
                break
            k = char.parents[k]
        if owner[j] < 0:
            same = [s for s in starts if group[s] == group[j]]
            owner[j] = min(same, key=lambda s: (depth[s], s)) if same else -2 - group[j]  # a group with no driven bone
    keys = sorted({int(o) for o in owner if o != -1},
                  key=lambda o: (group[o] if o >= 0 else -2 - o, depth[o] if o >= 0 else -1, o))
    names, part_group = [], []
    for o in keys:
        if o >= 0:
            name, g = part_name(char.joint_names[o]), group[o]
        else:
            g = -2 - o
            name = f"group{g}_{config.depth_groups[g].char_joints[0]}"
        while name in names:
            name += "_"
        names.append(name)
        part_group.append(g)
    kidx = {o: k for k, o in enumerate(keys)}
    bone_part = np.array([kidx[int(o)] if o != -1 else -1 for o in owner], np.int64)
    part_group = np.asarray(part_group, np.int64)
    rank = np.zeros(len(keys), np.int64)
    for g in np.unique(part_group):
        ks = np.nonzero(part_group == g)[0]
        rank[ks] = np.arange(len(ks))
    return Parts(tuple(names), bone_part, part_group, rank)
