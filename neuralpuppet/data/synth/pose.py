"""Poses of the creature: walk, wave and random poses within joint limits, the effects that
change per frame, and the per-part affine maps ``A[n, k]`` they compose to.
"""

from __future__ import annotations

from typing import TYPE_CHECKING


import numpy as np

from neuralpuppet.data.synth.design import HEAD_C, JOINT_LIMITS, PART_NAMES, SKELETON, _IDX

if TYPE_CHECKING:
    from neuralpuppet.data.synth import SynthConfig



# ---------------------------------------------------------------------------------------------
# poses
# ---------------------------------------------------------------------------------------------
def _rot(deg: float, about) -> np.ndarray:
    t = np.deg2rad(deg)
    c, s = np.cos(t), np.sin(t)
    x, y = about
    return np.array([[c, -s, x - c * x + s * y], [s, c, y - s * x - c * y], [0, 0, 1.0]])


def _scale(sx: float, sy: float, about) -> np.ndarray:
    x, y = about
    return np.array([[sx, 0, x - sx * x], [0, sy, y - sy * y], [0, 0, 1.0]])


def _translate(dx: float, dy: float) -> np.ndarray:
    return np.array([[1, 0, dx], [0, 1, dy], [0, 0, 1.0]])


def _pose_effects(cfg: SynthConfig, poses, outline_scale, faces, squash, light):
    """Effect settings as functions of the pose (see ``SynthConfig.effects_follow_pose``)."""
    ang = {k: np.array([p[k] for p in poses], np.float64) for k in ("arm_r_upper", "arm_l_upper", "leg_l", "head", "tail")}
    outline_scale, faces, squash, light = outline_scale.copy(), list(faces), squash.copy(), light.copy()
    if "outline" in cfg.effects:
        outline_scale = np.where(ang["arm_l_upper"] < 20, 0.5, np.where(ang["arm_l_upper"] < 70, 1.0, 1.6))
    if "redraw" in cfg.effects:
        faces = ["shut" if h < -8 else "surprised" if h > 10 else "open" for h in ang["head"]]
    if "squash" in cfg.effects:
        squash = 1.0 - 0.2 * np.clip(np.abs(ang["head"]) / 25.0, 0.0, 1.0)
    light[:, 0] = np.pi / 2 + np.deg2rad(2.0 * ang["arm_r_upper"])  # direction
    light[:, 1] = 0.25  # strength
    light[:, 2] = 0.97 + 0.1 * np.sin(np.deg2rad(3.0 * ang["leg_l"]))  # brightness
    light[:, 3] = 0.05 * np.sin(np.deg2rad(3.0 * ang["tail"]))  # warm / cool tint
    return outline_scale, faces, squash, light


def _poses(cfg: SynthConfig, rng: np.random.Generator) -> tuple[list[dict[str, float]], list[str]]:
    """Per frame: joint angles (degrees) per part, and the motion's name."""
    N = int(cfg.frames)
    n_cyc = int(round(cfg.cyclic_fraction * N))
    n_walk = int(round(n_cyc * 2 / 3)) if n_cyc > 1 else n_cyc
    poses, motions = [], []
    P = float(cfg.period)
    # random phases come from their own generator, so the rest of the character is unchanged
    phase = (np.random.default_rng([int(cfg.seed), 7]).uniform(0, P, N) if cfg.random_phases
             else np.arange(N, dtype=np.float64))
    for n in range(N):
        a = {k: 0.0 for k in JOINT_LIMITS}
        if n < n_walk:
            ph = 2 * np.pi * phase[n] / P
            s = np.sin(ph)
            a.update(leg_l=28 * s, leg_r=-28 * s, arm_l_upper=-30 * s, arm_r_upper=-30 * s,
                     arm_l_lower=25 + 15 * s, arm_r_lower=-25 + 15 * s, head=4 * np.sin(2 * ph),
                     tail=25 * np.sin(ph + 1.0), ear_l=8 * np.sin(2 * ph), ear_r=-8 * np.sin(2 * ph))
            motions.append("walk")
        elif n < n_cyc:
            ph = 2 * np.pi * (phase[n] - (0 if cfg.random_phases else n_walk)) / P
            a.update(arm_r_upper=-120 + 8 * np.sin(ph), arm_r_lower=-45 + 40 * np.sin(2 * ph),
                     arm_l_upper=10, arm_l_lower=20, head=-8 + 6 * np.sin(ph), tail=15 * np.sin(ph),
                     ear_l=10 * np.sin(2 * ph), ear_r=10 * np.sin(2 * ph))
            motions.append("wave")
        else:
            for k, (lo, hi) in JOINT_LIMITS.items():
                a[k] = float(rng.uniform(lo, hi))
            motions.append("random")
        poses.append(a)
    return poses, motions


def _compose_affines(hinges: np.ndarray, poses, globals_, squash, size: int) -> np.ndarray:
    """(N, K, 2, 3) affine matrices from joint angles, hierarchically."""
    N, K = len(poses), len(PART_NAMES)
    out = np.zeros((N, K, 2, 3))
    parent = [(_IDX[p] if p else -1) for _, p in SKELETON]
    order = _topological_order(parent)
    for n in range(N):
        full = [None] * K
        for k in order:
            name = PART_NAMES[k]
            if parent[k] < 0:
                dx, dy, rot, sc = globals_[n]
                c = hinges[k]
                m = _translate(dx, dy) @ _rot(rot, c) @ _scale(sc, sc, c)
            else:
                m = full[parent[k]] @ _rot(poses[n][name], hinges[k])
                if name == "head" and squash[n] != 1.0:
                    m = m @ _scale(squash[n], 1.0, np.asarray(HEAD_C) * size)
            full[k] = m
        out[n] = np.stack([f[:2] for f in full])
    return out


def _topological_order(parent: list[int]) -> list[int]:
    order, seen = [], set()

    def visit(k):
        if k in seen:
            return
        if parent[k] >= 0:
            visit(parent[k])
        seen.add(k)
        order.append(k)

    for k in range(len(parent)):
        visit(k)
    return order
