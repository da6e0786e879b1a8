"""``neuralpuppet synth --drawing``: a drawing moved by motion capture, with exact ground truth
(issue 35, section 1).

Grouped as the house style asks: smoke, bad input (one line each), feature. The exact ground
truth is checked against independent computations written here: a BVH parser and forward
kinematics by hand (loops over 3 x 3 matrices), the retargeting of one frame at a time, the
barycentric transport of frame pixels back to the drawing, and the frame's colours there.
Most tests use a small synthetic character and clip written into a temporary folder (a
3-armed, 1-legged figure among them); the shared AnimatedDrawings data is used where present.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from neuralpuppet.cli import main

AD = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "animated-drawings"


def needs_ad():
    if not AD.is_dir():
        pytest.skip(f"{AD}: the shared datasets are not beside the repository")


# ---------------------------------------------------------------------------------------------
# a synthetic character and clip
# ---------------------------------------------------------------------------------------------
def _stroke(mask, a, b, r):
    H, W = mask.shape
    yy, xx = np.mgrid[0:H, 0:W] + 0.5
    p = np.stack([xx, yy], -1)
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    t = np.clip(((p - a) * d).sum(-1) / max((d * d).sum(), 1e-9), 0, 1)
    mask |= np.linalg.norm(p - (a + t[..., None] * d), axis=-1) <= r


#: joints of the synthetic figures: name -> (x, y, parent)
BASE = {"root": (60, 90, None), "hip": (60, 90, "root"), "torso": (60, 55, "hip"), "neck": (60, 28, "torso"),
        "left_shoulder": (72, 58, "torso"), "left_elbow": (90, 66, "left_shoulder"), "left_hand": (106, 76, "left_elbow"),
        "right_shoulder": (48, 58, "torso"), "right_elbow": (30, 66, "right_shoulder"),
        "right_hand": (14, 76, "right_elbow"),
        "left_hip": (68, 92, "root"), "left_knee": (72, 118, "left_hip"), "left_foot": (74, 142, "left_knee"),
        "right_hip": (52, 92, "root"), "right_knee": (48, 118, "right_hip"), "right_foot": (46, 142, "right_knee")}


def write_character(folder: Path, joints: dict, size=(120, 156), seed=0, cfg_joints: dict | None = None) -> Path:
    """A character folder: thick strokes along the bones, a head disc, a noisy colourful texture
    (``cfg_joints``: the skeleton its char_cfg.yaml gives, default ``joints``)."""
    folder.mkdir(parents=True, exist_ok=True)
    W, H = size
    mask = np.zeros((H, W), bool)
    for n, (x, y, p) in joints.items():
        if p is not None:
            _stroke(mask, joints[p][:2], (x, y), 6.0 if "torso" not in n else 12.0)
    _stroke(mask, joints["neck"][:2], joints["neck"][:2], 13.0)
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    tex = np.stack([(xx * 2) % 256, (yy * 2) % 256, (xx + yy) % 256, np.full_like(xx, 255)], -1).astype(np.uint8)
    tex[..., :3] = np.clip(tex[..., :3].astype(int) + rng.integers(-20, 20, (H, W, 3)), 0, 255)
    Image.fromarray(tex).save(folder / "texture.png")
    Image.fromarray(mask.astype(np.uint8) * 255).save(folder / "mask.png")
    skel = "\n".join(f"- loc:\n  - {x}\n  - {y}\n  name: {n}\n  parent: {p if p else 'null'}"
                     for n, (x, y, p) in (cfg_joints or joints).items())
    (folder / "char_cfg.yaml").write_text(f"height: {H}\nskeleton:\n{skel}\nwidth: {W}\n")
    return folder


#: the synthetic BVH skeleton: name -> (parent, offset); Y up, facing +Z, left = +X
BVH_JOINTS = {"Hips": (None, (0, 0, 0)), "Spine": ("Hips", (0, 10, 0)), "Neck": ("Spine", (0, 12, 0)),
              "Head": ("Neck", (0, 6, 0)),
              "LeftArm": ("Spine", (6, 10, 0)), "LeftForeArm": ("LeftArm", (10, 0, 0)),
              "LeftHand": ("LeftForeArm", (9, 0, 0)),
              "RightArm": ("Spine", (-6, 10, 0)), "RightForeArm": ("RightArm", (-10, 0, 0)),
              "RightHand": ("RightForeArm", (-9, 0, 0)),
              "LeftUpLeg": ("Hips", (4, -2, 0)), "LeftLeg": ("LeftUpLeg", (0, -16, 0)),
              "LeftFoot": ("LeftLeg", (0, -15, 0)),
              "RightUpLeg": ("Hips", (-4, -2, 0)), "RightLeg": ("RightUpLeg", (0, -16, 0)),
              "RightFoot": ("RightLeg", (0, -15, 0))}


def write_bvh(path: Path, frames: int = 9, seed: int = 1) -> Path:
    """A small clip: the root walks along x and turns, every joint swings (ZXY channels)."""
    rng = np.random.default_rng(seed)
    kids = {n: [c for c, (p, _) in BVH_JOINTS.items() if p == n] for n in BVH_JOINTS}
    lines = ["HIERARCHY"]

    def emit(n, depth):
        pad = "  " * depth
        p, off = BVH_JOINTS[n]
        lines.append(f"{pad}{'ROOT' if p is None else 'JOINT'} {n}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {off[0]:.4f} {off[1]:.4f} {off[2]:.4f}")
        ch = "Xposition Yposition Zposition " if p is None else ""
        lines.append(f"{pad}  CHANNELS {6 if p is None else 3} {ch}Zrotation Xrotation Yrotation")
        for c in kids[n]:
            emit(c, depth + 1)
        if not kids[n]:
            lines.extend([f"{pad}  End Site", pad + "  {", f"{pad}    OFFSET 0 3 0", pad + "  }"])
        lines.append(pad + "}")

    emit("Hips", 0)
    lines += ["MOTION", f"Frames: {frames}", "Frame Time: 0.0333333"]
    amp = rng.uniform(-50, 50, (len(BVH_JOINTS), 3))
    for f in range(frames):
        t = f / max(frames - 1, 1)
        vals = [3.0 * f, 36.0 + math.sin(3 * t), 1.5 * f]
        for k, n in enumerate(BVH_JOINTS):
            r = amp[k] * math.sin(2 * math.pi * t + k)
            if n == "Hips":
                r = np.array([5 * math.sin(6 * t), 0.0, 40.0 * t])  # a turn about y
            vals += [float(r[0]), float(r[1]), float(r[2])]
        lines.append(" ".join(f"{v:.5f}" for v in vals))
    path.write_text("\n".join(lines) + "\n")
    return path


def write_configs(folder: Path, arms: tuple[str, ...] = ("left", "right"), legs: tuple[str, ...] = ("left", "right"),
                  methods=("pca", "pca", "frontal")) -> tuple[Path, Path]:
    """A retarget config (AnimatedDrawings' layout, its ``!!python/tuple`` tags included) and a
    motion config for the synthetic clip. An arm or leg named other than left/right is driven
    by the left one's BVH joints."""
    side = lambda s: "Left" if s not in ("left", "right") else s.capitalize()  # noqa: E731
    groups = [{"bvh_depth_drivers": ["Hips"],
               "char_joints": [f"{s}_shoulder" for s in arms] + [f"{s}_hip" for s in legs] + ["hip", "torso", "neck"]}]
    groups += [{"bvh_depth_drivers": [f"{side(s)}Hand"], "char_joints": [f"{s}_elbow", f"{s}_hand"]} for s in arms]
    groups += [{"bvh_depth_drivers": [f"{side(s)}Foot"], "char_joints": [f"{s}_knee", f"{s}_foot"]} for s in legs]
    mapping = {"torso": ["Hips", "Spine"], "neck": ["Hips", "Neck"]}
    for s in arms:
        mapping[f"{s}_elbow"] = [f"{side(s)}Arm", f"{side(s)}ForeArm"]
        mapping[f"{s}_hand"] = [f"{side(s)}ForeArm", f"{side(s)}Hand"]
    for s in legs:
        mapping[f"{s}_knee"] = [f"{side(s)}UpLeg", f"{side(s)}Leg"]
        mapping[f"{s}_foot"] = [f"{side(s)}Leg", f"{side(s)}Foot"]
    doc = {
        "char_starting_location": [0.0, 0.0, -0.5],
        "bvh_projection_bodypart_groups": [
            {"bvh_joint_names": ["LeftArm", "LeftForeArm", "LeftHand", "RightArm", "RightForeArm", "RightHand"],
             "method": methods[0], "name": "Upper Limbs"},
            {"bvh_joint_names": ["LeftUpLeg", "LeftLeg", "LeftFoot", "RightUpLeg", "RightLeg", "RightFoot"],
             "method": methods[1], "name": "Lower Limbs"},
            {"bvh_joint_names": ["Hips", "Spine", "Neck", "Head"], "method": methods[2], "name": "Trunk"}],
        "char_bodypart_groups": groups,
        "char_bvh_root_offset": {"bvh_projection_bodypart_group_for_offset": "Lower Limbs",
                                 "bvh_joints": [[f"{side(s)}Foot", f"{side(s)}Leg", f"{side(s)}UpLeg"] for s in legs],
                                 "char_joints": [[f"{s}_foot", f"{s}_knee", f"{s}_hip"] for s in legs]},
        "char_runtime_checks": [["above", "neck", f"{arms[-1]}_shoulder", f"{arms[0]}_shoulder"]],
    }
    text = json.dumps(doc, indent=1)  # JSON is YAML; the mapping in AnimatedDrawings' tuple form:
    text = text[:-2] + ',\n "char_joint_bvh_joints_mapping": {' + ", ".join(
        f'"{k}": !!python/tuple [{v[0]}, {v[1]}]' for k, v in mapping.items()) + "}\n}\n"
    (folder / "retarget.yaml").write_text(text)
    (folder / "motion.yaml").write_text("filepath: clip.bvh\nstart_frame_idx: 1\nend_frame_idx: 9\n"
                                        "groundplane_joint: LeftFoot\nforward_perp_joint_vectors:\n"
                                        "  - - LeftArm\n    - RightArm\n  - - LeftUpLeg\n    - RightUpLeg\n"
                                        "scale: 0.025\nup: +y\n")
    return folder / "retarget.yaml", folder / "motion.yaml"


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    """A synthetic character moved by the synthetic clip, every frame of the range (no --frames)."""
    root = tmp_path_factory.mktemp("mocap")
    char = write_character(root / "char", BASE)
    bvh = write_bvh(root / "clip.bvh")
    rcfg, mcfg = write_configs(root)
    out = root / "out"
    argv = ["synth", "--drawing", str(char), "--bvh", str(bvh), "--retarget", str(rcfg), "--motion", str(mcfg),
            "--max-size", "1024", "--out", str(out)]
    assert main(argv) == 0
    return {"root": root, "char": char, "bvh": bvh, "retarget": rcfg, "motion": mcfg, "out": out, "argv": argv,
            "gt": json.loads((out / "ground_truth.json").read_text())}


# ---------------------------------------------------------------------------------------------
# the slow reference: BVH parsing, forward kinematics and retargeting, one frame at a time
# ---------------------------------------------------------------------------------------------
def ref_parse_bvh(text: str):
    """[(name, parent index, offset, channels)], frames (F, C), frame time."""
    tok = text.split()
    joints, stack, i = [], [], 0
    while tok[i] != "MOTION":
        t = tok[i]
        if t in ("ROOT", "JOINT"):
            joints.append([tok[i + 1], stack[-1] if stack else -1, None, []])
            stack.append(len(joints) - 1)
            i += 2
        elif t == "End":
            joints.append(["<end>", stack[-1], None, []])
            stack.append(len(joints) - 1)
            i += 2
        elif t == "OFFSET":
            joints[stack[-1]][2] = np.array([float(v) for v in tok[i + 1:i + 4]])
            i += 4
        elif t == "CHANNELS":
            n = int(tok[i + 1])
            joints[stack[-1]][3] = tok[i + 2:i + 2 + n]
            i += 2 + n
        elif t == "}":
            stack.pop()
            i += 1
        else:
            i += 1
    F = int(tok[i + 2])
    ft = float(tok[i + 5])
    vals = np.array([float(v) for v in tok[i + 6:]]).reshape(F, -1)
    return joints, vals, ft


def ref_rot(axis: str, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return {"X": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), "Y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "Z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def ref_fk(joints, row) -> dict:
    """World positions of the named joints of one frame (channels in file order, intrinsic)."""
    world, out, col = [], {}, 0
    for name, parent, off, chans in joints:
        R, t = np.eye(3), off.copy()
        for c in chans:
            v = row[col]
            col += 1
            if c.endswith("position"):
                t = t + v * np.eye(3)["XYZ".index(c[0])]
            else:
                R = R @ ref_rot(c[0], v)
        if parent < 0:
            M = (R, t)
        else:
            PR, Pt = world[parent]
            M = (PR @ R, PR @ t + Pt)
        world.append(M)
        if name != "<end>":
            out[name] = M[1]
    return out


def ref_joints(bvh: Path, motion: dict, retarget: dict, char: dict, frames: list[int]):
    """Character joint positions (texture pixels) and depth-group depths of BVH ``frames``
    (indices into the motion's range), one frame at a time."""
    joints, vals, _ = ref_parse_bvh(bvh.read_text())
    start = motion.get("start_frame_idx", 0)
    end = motion.get("end_frame_idx") or len(vals)
    up = (lambda p: np.array([p[1], p[2], p[0]])) if motion["up"] == "+z" else (lambda p: p)
    pos = [{k: up(v) for k, v in ref_fk(joints, vals[f]).items()} for f in range(start, end)]
    root_name = joints[0][0]

    def facing(P):  # rotation about y taking forward to +x
        m = np.mean([(P[b] - P[a]) / np.linalg.norm(P[b] - P[a]) for a, b in motion["forward_perp_joint_vectors"]], 0)
        fwd = np.cross([0.0, 1.0, 0.0], m)
        a = math.atan2(fwd[2], fwd[0])
        return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])

    rel = [{k: facing(P) @ (v - P[root_name]) for k, v in P.items()} for P in pos]
    plane = {}
    for g in retarget["bvh_projection_bodypart_groups"]:
        method = g["method"]
        if method == "pca":
            pts = np.array([r[j] for r in rel for j in g["bvh_joint_names"]])
            _, _, vt = np.linalg.svd(pts - pts.mean(0))
            method = "frontal" if abs(vt[2][0]) > abs(vt[2][2]) else "sagittal"
        for j in g["bvh_joint_names"]:
            plane.setdefault(j, method)
    grp = retarget["char_bvh_root_offset"]["bvh_projection_bodypart_group_for_offset"]
    off_plane = plane[next(g for g in retarget["bvh_projection_bodypart_groups"] if g["name"] == grp)["bvh_joint_names"][0]]
    # root motion: summed per-frame displacements in each frame's facing axes
    root_xy = [np.zeros(2)]
    for i in range(1, len(pos)):
        d = facing(pos[i]) @ (pos[i][root_name] - pos[i - 1][root_name])
        root_xy.append(root_xy[-1] + np.array([d[0] if off_plane == "sagittal" else -d[2], -d[1]]))
    rest = {n: np.array(v[:2], float) for n, v in char.items()}
    parent = {n: v[2] for n, v in char.items()}
    blen = sum(np.linalg.norm(pos[0][b] - pos[0][a]) for ch in retarget["char_bvh_root_offset"]["bvh_joints"]
               for a, b in zip(ch[:-1], ch[1:]))
    clen = sum(np.linalg.norm(rest[b] - rest[a]) for ch in retarget["char_bvh_root_offset"]["char_joints"]
               for a, b in zip(ch[:-1], ch[1:]))
    mapping = dict(retarget["char_joint_bvh_joints_mapping"])
    out, depths = [], []
    for f in frames:
        r = rel[f]
        P, turn = {}, {}
        todo = list(char)
        while todo:
            for n in list(todo):
                p = parent[n]
                if p is None:
                    P[n], turn[n] = rest[n] + root_xy[f] * clen / blen, 0.0
                elif p in P:
                    bone = rest[n] - rest[p]
                    turn[n] = turn[p]
                    if n in mapping and np.linalg.norm(bone) > 0:
                        a, b = mapping[n]
                        v = r[b] - r[a]
                        xy = np.array([-v[2], -v[1]]) if plane[b] == "frontal" else np.array([v[0], -v[1]])
                        turn[n] = math.atan2(xy[1], xy[0]) - math.atan2(bone[1], bone[0])
                    c, s = math.cos(turn[n]), math.sin(turn[n])
                    P[n] = P[p] + np.array([c * bone[0] - s * bone[1], s * bone[0] + c * bone[1]])
                else:
                    continue
                todo.remove(n)
        out.append(P)
        depths.append([np.mean([r[j][0] if plane[j] == "frontal" else r[j][2] for j in g["bvh_depth_drivers"]])
                       for g in retarget["char_bodypart_groups"]])
    return out, np.array(depths)


def _yaml(path: Path) -> dict:
    from neuralpuppet.data.mocap.config import read_yaml

    return read_yaml(path, "config")


def _frames(gt: dict, animation: str) -> list[dict]:
    return [f for f in gt["frames"] if f["animation"] == animation]


# ---------------------------------------------------------------------------------------------
# smoke
# ---------------------------------------------------------------------------------------------
def test_smoke_layout_and_truth_reader(synth):
    """gbot's layout, and the project's truth reader takes it as a mesh rig with a rest frame."""
    from neuralpuppet.data.truth import load_truth, rig_tracks

    out, gt = synth["out"], synth["gt"]
    names = [f["file"] for f in gt["frames"]]
    assert names[0] == "rest_000.png" and names[1] == "clip_000.png"
    assert len(names) == 1 + 8  # the range [1, 9) at 30 fps of a 30 fps clip
    for n in names:
        assert (out / "frames" / n).is_file() and (out / "masks" / n).is_file()
    frame = np.asarray(Image.open(out / "frames" / names[3]))
    assert frame.shape == (gt["size"][1], gt["size"][0], 4)
    truth = load_truth(out / "ground_truth.json")
    rig = truth.rig
    assert rig.kind == "mesh rig" and rig.reference_frame == "rest_000.png"
    assert rig.part_names == ("torso", "head", "left_upper_arm", "left_lower_arm", "right_upper_arm",
                              "right_lower_arm", "left_upper_leg", "left_lower_leg", "right_upper_leg", "right_lower_leg")
    tracks = rig_tracks(rig, count=100)
    assert np.isfinite(tracks.xy).all() and tracks.visible.mean() > 0.8


def test_smoke_six_clips_parse():
    """pybvh reads every clip of the data, the CMU and Rokoko ones included."""
    needs_ad()
    from neuralpuppet.data.mocap.retarget import read_bvh

    counts = {p.stem: len(read_bvh(p).positions) for p in sorted(AD.glob("bvh/*/*.bvh"))}
    assert counts == {"jumping_jacks": 125, "dab": 339, "jumping": 654, "wave_hello": 839, "zombie": 779,
                      "jesse_dance": 1007}


def test_smoke_real_character_frames_option(tmp_path):
    """A shared character and clip, --frames N evenly over the range; the motion config found by name."""
    needs_ad()
    out = tmp_path / "o"
    assert main(["synth", "--drawing", str(AD / "characters/char2"), "--bvh", str(AD / "bvh/rokoko/jesse_dance.bvh"),
                 "--retarget", str(AD / "config/retarget/mixamo_fff.yaml"), "--frames", "3", "--out", str(out)]) == 0
    gt = json.loads((out / "ground_truth.json").read_text())
    frames = _frames(gt, "jesse_dance")
    assert [f["bvh_frame"] for f in frames] == [0, 503, 1006]
    assert gt["clips"][0]["motion"].endswith("jesse_dance.yaml") and max(gt["size"]) <= 512


# ---------------------------------------------------------------------------------------------
# bad input: one line each, exit status 2
# ---------------------------------------------------------------------------------------------
def _one_line_error(argv, capsys, *words):
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    for w in words:
        assert w in err[0], err[0]
    return err[0]


def test_bad_input_one_line(synth, tmp_path, capsys):
    base = dict(zip(synth["argv"][1::2], synth["argv"][2::2]))

    def argv(**kw):
        d = {**base, "--out": str(tmp_path / "x"), **kw}
        return ["synth"] + [t for k, v in d.items() for t in (k, v)]

    # a joint outside the mask
    char = write_character(tmp_path / "outside", BASE, cfg_joints=dict(BASE, left_hand=(118, 150, "left_elbow")))
    _one_line_error(argv(**{"--drawing": str(char)}), capsys, "left_hand", "outside the mask")
    # a BVH without a joint the config names
    text = synth["retarget"].read_text().replace('"Head"', '"Tail"')
    (tmp_path / "r.yaml").write_text(text)
    _one_line_error(argv(**{"--retarget": str(tmp_path / "r.yaml")}), capsys, "Tail", "clip.bvh lacks")
    # a malformed BVH
    lines = synth["bvh"].read_text().splitlines()
    (tmp_path / "bad.bvh").write_text("\n".join(lines[:-1] + [lines[-1].rsplit(" ", 2)[0]]) + "\n")
    _one_line_error(argv(**{"--bvh": str(tmp_path / "bad.bvh")}), capsys, "bad.bvh", "not a valid BVH")
    # malformed YAML
    (tmp_path / "m.yaml").write_text("start_frame_idx: [1\nup: +y\n")
    _one_line_error(argv(**{"--motion": str(tmp_path / "m.yaml")}), capsys, "m.yaml", "malformed YAML")
    # a clip range outside the file
    (tmp_path / "m2.yaml").write_text(synth["motion"].read_text().replace("end_frame_idx: 9", "end_frame_idx: 90"))
    _one_line_error(argv(**{"--motion": str(tmp_path / "m2.yaml")}), capsys, "[1, 90)", "9 frames")
    # a skeleton joint the config names that the character lacks
    less = {k: v for k, v in BASE.items() if k not in ("right_knee", "right_foot")}
    char = write_character(tmp_path / "less", less)
    _one_line_error(argv(**{"--drawing": str(char)}), capsys, "right_knee", "lacks")
    # no motion config given and none named after the clip
    no_motion = [t for t in argv() if t not in ("--motion", str(synth["motion"]))]
    _one_line_error(no_motion, capsys, "clip.bvh", "--motion")
    # --drawing without a clip
    _one_line_error(["synth", "--drawing", str(synth["char"]), "--out", str(tmp_path / "y")], capsys, "--bvh")
    assert not (tmp_path / "x").exists()


# ---------------------------------------------------------------------------------------------
# feature: exact ground truth
# ---------------------------------------------------------------------------------------------
def test_joints_match_a_slow_reference(synth):
    """Every joint in every frame where forward kinematics by hand and the retargeting of one
    frame at a time put it (through the canvas of the file)."""
    gt = synth["gt"]
    origin, s = np.array(gt["origin"]), gt["scale"]
    frames = _frames(gt, "clip")
    ref, _ = ref_joints(synth["bvh"], _yaml(synth["motion"]), _yaml(synth["retarget"]), BASE,
                        [f["bvh_frame"] - 1 for f in frames])
    err = max(np.abs((np.array(ref[i][n]) - origin) * s - np.array(f["joints"][n])).max()
              for i, f in enumerate(frames) for n in BASE)
    assert err < 2e-3  # the file's 3 decimals
    moved = np.ptp([f["joints"]["root"][0] for f in frames])
    assert moved > 5  # the root's motion is kept: the figure moves across the frame


@pytest.mark.parametrize("char,bvh,retarget", [("char1", "fair1/dab.bvh", "fair1_ppf.yaml"),
                                               ("char3", "cmu1/jumping_jacks.bvh", "cmu1_pfp.yaml")])
def test_real_clips_match_the_slow_reference(tmp_path, char, bvh, retarget):
    """The same check on shared clips: a +z clip (fair1, XYZ channels) and a CMU skeleton (ZYX)."""
    needs_ad()
    out = tmp_path / "o"
    assert main(["synth", "--drawing", str(AD / "characters" / char), "--bvh", str(AD / "bvh" / bvh),
                 "--retarget", str(AD / "config/retarget" / retarget), "--frames", "4", "--out", str(out)]) == 0
    gt = json.loads((out / "ground_truth.json").read_text())
    rcfg = _yaml(AD / "config/retarget" / retarget)
    assert gt["clips"][0]["driven_joints"] and set(gt["clips"][0]["driven_joints"]) == set(rcfg["char_joint_bvh_joints_mapping"])
    cfg = _yaml(AD / "characters" / char / "char_cfg.yaml")
    joints = {j["name"]: (*j["loc"], j["parent"]) for j in cfg["skeleton"]}
    mcfg = _yaml(AD / "config/motion" / (Path(bvh).stem + ".yaml"))
    frames = _frames(gt, Path(bvh).stem)
    start = mcfg.get("start_frame_idx", 0)
    ref, _ = ref_joints(AD / "bvh" / bvh, mcfg, rcfg, joints, [f["bvh_frame"] - start for f in frames])
    origin, s = np.array(gt["origin"]), gt["scale"]
    err = max(np.abs((np.array(ref[i][n]) - origin) * s - np.array(f["joints"][n])).max()
              for i, f in enumerate(frames) for n in joints)
    assert err < 2e-3


def test_bone_lengths_kept(synth):
    gt = synth["gt"]
    for f in _frames(gt, "clip"):
        for n, (x, y, p) in BASE.items():
            if p is not None:
                rest = math.hypot(x - BASE[p][0], y - BASE[p][1]) * gt["scale"]
                assert abs(np.linalg.norm(np.subtract(f["joints"][n], f["joints"][p])) - rest) < 3e-3


def test_barycentric_transport_shows_the_texture(synth):
    """A frame pixel inside a visible triangle, carried by its barycentrics to the rest mesh
    (the part's ``uv``), is a point of the drawing whose colour the pixel shows; and the rest
    frame point maps back to the same barycentrics of the posed triangle."""
    from neuralpuppet.data.truth import load_truth
    from neuralpuppet.geometry.locate import barycentric

    out, gt = synth["out"], synth["gt"]
    assert gt["scale"] == 1.0  # --max-size 1024: the drawing at its own size, no filtering
    rig = load_truth(out / "ground_truth.json").rig
    tex = np.asarray(Image.open(out / "texture.png")).astype(float)
    checked = 0
    for n in (3, 6):
        frame = np.asarray(Image.open(out / "frames" / gt["frames"][n]["file"])).astype(float)
        lab = rig.labels(n)
        # pixels whose 5 x 5 neighbourhood is one part, well inside the figure
        from scipy import ndimage

        inner = (ndimage.minimum_filter(lab, 5) == ndimage.maximum_filter(lab, 5)) & (lab > 0)
        inner &= ndimage.minimum_filter(frame[..., 3], 5) == 255
        rows, cols = np.nonzero(inner)
        pick = np.random.default_rng(n).choice(len(rows), 40, replace=False)
        for r, c in zip(rows[pick], cols[pick]):
            k = lab[r, c] - 1
            name = rig.part_names[k]
            part = gt["parts"][k]
            tris = np.array(part["triangles"])
            posed = np.array(gt["frames"][n]["vertices"][name])
            q = np.array([[c + 0.5, r + 0.5]])
            b = barycentric(posed, tris, q)[0]  # (T, 3)
            t = int(np.nonzero((b >= -1e-9).all(1))[0][-1])
            uv = np.array(part["uv"])
            p = b[t] @ uv[tris[t]]  # the drawing's point, texture pixels
            # bilinear lookup of the drawing at p (pixel centres at +0.5)
            x, y = p - 0.5
            x0, y0 = int(np.floor(x)), int(np.floor(y))
            fx, fy = x - x0, y - y0
            want = ((tex[y0, x0] * (1 - fx) + tex[y0, x0 + 1] * fx) * (1 - fy)
                    + (tex[y0 + 1, x0] * (1 - fx) + tex[y0 + 1, x0 + 1] * fx) * fy)
            assert np.abs(frame[r, c, :3] - want[:3]).max() <= 1.0 + 1e-6
            # and back: the rest point's barycentrics in its rest triangle are the same
            assert np.allclose(barycentric(uv, tris[t:t + 1], p[None])[0, 0], b[t], atol=1e-6)
            checked += 1
    assert checked == 80


def test_vertices_are_linear_blend_of_bone_maps(synth):
    """Each posed vertex is its weights' blend of the posed skeleton's rigid bone maps, where
    each bone map is found from the file's joints alone (rotation of the bone, proximal joint)."""
    from neuralpuppet.data.mocap import MocapSettings, synthesize_mocap
    from neuralpuppet.data.mocap import ClipSpec

    mc = synthesize_mocap(synth["char"], [ClipSpec(str(synth["bvh"]), str(synth["retarget"]), str(synth["motion"]))],
                          MocapSettings(frames=3, max_size=1024))
    names = list(BASE)
    n = 2
    J = np.array(mc.joints[n]) / mc.canvas.scale + np.array(mc.canvas.origin)  # texture pixels
    rest = np.array([v[:2] for v in BASE.values()], float)
    out = np.zeros((len(mc.mesh.vertices), 2))
    for j, name in enumerate(names):
        p = BASE[name][2]
        pj = names.index(p) if p else j
        if p is None or np.hypot(*(rest[j] - rest[pj])) == 0:
            A = np.eye(2)
            t = J[pj] - rest[pj]
            moved = mc.mesh.vertices + t
        else:
            a0 = math.atan2(*(rest[j] - rest[pj])[::-1])
            a1 = math.atan2(*(J[j] - J[pj])[::-1])
            c, s = math.cos(a1 - a0), math.sin(a1 - a0)
            A = np.array([[c, -s], [s, c]])
            moved = (mc.mesh.vertices - rest[pj]) @ A.T + J[pj]
        out += mc.mesh.weights[:, j:j + 1] * moved
    got = mc.vertices[n] / mc.canvas.scale + np.array(mc.canvas.origin)
    assert np.abs(out - got).max() < 1e-6


def test_depth_order_follows_the_drivers(synth):
    """Groups are drawn from the smallest driver depth to the largest, as the reference
    computes them; and where two parts overlap the label map shows the front one."""
    from neuralpuppet.data.truth import load_truth

    gt = synth["gt"]
    rcfg = _yaml(synth["retarget"])
    frames = _frames(gt, "clip")
    _, depth = ref_joints(synth["bvh"], _yaml(synth["motion"]), rcfg, BASE, [f["bvh_frame"] - 1 for f in frames])
    group_of = {p["name"]: next(i for i, g in enumerate(rcfg["char_bodypart_groups"])
                                if any(b in g["char_joints"] for b in p["bones"])) for p in gt["parts"]}
    orders = set()
    for i, f in enumerate(frames):
        seen = []
        for part in f["draw_order"]:
            if group_of[part] not in seen:
                seen.append(group_of[part])
        assert seen == list(np.argsort(depth[i], kind="stable")), (i, seen, depth[i])
        orders.add(tuple(seen))
    assert len(orders) > 1  # the clip changes the order
    rig = load_truth(synth["out"] / "ground_truth.json").rig
    alpha = np.asarray(Image.open(synth["out"] / "texture.png"))[..., 3]
    agree = total = 0
    for i in range(1, len(rig)):
        lab = rig.labels(i)
        ys, xs = np.nonzero(lab > 0)
        pts = np.stack([xs, ys], 1)[::9] + 0.5
        order = gt["frames"][i]["draw_order"]
        local = [rig.to_part(i, pts, np.full(len(pts), k)) for k in range(len(rig.part_names))]
        inside = np.stack([ins for _, ins in local], 1)
        for m in np.nonzero(inside.sum(1) >= 2)[0]:
            front = max(np.nonzero(inside[m])[0], key=lambda k: order.index(rig.part_names[k]))
            face, bary = int(local[front][0][m, 0]), local[front][0][m, 1:]
            part = gt["parts"][front]
            x, y = bary @ np.array(part["uv"])[np.array(part["triangles"][face])]
            win = alpha[max(int(y) - 1, 0):int(y) + 2, max(int(x) - 1, 0):int(x) + 2]
            if win.min() < 255:  # the front part's own edge (the mesh runs a pixel past the drawing)
                continue
            agree += lab[int(pts[m, 1]), int(pts[m, 0])] == front + 1
            total += 1
    assert total > 20 and agree == total


def test_other_limb_counts_need_no_code_change(tmp_path):
    """A three-armed, one-legged figure with a matching retarget config works as it is."""
    joints = {k: v for k, v in BASE.items() if k not in ("right_hip", "right_knee", "right_foot")}
    joints.update({"third_shoulder": (60, 45, "torso"), "third_elbow": (80, 30, "third_shoulder"),
                   "third_hand": (98, 16, "third_elbow")})
    char = write_character(tmp_path / "char", joints)
    bvh = write_bvh(tmp_path / "clip.bvh")
    rcfg, mcfg = write_configs(tmp_path, arms=("left", "right", "third"), legs=("left",))
    out = tmp_path / "out"
    assert main(["synth", "--drawing", str(char), "--bvh", str(bvh), "--retarget", str(rcfg), "--motion", str(mcfg),
                 "--frames", "4", "--out", str(out)]) == 0
    gt = json.loads((out / "ground_truth.json").read_text())
    names = [p["name"] for p in gt["parts"]]
    assert {"third_upper_arm", "third_lower_arm", "left_upper_leg"} <= set(names)
    assert "right_upper_leg" not in names and len(names) == 10
    rest_labels = np.asarray(Image.open(out / "masks" / "rest_000.png"))
    assert set(np.unique(rest_labels)) == set(range(len(names) + 1))
    # the third arm follows the BVH's left arm, as its config says
    ref, _ = ref_joints(bvh, _yaml(mcfg), _yaml(rcfg), joints, [f["bvh_frame"] - 1 for f in _frames(gt, "clip")])
    f = _frames(gt, "clip")[2]
    want = (np.array(ref[2]["third_hand"]) - gt["origin"]) * gt["scale"]
    assert np.abs(want - f["joints"]["third_hand"]).max() < 2e-3


def test_several_clips_share_one_canvas_and_parts(synth, tmp_path):
    """Two clips in one folder, --frames per clip: one canvas, frames named by clip, and train
    --test-frames can hold out the second clip by pattern."""
    from neuralpuppet.data.split import select_frames

    bvh2 = write_bvh(tmp_path / "other.bvh", frames=9, seed=5)
    out = tmp_path / "two"
    assert main(["synth", "--drawing", str(synth["char"]), "--bvh", str(synth["bvh"]), "--bvh", str(bvh2),
                 "--retarget", str(synth["retarget"]), "--motion", str(synth["motion"]), "--motion", str(synth["motion"]),
                 "--frames", "2", "--frames", "3", "--out", str(out)]) == 0
    gt = json.loads((out / "ground_truth.json").read_text())
    names = [f["file"] for f in gt["frames"]]
    assert names == ["rest_000.png", "clip_000.png", "clip_001.png", "other_000.png", "other_001.png", "other_002.png"]
    assert list(select_frames(names, "other_*")) == [3, 4, 5]
    assert len(gt["clips"]) == 2


def test_cli_parser_flags():
    """The parser alone: the mocap flags, repeatable --bvh, --frames left to the mode."""
    from neuralpuppet.cli import build_parser

    args = build_parser().parse_args(["synth", "--drawing", "d", "--bvh", "a.bvh", "--bvh", "b.bvh",
                                      "--retarget", "r.yaml", "--out", "o"])
    assert args.bvh == ["a.bvh", "b.bvh"] and args.retarget == ["r.yaml"] and args.frames_given is None
    assert args.max_size == 512 and args.motion is None and args.frames == 64  # the procedural default
    args = build_parser().parse_args(["synth", "--drawing", "d", "--bvh", "a.bvh", "--frames", "4", "--bvh", "b.bvh",
                                      "--frames", "2", "--retarget", "r.yaml", "--out", "o"])
    assert args.frames_given == [4, 2]
