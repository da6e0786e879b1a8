"""`neuralpuppet animate`: drive a trained puppet by a motion-capture clip (issue 35, section 3)."""

from __future__ import annotations

import argparse
from pathlib import Path
from types import SimpleNamespace

from neuralpuppet.cli.options import (
    add_device_option,
    add_json_option,
    add_out_folder,
    add_run_argument,
    claim_out_folder,
    emit_json,
    run_inputs,
    say,
    written_files,
)
from neuralpuppet.cli.inbetween import parse_formats

ENGINES = ("gltf", "spine", "godot")
#: frames shown in compare.png
COMPARE_FRAMES = 4


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("animate", help="move a trained puppet by a motion-capture clip (BVH)",
                       description="Retarget a BVH clip onto the AnimatedDrawings character the puppet was built "
                       "from (as `synth --drawing` does), and pose the puppet at every clip frame by the "
                       "constrained deformation of paper section 4.2: each skeleton joint a control point, its "
                       "target the retargeted joint, solved over the learned latent and warm-started from the "
                       "previous frame. Writes a PNG sequence with alpha, a GIF, an MP4, a sprite sheet, "
                       "compare.png (ours beside a plain ARAP deformation of the drawing by the same targets, "
                       "what AnimatedDrawings does), animate.json, and with --engine a glTF, Spine or Godot export.")
    add_run_argument(p)
    p.add_argument("--bvh", type=Path, required=True, metavar="CLIP", help="the BVH motion clip")
    p.add_argument("--retarget", type=Path, required=True, metavar="CFG", help="the clip's retarget config")
    p.add_argument("--motion", type=Path, default=None, metavar="CFG",
                   help="the clip's motion config (default config/motion/<clip name>.yaml above the BVH)")
    p.add_argument("--drawing", type=Path, required=True, metavar="DIR",
                   help="the AnimatedDrawings character folder the run's frames were made from (char_cfg.yaml)")
    p.add_argument("--ground-truth", type=Path, default=None, metavar="PATH",
                   help="the ground_truth.json `synth --drawing` wrote (default: beside the run's frames)")
    p.add_argument("--frames", type=int, default=None, metavar="N",
                   help="frames, evenly over the clip's range (default every 1/30 s)")
    p.add_argument("--steps", type=int, default=20, help="most Gauss-Newton iterations per frame (default 20)")
    p.add_argument("--alpha-reg", type=float, default=25.0,
                   help="alpha_1, weight of ARAP against the targets (default 25, as `deform`)")
    p.add_argument("--alpha-joints", type=float, default=50.0, help="alpha_2, weight of the joints (default 50)")
    p.add_argument("--cold-start", action="store_true",
                   help="start every frame from the reference frame's latent instead of the previous frame's")
    add_out_folder(p, "output folder")
    p.add_argument("--format", default="png,gif,mp4,sheet",
                   help="comma-separated subset of png,gif,mp4,sheet (default all; compare.png is always written)")
    p.add_argument("--fps", type=float, default=None, help="frame rate of the outputs (default the clip's sampling)")
    p.add_argument("--loop", choices=("repeat", "pingpong", "none"), default="repeat",
                   help="repeat (default), pingpong or none")
    p.add_argument("--size", type=int, default=None, help="output side in pixels (default the canvas)")
    p.add_argument("--engine", choices=ENGINES, default=None,
                   help="also export the animation for an engine into OUT/engine (as `neuralpuppet export`)")
    p.add_argument("--no-baseline", action="store_true", help="skip the ARAP baseline (compare.png shows ours only)")
    add_device_option(p)
    add_json_option(p)
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    import numpy as np
    import torch

    from neuralpuppet.apps import export
    from neuralpuppet.apps.animate import (arap_baseline, check_same_drawing, compare_sheet, find_ground_truth,
                                           joint_controls, pose_sequence, puppet_stats, read_framing, retarget_clip,
                                           to_canvas)
    from neuralpuppet.apps.highres import render_high_res
    from neuralpuppet.apps.images import load_run_image
    from neuralpuppet.errors import InputError
    from neuralpuppet.pipeline import Pipeline
    from neuralpuppet.utils.io import write_image, write_json

    formats = parse_formats(args.format)
    for flag, v in (("--alpha-reg", args.alpha_reg), ("--alpha-joints", args.alpha_joints)):
        if not (np.isfinite(v) and v >= 0):
            raise InputError(f"{flag} must be a number >= 0, got {v}")
    if args.steps < 1:
        raise InputError(f"--steps must be >= 1, got {args.steps}")
    if args.fps is not None and not (np.isfinite(args.fps) and args.fps > 0):
        raise InputError(f"--fps must be a positive number, got {args.fps}")
    if args.size is not None and not 32 <= args.size <= 2048:
        raise InputError(f"--size must lie in 32..2048, got {args.size}")
    for flag, path in (("--bvh", args.bvh), ("--retarget", args.retarget), ("--motion", args.motion)):
        if path is not None and not Path(path).is_file():
            raise InputError(f"{flag} {path}: not found")
    if not Path(args.drawing).is_dir():
        raise InputError(f"--drawing {args.drawing}: not a folder (an AnimatedDrawings character: char_cfg.yaml, "
                         "texture.png, mask.png)")
    if "mp4" in formats and not export.ffmpeg_available():
        if args.format != "png,gif,mp4,sheet":
            raise InputError("--format mp4 needs ffmpeg: pip install imageio-ffmpeg")
        formats.remove("mp4")
        say("warning: ffmpeg not available (pip install imageio-ffmpeg): no MP4 written")
    claim_out_folder(args, "animate", [*run_inputs(args.run), args.drawing, args.bvh])
    clip = retarget_clip(args.drawing, args.bvh, args.retarget, args.motion, args.frames)
    framing = read_framing(args.ground_truth or find_ground_truth(args.run))
    check_same_drawing(clip, framing, args.drawing)
    pipe = Pipeline(args.run, device=args.device)
    model = pipe.model
    S = model.canvas_size
    T, N = clip.joints_texture.shape[:2]

    rest_c = to_canvas(model, framing, clip.rest_texture)  # (N, 2) canvas px
    tgt_c = to_canvas(model, framing, clip.joints_texture)  # (T, N, 2)
    controls = joint_controls(model, rest_c, clip.joint_names)
    say(f"clip {clip.name}: {T} frames at {clip.fps:.3g} fps, {N} joints as targets ({', '.join(clip.joint_names)})")
    ref = framing.frames_dir / "rest_000.png"
    if not ref.is_file():
        raise InputError(f"{ref}: the reference frame is missing (the synth character folder moved?)")
    with torch.no_grad():
        z0 = model.network.encode(load_run_image(model, ref).image)  # (1, Z)
    targets = torch.as_tensor(tgt_c / S, dtype=torch.float32, device=model.device)
    every = max(1, T // 10)

    def progress(done, total):
        if done % every == 0 or done == total:
            say(f"posed {done}/{total} frames")

    ours = pose_sequence(model, z0, controls, targets, steps=args.steps, warm_start=not args.cold_start,
                         progress=progress, alpha_1=args.alpha_reg, alpha_2=args.alpha_joints)
    stats = puppet_stats(model, framing, clip, ours)
    mesh = base = None
    if not args.no_baseline:
        mesh, base, stats["arap"] = arap_baseline(clip, framing)
    fps = args.fps or clip.fps
    size = args.size or S
    with torch.no_grad():
        if pipe.generator is not None and size == S:
            from neuralpuppet.apps.inbetween import sequence_rgba

            gen = pipe.from_vertices(ours.vertices).generated

            seq = sequence_rgba(model, SimpleNamespace(vertices=ours.vertices, generated=gen), size)
        else:
            seq = render_high_res(model, ours.vertices, size)  # (T, size, size, 4)
    out = args.out
    written = []
    bg255 = tuple(int(round(c * 255)) for c in model.background)
    if "png" in formats:
        export.write_png_sequence(out / "frames", seq)
        written.append(str(out / "frames"))
    if "gif" in formats:
        written.append(str(export.write_gif(out / "animate.gif", seq, fps, args.loop, bg255)))
    if "mp4" in formats:
        written.append(str(export.write_mp4(out / "animate.mp4", seq, fps, args.loop, background=bg255)))
    if "sheet" in formats:
        png, js = export.write_sprite_sheet(out / "sprites.png", seq, fps=fps, loop=args.loop)
        written += [str(png), str(js)]

    write_image(out / "compare.png", compare_sheet(model, framing, clip, ours, mesh, base, COMPARE_FRAMES))
    written.append(str(out / "compare.png"))
    if args.engine:
        from neuralpuppet.apps.engines.animation import export_scene
        from neuralpuppet.apps.engines.scene import scene_from_model

        scene = scene_from_model(model, ours.vertices.cpu().double().numpy(), fps=fps, interpolation="linear",
                                 key_names=[f"{clip.name}_{t:04d}" for t in range(T)], name=clip.name)
        written += [str(p) for p in export_scene(scene, args.engine, out / "engine", clip.name, force=True)]
    doc = {"run": str(args.run), "bvh": str(args.bvh), "retarget": str(args.retarget),
           "motion": str(args.motion) if args.motion else None, "drawing": str(args.drawing), "clip": clip.name,
           "frames": T, "fps": fps, "steps": args.steps, "alpha_reg": args.alpha_reg,
           "alpha_joints": args.alpha_joints, "warm_start": not args.cold_start, "canvas_size": S,
           "joints": list(clip.joint_names), "units": "frame px: pixels of the synth character's frames; canvas px: "
           "the run's canvas", "stats": stats,
           "per_frame": [{"index": t, "time": round(float(clip.times[t]), 6),
                          "targets_canvas_px": tgt_c[t].round(3).tolist(),
                          "distance_canvas_px": ours.distance_px[t].round(3).tolist(),
                          "iterations": int(ours.iterations[t]), "milliseconds": round(1000 * float(ours.seconds[t]), 2),
                          "vertices_canvas_px": (ours.vertices[t].cpu().numpy() * S).round(4).tolist()}
                         for t in range(T)]}
    write_json(out / "animate.json", doc)
    o = stats["ours"]
    line = (f"{T} frames: the puppet's joints {o['mean_distance_frame_px']:.2f} px from their targets (mean, frame px), "
            f"jitter {o['jitter_frame_px']:.3f} px, {o['seconds_per_frame']:.3f} s a frame")
    if "arap" in stats:
        a = stats["arap"]
        line += (f"; ARAP of the drawing: {a['mean_distance_frame_px']:.2f} px, jitter {a['jitter_frame_px']:.3f} px, "
                 f"{a['seconds_per_frame']:.3f} s a frame")
    say(line)
    say("wrote " + ", ".join(written))
    emit_json(args, {"command": "animate", "out": str(out), "frames": T, "stats": stats, "files": written_files(out)})
    return 0
