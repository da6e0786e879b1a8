"""``neuralpuppet synth``: write a character with known ground truth: a procedural cartoon
character, or (``--drawing``) an AnimatedDrawings drawing moved by motion capture."""

from __future__ import annotations

import argparse
import time

from neuralpuppet.cli.options import say
from neuralpuppet.data.synth import BACKGROUNDS, EFFECTS


class _FramesAction(argparse.Action):
    """``--frames N``: the procedural count (``args.frames``), and every value given, in order
    (``args.frames_given``, None when the flag is absent), for the clips of ``--drawing``."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, "frames", values)
        given = getattr(namespace, "frames_given", None) or []
        setattr(namespace, "frames_given", [*given, values])


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "synth",
        help="generate a layered cartoon character, posed N times, with ground truth",
        description="Generate a cartoon character made of layered parts on a hinge skeleton, posed N times "
        "(walk cycle, wave, random poses within joint limits), with its reference frame, part masks "
        "(the input of `puppet build`), and per-frame ground truth: part label maps, keypoints and the "
        "affine map of every part. Deterministic from --seed. With --drawing DIR --bvh CLIP --retarget CFG: "
        "an AnimatedDrawings character folder moved by a motion-capture clip (gbot's layout: frames/, masks/, "
        "ground_truth.json with every part's mesh in every frame).",
    )
    p.add_argument("--out", required=True, help="output folder (must be new or empty unless --force)")
    p.add_argument("--frames", type=int, default=64, action=_FramesAction,
                   help="number of posed frames (default 64); with --drawing: frames per clip, evenly over its "
                   "range (default every 1/30 s; once for all clips or once per --bvh)")
    m = p.add_argument_group("a drawing moved by motion capture (AnimatedDrawings' character and config files)")
    m.add_argument("--drawing", metavar="DIR", default=None,
                   help="an AnimatedDrawings character folder (char_cfg.yaml, texture.png, mask.png): move it by "
                   "--bvh instead of drawing a procedural character")
    m.add_argument("--bvh", metavar="CLIP", action="append", default=None,
                   help="a BVH motion clip (repeat for more clips; all share one canvas)")
    m.add_argument("--retarget", metavar="CFG", action="append", default=None,
                   help="the retarget config of the clip (once for all clips, or once per --bvh, in order)")
    m.add_argument("--motion", metavar="CFG", action="append", default=None,
                   help="the motion config of the clip (frame range, forward, up; once per --bvh; default "
                   "config/motion/<clip name>.yaml in a folder above the BVH)")
    m.add_argument("--max-size", type=int, default=512,
                   help="longest side of the frames in pixels (default 512; the drawing is never enlarged)")
    p.add_argument("--size", type=int, default=128, help="side of the square frames in pixels (default 128)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--effects", default="", metavar="LIST",
                   help=f"comma-separated appearance effects a warp cannot express: {','.join(EFFECTS)} (or all; default none)")
    p.add_argument("--background", choices=BACKGROUNDS, default="plain",
                   help="plain (transparent RGBA frames, the default), clutter (random shapes) or photo (textured gradient)")
    p.add_argument("--no-global-motion", action="store_true",
                   help="keep the torso in place (no global translation, rotation or scale per frame)")
    p.add_argument("--random-phases", action="store_true",
                   help="each frame of the walk and the wave at a random phase, so that no pose repeats (the "
                   "regular cycles repeat every 12 frames)")
    p.add_argument("--force", action="store_true", help="replace an earlier synth character at --out (never another folder)")
    p.set_defaults(func=run, frames_given=None)
    return p


def _per_clip(values, n: int, flag: str) -> list:
    from neuralpuppet.errors import InputError

    if not values:
        return [None] * n
    if len(values) == 1:
        return list(values) * n
    if len(values) != n:
        raise InputError(f"{flag}: give it once (for every clip) or once per --bvh ({n}), got {len(values)}")
    return list(values)


def run_mocap(args: argparse.Namespace) -> int:
    """``--drawing``: an AnimatedDrawings character moved by BVH clips."""
    from neuralpuppet.data.mocap import ClipSpec, MocapSettings, synthesize_mocap, write_mocap
    from neuralpuppet.errors import InputError
    from neuralpuppet.utils.io import check_output_folder

    if not args.bvh or not args.retarget:
        raise InputError("--drawing needs --bvh CLIP and --retarget CFG")
    if args.motion and len(args.motion) != len(args.bvh):
        raise InputError(f"--motion: give it once per --bvh ({len(args.bvh)}), got {len(args.motion)}")
    n = len(args.bvh)
    specs = [ClipSpec(b, r, m, f) for b, r, m, f in zip(args.bvh, _per_clip(args.retarget, n, "--retarget"),
                                                         _per_clip(args.motion, n, "--motion"),
                                                         _per_clip(args.frames_given, n, "--frames"))]
    settings = MocapSettings(max_size=args.max_size)
    check_output_folder(args.out, "character", args.force, inputs=[args.drawing, *args.bvh])
    t0 = time.perf_counter()
    mc = synthesize_mocap(args.drawing, specs, settings)
    t1 = time.perf_counter()
    write_mocap(mc, args.out, force=True)  # checked above: new, empty or an earlier character
    t2 = time.perf_counter()
    N = len(mc.frame_names)
    W, H = mc.canvas.size
    say(f"character: {mc.character.folder.name}, {len(mc.parts.names)} parts ({', '.join(mc.parts.names)}), "
        f"mesh of {len(mc.mesh.faces)} triangles moved by linear-blend skinning")
    for c in mc.clips:
        planes = ", ".join(f"{k} {v}" for k, v in c["planes"].items())
        say(f"clip {c['animation']}: {c['frames']} frames (BVH frames {c['bvh_frames'][0]}..{c['bvh_frames'][1]}), "
            f"planes: {planes}")
    say(f"frames: {N} at {W}x{H} (rest_000.png and the clips; scale {mc.canvas.scale:.3f} of the drawing)")
    say(f"generated in {t1 - t0:.2f} s ({N / max(t1 - t0, 1e-9):.0f} frames/s), written in {t2 - t1:.2f} s")
    order = ",".join(mc.parts.names)
    say(f"wrote {args.out} (build a puppet with: neuralpuppet puppet build --image {args.out}/frames/rest_000.png "
        f"--parts {args.out}/masks/rest_000.png --order {order} --out PUPPET)")
    return 0


def run(args: argparse.Namespace) -> int:
    from neuralpuppet.data.synth import SynthConfig, parse_effects, synthesize, write_character
    from neuralpuppet.errors import InputError
    from neuralpuppet.utils.io import check_output_folder

    if args.drawing is not None:
        return run_mocap(args)
    if args.bvh or args.retarget or args.motion:
        raise InputError("--bvh, --retarget and --motion move a drawing: give --drawing DIR too")
    if args.frames_given and len(args.frames_given) > 1:
        raise InputError("--frames: give it once (several values are for the clips of --drawing)")
    cfg = SynthConfig(frames=args.frames, size=args.size, seed=args.seed, effects=parse_effects(args.effects),
                      background=args.background, global_motion=not args.no_global_motion,
                      random_phases=args.random_phases)
    check_output_folder(args.out, "character", args.force)
    t0 = time.perf_counter()
    char = synthesize(cfg)
    t1 = time.perf_counter()
    write_character(char, args.out, force=True)  # checked above: new, empty or an earlier character
    t2 = time.perf_counter()
    motions = {m: char.motions.count(m) for m in ("walk", "wave", "random")}
    say(f"character: {len(char.part_names)} parts ({', '.join(char.part_names)}), "
          f"{len(char.keypoint_names)} keypoints")
    say(f"frames: {cfg.frames} at {cfg.size}x{cfg.size} ({', '.join(f'{v} {k}' for k, v in motions.items())}), "
          f"effects: {', '.join(sorted(cfg.effects)) or 'none'}, background: {cfg.background}")
    say(f"generated in {t1 - t0:.2f} s ({cfg.frames / max(t1 - t0, 1e-9):.0f} frames/s), written in {t2 - t1:.2f} s")
    say(f"wrote {args.out} (build a puppet with: neuralpuppet puppet build --image {args.out}/reference.png "
          f"--parts {args.out}/parts)")
    return 0
