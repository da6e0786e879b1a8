"""``neuralpuppet synth``: write a procedural cartoon character with known ground truth."""

from __future__ import annotations

import argparse
import time

from neuralpuppet.cli.options import say
from neuralpuppet.data.synth import BACKGROUNDS, EFFECTS


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "synth",
        help="generate a layered cartoon character, posed N times, with ground truth",
        description="Generate a cartoon character made of layered parts on a hinge skeleton, posed N times "
        "(walk cycle, wave, random poses within joint limits), with its reference frame, part masks "
        "(the input of `puppet build`), and per-frame ground truth: part label maps, keypoints and the "
        "affine map of every part. Deterministic from --seed.",
    )
    p.add_argument("--out", required=True, help="output folder (must be new or empty unless --force)")
    p.add_argument("--frames", type=int, default=64, help="number of posed frames (default 64)")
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
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from neuralpuppet.data.synth import SynthConfig, parse_effects, synthesize, write_character
    from neuralpuppet.utils.io import check_output_folder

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
