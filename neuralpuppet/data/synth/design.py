"""The creature's design: its skeleton back to front, joint limits, rest geometry in units of
the canvas side, keypoints and palettes (see :mod:`neuralpuppet.data.synth`).
"""

from __future__ import annotations





SUPERSAMPLE = 4

# (name, parent), back to front. "_l" / "_r" mean the image's left / right.
SKELETON: tuple[tuple[str, str | None], ...] = (
    ("tail", "torso"),
    ("arm_l_upper", "torso"),
    ("arm_l_lower", "arm_l_upper"),
    ("leg_l", "torso"),
    ("leg_r", "torso"),
    ("torso", None),
    ("ear_l", "head"),
    ("ear_r", "head"),
    ("head", "torso"),
    ("arm_r_upper", "torso"),
    ("arm_r_lower", "arm_r_upper"),
)
PART_NAMES = tuple(n for n, _ in SKELETON)
_IDX = {n: i for i, n in enumerate(PART_NAMES)}

# joint limits in degrees, relative to the rest pose; positive turns clockwise on screen (y down)
JOINT_LIMITS: dict[str, tuple[float, float]] = {
    "tail": (-35, 35),
    "arm_l_upper": (-40, 135),
    "arm_l_lower": (-30, 110),
    "arm_r_upper": (-135, 40),
    "arm_r_lower": (-110, 30),
    "leg_l": (-35, 35),
    "leg_r": (-35, 35),
    "head": (-25, 25),
    "ear_l": (-20, 20),
    "ear_r": (-20, 20),
}

# ---- rest geometry, in units of the canvas side (x right, y down) ---------------------------
TORSO_C, TORSO_AX = (0.5, 0.575), (0.14, 0.165)
HEAD_C, HEAD_AX = (0.5, 0.31), (0.15, 0.13)
SHOULDER_L, ELBOW_L, WRIST_L = (0.405, 0.48), (0.30, 0.60), (0.255, 0.71)
HIP_L, ANKLE_L = (0.445, 0.68), (0.435, 0.84)
TAIL = ((0.60, 0.60), (0.65, 0.70), (0.68, 0.80), (0.78, 0.85), (0.86, 0.80))  # between leg and arm
EAR_L = ((0.375, 0.245), (0.35, 0.095), (0.47, 0.19))
ARM_W, FOREARM_W, LEG_W, TAIL_W = 0.065, 0.058, 0.08, 0.05


def _mirror(p):
    return (1.0 - p[0], p[1])


# keypoints: name -> (part, rest position in canvas units); hinges are added from the overlaps
_KEYPOINTS: tuple[tuple[str, str, tuple[float, float]], ...] = (
    ("head_top", "head", (HEAD_C[0], HEAD_C[1] - HEAD_AX[1])),
    ("eye_l", "head", (0.445, 0.30)),
    ("eye_r", "head", (0.555, 0.30)),
    ("ear_l_tip", "ear_l", EAR_L[1]),
    ("ear_r_tip", "ear_r", _mirror(EAR_L[1])),
    ("belly", "torso", (TORSO_C[0], TORSO_C[1] + 0.03)),
    ("hand_l", "arm_l_lower", (WRIST_L[0] - 0.005, WRIST_L[1] + 0.02)),
    ("hand_r", "arm_r_lower", _mirror((WRIST_L[0] - 0.005, WRIST_L[1] + 0.02))),
    ("foot_l", "leg_l", (ANKLE_L[0] - 0.02, ANKLE_L[1] + 0.035)),
    ("foot_r", "leg_r", _mirror((ANKLE_L[0] - 0.02, ANKLE_L[1] + 0.035))),
    ("tail_tip", "tail", TAIL[-1]),
)
# hinge keypoints (on the child part): child part -> keypoint name
_HINGE_KEYPOINTS = {"head": "neck", "arm_l_upper": "shoulder_l", "arm_r_upper": "shoulder_r",
                    "arm_l_lower": "elbow_l", "arm_r_lower": "elbow_r", "leg_l": "hip_l",
                    "leg_r": "hip_r", "tail": "tail_base"}

_PALETTES = (  # body, accent, trousers
    ((242, 140, 40), (60, 150, 200), (70, 90, 160)),
    ((70, 170, 160), (240, 110, 90), (90, 70, 130)),
    ((150, 100, 200), (250, 200, 60), (60, 120, 90)),
    ((120, 190, 80), (230, 90, 120), (150, 80, 50)),
    ((220, 80, 80), (70, 160, 220), (60, 60, 90)),
    ((80, 130, 220), (250, 160, 50), (180, 60, 70)),
)
OUTLINE = (32, 26, 40)
GLOVE = (250, 205, 60)
BOOT = (90, 55, 40)
CHEEK = (245, 130, 140)
EAR_INNER = (245, 160, 170)
