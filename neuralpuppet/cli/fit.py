"""`neuralpuppet fit`: apply a trained run to frames: fitted vertices, renderings, overlays."""

from __future__ import annotations

import argparse
import re
import sys
import warnings
from pathlib import Path

from neuralpuppet.cli.options import (
    add_device_option,
    add_json_option,
    add_out_folder,
    add_run_argument,
    claim_out_folder,
    emit_json,
    run_inputs,
    written_files,
)

from neuralpuppet.deform.fit_settings import add_fit_options, fit_settings


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("fit", help="fit a trained puppet to frames (vertices JSON, renderings, wireframes)",
                       description="Fit the trained puppet of RUN to each IMAGE (v = D(E(x))): writes fit.json "
                       "(vertices in canvas and original pixels), the rendering with alpha, the generated frame "
                       "when the run has a refinement stage, a wireframe over the input, and a contact sheet.")
    add_run_argument(p)
    p.add_argument("images", type=Path, nargs="+", help="frames to fit (PNG, JPEG, WebP)")
    add_out_folder(p, "output folder")
    add_fit_options(p)
    add_device_option(p)
    add_wild_options(p, "IMAGES")
    add_json_option(p)
    p.set_defaults(func=run)
    return p


def add_wild_options(p: argparse.ArgumentParser, what: str) -> None:
    """The options that crop the original frames of a run trained --in-the-wild (fit, inbetween)."""
    w = p.add_argument_group(f"runs in the wild (train --in-the-wild): {what} are original frames")
    w.add_argument("--boxes", type=Path, default=None, help="one box x,y,w,h per image (default: the recorded box "
                   "of a training frame of the same name)")
    w.add_argument("--track", default=None, metavar="X,Y,W,H", help="track this box from the first image")
    w.add_argument("--on-lost", choices=("stop", "last"), default="stop",
                   help="when the track is lost: stop with an error naming the frame (default), or keep the last box")


def refuse_wild_options(args) -> None:
    """--boxes / --track given for a run that was not trained --in-the-wild: a clear error."""
    from neuralpuppet.errors import InputError

    if args.boxes is not None or args.track is not None:
        raise InputError(f"{args.run}: --boxes / --track are for runs trained --in-the-wild")


def _safe_name(path: Path, i: int) -> str:
    return f"{i:04d}_" + re.sub(r"[^A-Za-z0-9._-]+", "_", path.stem)[:60]


def run(args) -> int:
    import numpy as np
    import torch

    from neuralpuppet.apps.images import load_run_image
    from neuralpuppet.utils.images import contact_sheet
    from neuralpuppet.data.frames import FrameWarning, load_frames, to_tensor
    from neuralpuppet.deform.explained import explain_fits
    from neuralpuppet.deform.preview import fit_panels
    from neuralpuppet.utils.images import to_uint8
    from neuralpuppet.pipeline import Pipeline
    from neuralpuppet.utils.io import write_image, write_json
    from neuralpuppet.wild.data import is_wild_run

    fit = fit_settings(args)
    claim_out_folder(args, "fit", [*run_inputs(args.run), *args.images, args.boxes])
    pipe = Pipeline(args.run, device=args.device)
    if is_wild_run(args.run):
        return _run_wild(args, pipe)
    refuse_wild_options(args)
    model = pipe.model
    S = model.canvas_size
    src_size = tuple(model.puppet.image_size)
    bg255 = tuple(int(round(c * 255)) for c in model.background)
    for path in args.images:  # an image with nothing to fit: one line, before anything is written
        load_run_image(model, path)
    limit, limit_note = pipe.explanation_limit()
    if limit_note:
        print(f"note: {limit_note}", file=sys.stderr)
    records, tiles, labels = [], [], []
    for i, path in enumerate(args.images):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FrameWarning)
            probe = load_frames(path, canvas_size=S, background=bg255)
        same_footage = tuple(probe.source_sizes[0]) == tuple(model.source_size or src_size)
        if same_footage:
            frames = load_frames(path, canvas_size=S, background=bg255, transform=model.transform)
            transform = model.transform
        else:
            frames, transform = probe, probe.transform
            print(f"warning: {path}: size {probe.source_sizes[0][0]}x{probe.source_sizes[0][1]} differs from the "
                  f"training frames; fitted into the canvas on its own", file=sys.stderr)
        x, m = to_tensor(frames, device=model.device)
        out = pipe(x, m, fit=fit)
        verts = out.vertices
        explained = explain_fits(model, verts, x, m, limit).record(0)
        if explained["flagged"]:
            print(f"warning: {path}: the puppet cannot explain this frame ({100 * explained['unexplained']:.0f} % of "
                  f"the figure unexplained, more than the run's {100 * limit:.0f} %): a view, a turn or a drawing the "
                  "puppet does not have; its pose is a guess", file=sys.stderr)
        with torch.no_grad():
            rgba = model.renderer(verts, S, background=None).rgba
        name = _safe_name(path, i)
        # un-premultiply the transparent rendering for a PNG with straight alpha
        a = rgba[:, 3:].clamp(min=1e-6)
        straight = torch.cat([(rgba[:, :3] / a).clamp(0, 1) * (rgba[:, 3:] > 0), rgba[:, 3:]], 1)
        write_image(args.out / f"{name}_render.png", to_uint8(straight)[0])
        row = fit_panels(model, x, verts)[0]
        write_image(args.out / f"{name}_overlay.png", row[2])
        tiles += row
        labels += [f"{path.name}", "rendered" + (" NOT EXPLAINED" if explained["flagged"] else ""), "wireframe"]
        if out.generated is not None:
            gen = to_uint8(out.generated)[0]
            write_image(args.out / f"{name}_generated.png", gen)
        px = verts[0].detach().cpu().numpy().astype(np.float64) * S
        records.append({
            "image": str(path),
            "vertices_canvas_px": px.round(4).tolist(),
            "vertices_image_px": transform.to_original(px).round(4).tolist(),
            "canvas_size": S,
            "transform": transform.to_dict(),
            "explained": explained,
        })
    write_json(args.out / "fit.json", {"run": str(args.run), "fit_mode": fit.mode, "fit_steps": fit.steps,
                                       "frames": records})
    write_image(args.out / "sheet.png", contact_sheet(tiles, columns=3, labels=labels))
    print(f"fitted {len(records)} frame(s): {args.out / 'fit.json'}, {args.out / 'sheet.png'}", file=sys.stderr)
    emit_json(args, {"command": "fit", "out": str(args.out), "frames": len(records), "fit": fit.describe(),
                     "files": written_files(args.out)})
    return 0


def _run_wild(args, pipe) -> int:
    """Fit a run in the wild: crop each original frame, fit, composite the result back into the frame."""
    import numpy as np
    import torch

    from neuralpuppet.utils.images import contact_sheet
    from neuralpuppet.utils.images import to_uint8
    from neuralpuppet.utils.io import write_image, write_json
    from neuralpuppet.wild.crops import composite_into
    from neuralpuppet.wild.data import crops_as_images, crops_for_images

    model = pipe.model
    S = model.canvas_size
    frames, transforms, crops = crops_for_images(args.run, list(args.images), boxes=args.boxes, track=args.track,
                                                 on_lost=args.on_lost)
    x = crops_as_images(crops, model.device)
    records, tiles, labels = [], [], []
    for i, path in enumerate(args.images):
        out = pipe(x[i:i + 1], None, fit=fit_settings(args))
        verts = out.vertices
        with torch.no_grad():
            r = model.renderer(verts, S, background=None)
        rgba = r.rgba[0].permute(1, 2, 0).cpu().numpy()  # premultiplied
        name = _safe_name(path, i)
        comp = composite_into(frames[i], rgba, transforms[i])
        write_image(args.out / f"{name}_composite.png", comp)
        row = [frames[i], comp]
        labels_i = [path.name, "rendered, in the frame"]
        if out.generated is not None:
            gen = out.generated[0].permute(1, 2, 0).cpu().numpy() * r.mask[0, 0].cpu().numpy()[..., None]
            gen_rgba = np.concatenate([gen, r.mask[0, 0].cpu().numpy()[..., None]], axis=2)
            gcomp = composite_into(frames[i], gen_rgba, transforms[i])
            write_image(args.out / f"{name}_generated_composite.png", gcomp)
            write_image(args.out / f"{name}_generated.png", to_uint8(out.generated)[0])
            row.append(gcomp)
            labels_i.append("generated, in the frame")
        tiles += row
        labels += labels_i
        px = verts[0].detach().cpu().numpy().astype(np.float64) * S
        records.append({
            "image": str(path),
            "vertices_canvas_px": px.round(4).tolist(),
            "vertices_image_px": transforms[i].to_original(px).round(4).tolist(),
            "canvas_size": S,
            "transform": transforms[i].to_dict(),
        })
    write_json(args.out / "fit.json", {"run": str(args.run), "fit_mode": args.fit_mode, "fit_steps": args.fit_steps,
                                       "in_the_wild": True,
                                       "frames": records})
    write_image(args.out / "sheet.png", contact_sheet(tiles, columns=len(tiles) // len(args.images), labels=labels))
    print(f"fitted {len(records)} frame(s) in the wild: {args.out / 'fit.json'}, composites and {args.out / 'sheet.png'}",
          file=sys.stderr)
    emit_json(args, {"command": "fit", "out": str(args.out), "frames": len(records), "in_the_wild": True,
                     "files": written_files(args.out)})
    return 0
