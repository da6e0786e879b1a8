"""`neuralpuppet export`: the trained puppet and an animation of it for engines and rig tools.

glTF 2.0 (any glTF viewer, Blender, three.js, Unity and Unreal importers), Spine 4.2 JSON and
Godot 4 scenes (:mod:`neuralpuppet.apps.engines`).
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from neuralpuppet.cli.options import add_device_option, add_json_option, add_run_argument, emit_json, run_inputs, say
from neuralpuppet.deform.fit_settings import add_fit_options, fit_settings

FORMAT_NAMES = ("gltf", "spine", "godot")


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("export", help="export the puppet and an animation as glTF 2.0, Spine 4.2 or a Godot 4 scene",
                       description="Write the trained puppet (every part a textured mesh in draw order, the joints "
                       "as bones) and one animation of it (one key per pose) for an engine or rig tool. The "
                       "animation is, by default, the run's own frames fitted one key per frame; or the frames "
                       "you give (--frames), an in-between of keyframes (--inbetween), poses saved by fit, "
                       "deform, inbetween or the posing page (--poses), or the rest pose alone (--rest). "
                       "Positions are in the pixels of the run's original frames.")
    add_run_argument(p)
    p.add_argument("--format", required=True, metavar="{gltf,spine,godot}",
                   help="gltf: a .glb (or .gltf with .bin and .png); spine: a folder with NAME.json, "
                   "NAME.atlas, NAME.png; godot: a folder with NAME.tscn and NAME.png")
    p.add_argument("--out", type=Path, required=True,
                   help="gltf: a .glb / .gltf file or a folder; spine, godot: a folder (must not exist unless --force)")
    p.add_argument("--force", action="store_true", help="replace an earlier export at --out (never anything else)")
    p.add_argument("--name", default=None, help="name of the character in the files (default: the run folder's)")
    what = p.add_mutually_exclusive_group()
    what.add_argument("--frames", type=Path, nargs="+", metavar="IMAGE_OR_FOLDER",
                      help="fit these images (or every image of these folders), one key per frame")
    what.add_argument("--inbetween", nargs="+", metavar="KEYFRAME",
                      help="in-between these keyframes (image files, or names of the run's frames)")
    what.add_argument("--poses", type=Path, nargs="+", metavar="JSON",
                      help="poses saved by fit (fit.json), deform (deform.json), inbetween (inbetween.json) or the "
                      "posing page (pose.json), one key per pose")
    what.add_argument("--rest", action="store_true", help="the rest pose alone (one key)")
    p.add_argument("--select", default=None, metavar="NAME[,NAME...]",
                   help="of the run's own frames (the default animation), only these, in this order")
    p.add_argument("--steps", type=int, default=8, help="with --inbetween: frames between each pair of keyframes (default 8)")
    p.add_argument("--fps", type=float, default=12.0, help="keys per second (default 12)")
    p.add_argument("--interpolation", choices=("auto", "step", "linear"), default="auto",
                   help="between keys: step (each key held: fitted frames, poses) or linear (in-betweens); default auto")
    add_fit_options(p)
    add_device_option(p)
    add_json_option(p)
    p.set_defaults(func=run)
    return p


def _name(args) -> str:
    raw = args.name if args.name is not None else (args.run.resolve().name or "puppet")
    name = re.sub(r"[^A-Za-z0-9_-]+", "_", raw).strip("_")[:64]
    if not name:
        from neuralpuppet.errors import InputError

        raise InputError(f"--name {args.name!r}: use letters, digits, '_' or '-'")
    return name


def _frame_index(names: tuple[str, ...], wanted: str) -> int:
    """Index of a run frame given by its file name, with or without the suffix."""
    from neuralpuppet.errors import InputError

    for i, n in enumerate(names):
        if wanted in (n, Path(n).stem, Path(n).name):
            return i
    shown = ", ".join(Path(n).stem for n in names[:6]) + (", ..." if len(names) > 6 else "")
    raise InputError(f"frame {wanted!r} is not in the run and is not an image file (the run's frames: {shown})")


def _images(model, paths: list[Path]):
    """(N, 3, S, S), (N, 1, S, S), names: every image of these files and folders on the run's canvas."""
    import torch

    from neuralpuppet.apps.images import load_run_image
    from neuralpuppet.errors import InputError

    files: list[Path] = []
    for p in paths:
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix.lower() in (".png", ".jpg", ".jpeg", ".webp"))
            if not found:
                raise InputError(f"{p}: holds no PNG, JPEG or WebP image")
            files += found
        elif p.exists():
            files.append(p)
        else:
            raise InputError(f"{p}: not found")
    loaded = [load_run_image(model, f) for f in files]
    for f, im in zip(files, loaded):
        if not im.same_footage:
            say(f"warning: {f}: its size differs from the training frames'; fitted into the canvas on its own")
    return torch.cat([im.image for im in loaded]), torch.cat([im.mask for im in loaded]), [f.stem for f in files]


def run(args) -> int:
    import numpy as np
    import torch

    from neuralpuppet.apps.engines.animation import (
        claim_output,
        export_scene,
        fitted_poses,
        inbetween_poses,
        poses_from_json,
    )
    from neuralpuppet.apps.engines.scene import scene_from_model
    from neuralpuppet.errors import InputError
    from neuralpuppet.pipeline import Pipeline
    from neuralpuppet.wild.data import is_wild_run

    if args.format not in FORMAT_NAMES:
        raise InputError(f"--format {args.format!r}: choose gltf, spine or godot")
    if not (np.isfinite(args.fps) and args.fps > 0):
        raise InputError(f"--fps must be a positive number, got {args.fps}")
    if args.steps < 0:
        raise InputError(f"--steps must be >= 0, got {args.steps}")
    if args.select is not None and (args.frames or args.inbetween or args.poses or args.rest):
        raise InputError("--select picks among the run's own frames: it does not go with --frames, --inbetween, "
                         "--poses or --rest")
    if args.inbetween is not None and len(args.inbetween) < 2:
        raise InputError("--inbetween needs at least two keyframes")
    fit = fit_settings(args)
    name = _name(args)
    protected = run_inputs(args.run)
    if args.frames:
        protected += list(args.frames)
    claim_output(args.format, args.out, name, args.force, protected)

    pipe = Pipeline(args.run, device=args.device)
    model = pipe.model
    S, V = model.canvas_size, model.puppet.num_vertices
    wild = is_wild_run(args.run)
    if wild and (args.frames or args.inbetween):
        raise InputError(f"{args.run}: a run in the wild exports its own (cropped) frames or saved poses; "
                         "--frames and --inbetween take original footage, which it would have to crop")
    linear = False

    def progress(done, total):
        say(f"fitted {done}/{total} frames")

    if args.rest:
        poses, names = model.rest_pose(1).cpu().double().numpy(), ["rest"]
    elif args.poses:
        parts = [poses_from_json(p, S, V) for p in args.poses]
        poses = np.concatenate([a for a, _ in parts])
        names = [n for _, ns in parts for n in ns]
    elif args.frames:
        x, m, names = _images(model, list(args.frames))
        poses = fitted_poses(pipe, x, m, fit, progress=progress)
    elif args.inbetween:
        run_frames = None
        xs, ms = [], []
        for key in args.inbetween:
            if Path(key).is_file():
                x, m, _ = _images(model, [Path(key)])
            else:
                run_frames = run_frames or pipe.run_frames()
                i = _frame_index(run_frames.frameset.names, key)
                x, m = run_frames.images[i:i + 1], run_frames.masks[i:i + 1]
            xs.append(x)
            ms.append(m)
        poses = inbetween_poses(pipe, torch.cat(xs), None if wild else torch.cat(ms), args.steps, fit)
        names = [f"inbetween_{t:04d}" for t in range(len(poses))]
        linear = True
    else:
        rf = pipe.run_frames()
        idx = list(range(len(rf.frameset.names)))
        if args.select is not None:
            idx = [_frame_index(rf.frameset.names, s.strip()) for s in args.select.split(",") if s.strip()]
            if not idx:
                raise InputError("--select names no frame")
        sel = torch.as_tensor(idx, dtype=torch.long, device=rf.images.device)
        say(f"fitting {len(idx)} of the run's frames ({fit.describe()})")
        poses = fitted_poses(pipe, rf.images[sel], None if wild else rf.masks[sel], fit, progress=progress)
        names = [Path(rf.frameset.names[i]).stem for i in idx]
    interpolation = {"auto": "linear" if linear else "step"}.get(args.interpolation, args.interpolation)
    scene = scene_from_model(model, poses, fps=args.fps, interpolation=interpolation, key_names=names, name=name)
    written = export_scene(scene, args.format, args.out, name, force=args.force)
    say(f"exported {len(scene.parts)} parts, {len(scene.bones)} bones (a root and one per part) and {scene.num_keys} key(s) "
        f"({interpolation}, {args.fps:g} fps) as {args.format}: " + ", ".join(str(p) for p in written))
    emit_json(args, {"command": "export", "format": args.format, "out": str(args.out), "keys": scene.num_keys,
                     "parts": len(scene.parts), "bones": len(scene.bones), "interpolation": interpolation,
                     "fps": args.fps, "files": [str(p) for p in written]})
    return 0
