"""`neuralpuppet inbetween`: in-between frames from interpolated latents (paper 4.1, Figure 5)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from neuralpuppet.cli.fit import add_wild_options, refuse_wild_options
from neuralpuppet.cli.options import (
    add_run_argument,
    add_device_option,
    add_json_option,
    add_out_folder,
    claim_out_folder,
    emit_json,
    run_inputs,
    written_files,
)
from neuralpuppet.deform.fit_settings import add_fit_options, fit_settings

if TYPE_CHECKING:
    from neuralpuppet.deform.stage import DeformationModel

FORMATS = ("png", "gif", "mp4", "sheet")


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("inbetween", help="in-between frames of keyframes, from the learned pose manifold",
                       description="Encode the keyframes, interpolate their latents linearly with uniform steps, "
                       "decode, render and (when the run has a refinement stage) refine every frame. Writes a PNG "
                       "sequence with alpha, an animated GIF, an MP4, a sprite sheet with its JSON, a contact sheet "
                       "with each frame's nearest training frame (Figure 5), and inbetween.json.")
    add_run_argument(p)
    p.add_argument("keyframes", type=Path, nargs="+", help="two or more keyframe images, in order")
    p.add_argument("--steps", type=int, default=8, help="in-between frames per pair of keyframes (default 8)")
    add_out_folder(p, "output folder")
    p.add_argument("--format", default="png,gif,mp4,sheet",
                   help="comma-separated subset of png,gif,mp4,sheet (default all; the contact sheet is always written)")
    p.add_argument("--fps", type=float, default=12.0, help="frame rate of the GIF, MP4 and sprite JSON (default 12)")
    p.add_argument("--loop", choices=("repeat", "pingpong", "none"), default="pingpong",
                   help="pingpong (default): A..B..A, looping; repeat: A..B, looping; none: A..B once")
    p.add_argument("--size", type=int, default=None, help="output side in pixels (default the canvas), rendered from the vertices")
    p.add_argument("--frames", choices=("auto", "rendered", "generated"), default="auto",
                   help="export the refined frames or the renderings (default auto: the refined ones when the run has a refinement stage)")
    p.add_argument("--no-nearest", action="store_true", help="skip the nearest-training-frame search")
    add_fit_options(p)
    add_device_option(p)
    add_wild_options(p, "KEYFRAMES")
    add_json_option(p)
    p.set_defaults(func=run)
    return p


def _composite_wild(model: DeformationModel, res, seq, originals, transforms, steps, out, formats, fps, loop) -> list[str]:
    """In-betweens of a run in the wild, put back into the footage.

    ``seq``: (T, S, S, 4) uint8 straight-alpha frames at the canvas size (:func:`sequence_rgba`).

    Segment k (keyframe k to k + 1) is composited into keyframe k's original frame with the
    fitted character painted out (:func:`~neuralpuppet.wild.crops.remove_character`), at a
    crop interpolated between the two keyframes' crops, so the character moves along the
    path between its two boxes. Writes ``composite/`` (PNG), ``composite.gif`` / ``.mp4``.
    """
    import numpy as np
    import torch

    from neuralpuppet.apps import export
    from neuralpuppet.wild.crops import (
        composite_into,
        interpolate_transforms,
        remove_character,
    )

    seq = seq.astype(np.float32) / 255.0
    seq[..., :3] *= seq[..., 3:]  # premultiplied, as composite_into takes it
    T, seg = len(seq), steps + 1
    key_pos = list(range(0, T, seg))  # sequence index of each keyframe
    with torch.no_grad():
        cover = model.renderer(res.vertices[key_pos].to(model.device), model.canvas_size,
                               background=None).mask[:, 0].cpu().numpy()
    plates = [remove_character(originals[k], cover[k], transforms[k]) for k in range(len(originals) - 1)]
    frames = []
    for t in range(T):
        k = min(t // seg, len(originals) - 2)
        u = (t - k * seg) / seg
        tr = interpolate_transforms(transforms[k], transforms[k + 1], u)
        frames.append(composite_into(plates[k], seq[t], tr))
    comp = np.stack(frames)  # (T, H, W, 3)
    rgba = np.concatenate([comp, np.full(comp.shape[:3] + (1,), 255, np.uint8)], axis=3)
    written = []
    if "png" in formats:
        export.write_png_sequence(out / "composite", rgba)
        written.append(str(out / "composite"))
    if "gif" in formats:
        written.append(str(export.write_gif(out / "composite.gif", rgba, fps, loop, (0, 0, 0))))
    if "mp4" in formats:
        written.append(str(export.write_mp4(out / "composite.mp4", rgba, fps, loop, background=(0, 0, 0))))
    return written


def parse_formats(text: str) -> list[str]:
    """The ``--format`` list of an image-sequence command (``inbetween``, ``animate``)."""
    from neuralpuppet.errors import InputError

    wanted = [f.strip().lower() for f in text.split(",") if f.strip()]
    bad = [f for f in wanted if f not in FORMATS]
    if bad or not wanted:
        raise InputError(f"--format {text!r}: choose from {','.join(FORMATS)}")
    return wanted


def run(args) -> int:
    import torch

    from neuralpuppet.apps import export
    from neuralpuppet.apps.images import load_run_image
    from neuralpuppet.apps.inbetween import inbetween, sequence_rgba
    from neuralpuppet.data.frames import to_tensor
    from neuralpuppet.data.split import read_manifest
    from neuralpuppet.errors import InputError
    from neuralpuppet.pipeline import Pipeline
    from neuralpuppet.utils.io import write_json
    from neuralpuppet.wild.data import crops_as_images, crops_for_images, is_wild_run

    formats = parse_formats(args.format)
    if len(args.keyframes) < 2:
        raise InputError("inbetween needs at least two keyframes")
    if args.steps < 0:
        raise InputError(f"--steps must be >= 0, got {args.steps}")
    if not args.fps > 0:
        raise InputError(f"--fps must be positive, got {args.fps}")
    if args.size is not None and not 32 <= args.size <= 2048:
        raise InputError(f"--size must lie in 32..2048, got {args.size}")
    if "mp4" in formats and not export.ffmpeg_available():
        if args.format != "png,gif,mp4,sheet":
            raise InputError("--format mp4 needs ffmpeg: pip install imageio-ffmpeg")
        formats.remove("mp4")
        print("warning: ffmpeg not available (pip install imageio-ffmpeg): no MP4 written", file=sys.stderr)
    fit = fit_settings(args)
    claim_out_folder(args, "inbetween", [*run_inputs(args.run), *args.keyframes, args.boxes])
    pipe = Pipeline(args.run, device=args.device)
    model = pipe.model
    S = model.canvas_size
    wild = is_wild_run(args.run)
    if not wild:
        refuse_wild_options(args)
    if wild:  # keyframes are original frames: crop them as the run's frames were cropped
        originals, transforms, crops = crops_for_images(args.run, list(args.keyframes), boxes=args.boxes,
                                                        track=args.track, on_lost=args.on_lost)
        x = crops_as_images(crops, model.device)
        keys = list(args.keyframes)
    else:
        keys = [load_run_image(model, p) for p in args.keyframes]
        x = torch.cat([k.image for k in keys])
        key_masks = torch.cat([k.mask for k in keys])
    train_x = train_idx = None
    names: tuple[str, ...] = ()
    if not args.no_nearest:
        manifest = read_manifest(args.run)
        frames = manifest.load_frames()
        names = frames.names
        images, _ = to_tensor(frames)
        train_idx = torch.as_tensor(manifest.train, dtype=torch.long)
        train_x = images[train_idx]
    res = inbetween(pipe, x, args.steps, train_x, train_idx, masks=None if wild else key_masks, fit=fit)
    want_gen = {"auto": None, "rendered": False, "generated": True}[args.frames]
    seq = sequence_rgba(model, res, args.size, want_gen)  # (T, H, W, 4)
    T = len(seq)
    out = args.out
    bg255 = tuple(int(round(c * 255)) for c in model.background)
    written = _write_sequence(seq, formats, out, args.fps, args.loop, bg255)
    written.append(str(_write_contact_sheet(res, frames if res.nearest_train_index is not None else None, S,
                                            out / "contact.png")))
    if wild:  # composited at the canvas size: reuse the exported frames when they are at it
        canvas_seq = seq if seq.shape[1] == S else sequence_rgba(model, res, None, want_gen)
        written += _composite_wild(model, res, canvas_seq, originals, transforms, args.steps, out, formats,
                                   args.fps, args.loop)
    doc = _inbetween_record(args, res, int(seq.shape[1]), len(keys), wild, want_gen, names, S)
    write_json(out / "inbetween.json", doc)
    print(f"{T} frames ({len(keys)} keyframes, {args.steps} in-betweens each): " + ", ".join(written), file=sys.stderr)
    emit_json(args, {"command": "inbetween", "out": str(out), "frames": T, "files": written_files(out)})
    return 0


def _write_sequence(seq, formats, out: Path, fps: float, loop: bool, bg255) -> list[str]:
    """The in-between (T, H, W, 4) as a PNG sequence, GIF, MP4 and sprite sheet (``formats``)."""
    from neuralpuppet.apps import export

    written = []
    if "png" in formats:
        export.write_png_sequence(out / "frames", seq)
        written.append(str(out / "frames"))
    if "gif" in formats:
        written.append(str(export.write_gif(out / "inbetween.gif", seq, fps, loop, bg255)))
    if "mp4" in formats:
        written.append(str(export.write_mp4(out / "inbetween.mp4", seq, fps, loop, background=bg255)))
    if "sheet" in formats:
        png, js = export.write_sprite_sheet(out / "sprites.png", seq, fps=fps, loop=loop)
        written += [str(png), str(js)]
    return written


def _write_contact_sheet(res, frames, S: int, path: Path) -> Path:
    """The contact sheet as Figure 5: rows rendered / generated / nearest training frame (from
    ``frames``, the run's), a column per frame, 12 columns a band."""
    import numpy as np
    import torch

    from neuralpuppet.apps.images import upscale_factor
    from neuralpuppet.data.frames import to_tensor
    from neuralpuppet.utils.images import contact_sheet, to_uint8
    from neuralpuppet.utils.io import write_image

    T = len(res.key_index)
    k = upscale_factor(S, 96)
    up = lambda a: np.repeat(np.repeat(a, k, 0), k, 1)  # noqa: E731
    rows = [("rendered", to_uint8(res.rendered))]
    if res.generated is not None:
        rows.append(("generated", to_uint8(res.generated)))
    if res.nearest_train_index is not None:
        with torch.no_grad():
            nn_img = to_tensor(frames)[0][res.nearest_train_index]
        rows.append(("nearest", to_uint8(nn_img)))
    tiles, labels = [], []
    band = 12
    for b0 in range(0, T, band):
        cols = list(range(b0, min(T, b0 + band)))
        for name, imgs in rows:
            for t in cols:
                tiles.append(up(imgs[t]))
                key = int(res.key_index[t])
                if name == "rendered":
                    labels.append(f"key {key + 1}" if key >= 0 else f"{t}")
                elif name == "generated":
                    labels.append("generated")
                else:
                    labels.append(f"#{int(res.nearest_train_index[t])} d={float(res.nearest_distance[t]):.1f}")
    return write_image(path, contact_sheet(tiles, columns=min(band, T), labels=labels))


def _inbetween_record(args, res, size: int, n_keys: int, wild: bool, want_gen, names, S: int) -> dict:
    """inbetween.json: the settings, and per frame its segment, its place in it, its keyframe,
    its vertices and its nearest training frame."""
    T = len(res.key_index)
    seg = args.steps + 1
    doc = {"run": str(args.run), "keyframes": [str(p) for p in args.keyframes], "steps": args.steps,
           "in_the_wild": wild,
           "fps": args.fps, "loop": args.loop, "size": size,
           "frames_exported": "generated" if (want_gen is not False and res.generated is not None) else "rendered",
           "frames": []}
    for t in range(T):
        rec = {"index": t, "segment": min(t // seg, n_keys - 2), "t": round((t % seg) / seg if t < T - 1 else 1.0, 6),
               "keyframe": int(res.key_index[t]) if int(res.key_index[t]) >= 0 else None,
               "vertices_canvas_px": (res.vertices[t].cpu().numpy() * S).round(4).tolist()}
        if res.nearest_train_index is not None:
            i = int(res.nearest_train_index[t])
            rec.update(nearest_train_frame=i, nearest_train_name=names[i],
                       nearest_distance=round(float(res.nearest_distance[t]), 4))
        doc["frames"].append(rec)
    return doc
