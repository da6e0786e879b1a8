"""`neuralpuppet render`: fitted frames rendered at high resolution (supplementary Figure D)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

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


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("render", help="render fitted frames at up to 2048 px from the layered texture",
                       description="Fit the puppet of RUN to each IMAGE at the training canvas, then render the same "
                       "normalised vertices at --size from the puppet's layered texture atlas (PNG with alpha). "
                       "The atlas has the reference frame's resolution: that is the limit of texture detail "
                       "(edges stay sharp at any size; texture is sampled bilinearly).")
    add_run_argument(p)
    p.add_argument("images", type=Path, nargs="+", help="frames to fit and render")
    p.add_argument("--size", type=int, default=1024, help="output side in pixels, 32..2048 (default 1024)")
    add_out_folder(p, "output folder")
    p.add_argument("--background", choices=("none", "run"), default="none",
                   help="none: transparent (default); run: the training frames' background colour")
    add_device_option(p)
    add_fit_options(p)
    add_json_option(p)
    p.set_defaults(func=run)
    return p


def run(args) -> int:

    from neuralpuppet.apps.highres import MAX_SIZE, MIN_SIZE, render_high_res
    from neuralpuppet.apps.images import load_run_image
    from neuralpuppet.cli.fit import _safe_name
    from neuralpuppet.deform.fit import fit_frames
    from neuralpuppet.deform.stage import load_deformation_model
    from neuralpuppet.errors import InputError
    from neuralpuppet.utils.io import write_image

    if not MIN_SIZE <= args.size <= MAX_SIZE:
        raise InputError(f"--size must lie in {MIN_SIZE}..{MAX_SIZE}, got {args.size}")
    fit = fit_settings(args)
    claim_out_folder(args, "render", [*run_inputs(args.run), *args.images])
    model = load_deformation_model(args.run, args.device)
    bg = None if args.background == "none" else model.background
    Wa, Ha = model.puppet.atlas.shape[1], model.puppet.atlas.shape[0]
    written = []
    for i, path in enumerate(args.images):
        img = load_run_image(model, path)
        v = fit_frames(model, img.image, img.mask, settings=fit).vertices
        out = render_high_res(model, v, args.size, background=bg)[0]
        dst = args.out / f"{_safe_name(path, i)}_{args.size}.png"
        write_image(dst, out)
        written.append(dst)
    print(f"rendered {len(written)} frame(s) at {args.size} x {args.size} into {args.out} (texture detail is limited "
          f"by the {Wa} x {Ha} atlas)", file=sys.stderr)
    emit_json(args, {"command": "render", "out": str(args.out), "size": args.size, "files": written_files(args.out)})
    return 0
