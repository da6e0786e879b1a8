"""``neuralpuppet frames``: load a character's frames, show them on a contact sheet, split them."""

from __future__ import annotations

import argparse
import contextlib
import sys
import warnings
from pathlib import Path
from typing import Iterator

import numpy as np

from neuralpuppet.cli.options import add_json_option, emit_json, say
from neuralpuppet.errors import InputError


def parse_color(text: str) -> tuple[int, int, int]:
    """``"255,255,255"``, ``"#ffffff"``, ``"white"`` or ``"black"`` -> (r, g, b)."""
    t = text.strip().lower()
    named = {"white": (255, 255, 255), "black": (0, 0, 0), "grey": (128, 128, 128), "gray": (128, 128, 128)}
    if t in named:
        return named[t]
    try:
        if t.startswith("#") and len(t) == 7:
            return tuple(int(t[i:i + 2], 16) for i in (1, 3, 5))  # type: ignore[return-value]
        vals = tuple(int(v) for v in t.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3 or min(vals) < 0 or max(vals) > 255:
        raise InputError(f"--background {text!r}: expected R,G,B (0..255), #rrggbb, white or black")
    return vals  # type: ignore[return-value]


@contextlib.contextmanager
def frame_warnings() -> Iterator[None]:
    """Print what reading frames warns about as one line each, ``warning: ...``, once the block
    ends (also when it raises): the :class:`~neuralpuppet.data.readers.FrameWarning` of each
    file skipped, and PIL's own warnings about a file it reads (a damaged APNG...). Warnings of
    other kinds are shown as they would have been."""
    from neuralpuppet.data.readers import FrameWarning

    caught: list[warnings.WarningMessage] = []
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", FrameWarning)  # other categories keep their filters
            yield
    finally:
        for w in caught:
            if issubclass(w.category, FrameWarning) or _from_pil(w):
                print(f"warning: {' '.join(str(w.message).split())}", file=sys.stderr)
            else:
                warnings.showwarning(w.message, w.category, w.filename, w.lineno)


def _from_pil(w: warnings.WarningMessage) -> bool:
    """A UserWarning that PIL raised while reading an image."""
    return issubclass(w.category, UserWarning) and "PIL" in Path(w.filename).parts


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "frames",
        help="load frames (folder, video, GIF, sprite sheet), write a contact sheet, split train/test",
        description="Load and normalise a character's frames the way every later command does: composite "
        "over the background colour, fit all frames into the square canvas with one shared transform, "
        "and split them 70/30 into train and test. Non-image files in a folder are skipped with a warning.",
    )
    p.add_argument("source", help="folder of images, video / animated GIF, or sprite sheet (with --grid or --cell)")
    p.add_argument("--out", required=True, help="contact sheet to write (PNG)")
    p.add_argument("--size", type=int, default=128, help="side of the square training canvas (default 128)")
    p.add_argument("--background", type=parse_color, default=(255, 255, 255),
                   help="background colour: R,G,B, #rrggbb, white or black (default white)")
    grid = p.add_mutually_exclusive_group()
    grid.add_argument("--grid", metavar="ROWSxCOLS", help="cut SOURCE as a sprite sheet of this many rows and columns")
    grid.add_argument("--cell", metavar="WxH", help="cut SOURCE as a sprite sheet of cells of this size (or N for NxN)")
    p.add_argument("--margin", type=float, default=0.05, help="free border of the canvas, fraction of its side (default 0.05)")
    p.add_argument("--fit", choices=("content", "frame"), default="content",
                   help="fit the union box of the character over all frames (content, default) or the full frames")
    p.add_argument("--max-frames", type=int, default=None, help="keep only the first N frames")
    p.add_argument("--seed", type=int, default=0, help="seed of the train/test split (default 0)")
    p.add_argument("--train-fraction", type=float, default=0.7, help="share of frames for training (default 0.7)")
    p.add_argument("--run", metavar="RUN_DIR", default=None,
                   help="also write RUN_DIR/manifest.json (frames, transform, split) for later commands")
    p.add_argument("--columns", type=int, default=None, help="contact sheet columns (default about sqrt(N))")
    add_json_option(p)
    p.set_defaults(func=run)
    return p


def _check_outputs(args: argparse.Namespace) -> None:
    """--out is a file outside the frames (an image written among them would become a frame),
    and --run never rewrites the manifest of a trained run."""
    from neuralpuppet.utils.io import output_kind, refuse_inputs

    out, source = Path(args.out), Path(args.source)
    if out.is_dir():
        raise InputError(f"{out}: --out is a folder; give the contact sheet's file name (PNG)")
    if not source.is_dir():
        refuse_inputs(out, [source], "frames")
    elif source.resolve() in out.resolve().parents:
        raise InputError(f"{out}: inside the frames folder {source} (it would be read as a frame); choose another --out")
    if args.run and output_kind(args.run) == "run" and (Path(args.run) / "config.json").exists():
        raise InputError(f"{args.run}: --run is a training run; its manifest (its split) is not rewritten: "
                         "choose another --run")


def run(args: argparse.Namespace) -> int:
    from neuralpuppet.utils.images import contact_sheet
    from neuralpuppet.data.frames import load_frames
    from neuralpuppet.data.split import split_indices, write_manifest
    from neuralpuppet.utils.io import write_image

    if args.max_frames is not None and args.max_frames < 1:
        raise InputError(f"--max-frames must be at least 1, got {args.max_frames}")
    _check_outputs(args)
    sheet_grid = args.grid if args.grid else (f"cell:{args.cell}" if args.cell else None)
    load = {"canvas_size": args.size, "background": list(args.background), "sheet_grid": sheet_grid,
            "margin": args.margin, "fit": args.fit, "max_frames": args.max_frames}
    with frame_warnings():
        fs = load_frames(args.source, **load)
    train, test = split_indices(len(fs), seed=args.seed, train_fraction=args.train_fraction)
    is_train = np.zeros(len(fs), bool)
    is_train[train] = True
    labels = [f"{i} {'train' if is_train[i] else 'test'}" for i in range(len(fs))]
    write_image(args.out, contact_sheet(list(fs.images), columns=args.columns, labels=labels))
    if args.run:
        write_manifest(args.run, fs, (train, test), args.source, seed=args.seed,
                       train_fraction=args.train_fraction, load=load)

    s = fs.summary()
    sizes = ", ".join(f"{w}x{h}" for w, h in s["source_sizes"])
    t = fs.transform
    say(f"frames: {s['frames']} from {args.source}")
    say(f"source sizes: {sizes}" + (" (different sizes: one shared transform, top-left corners aligned)"
                                      if len(s["source_sizes"]) > 1 else ""))
    say(f"canvas: {t.canvas_size}x{t.canvas_size}, scale {t.scale:.4g}, offset ({t.offset[0]:.2f}, {t.offset[1]:.2f})")
    if s["masks_estimated"]:
        say(f"masks: {s['masks_from_alpha']} from alpha, {s['masks_estimated']} estimated from the difference "
              f"to the background colour {tuple(fs.background)}")
    else:
        say(f"masks: {s['masks_from_alpha']} from alpha")
    say(f"split (seed {args.seed}): {len(train)} train, {len(test)} test; test frames: "
          + (", ".join(str(i) for i in test) or "none"))
    say(f"contact sheet: {args.out}")
    if args.run:
        say(f"manifest: {args.run}/manifest.json")
    emit_json(args, {"command": "frames", "frames": s["frames"], "names": list(fs.names), "train": [int(i) for i in train],
                     "test": [int(i) for i in test], "transform": t.to_dict(), "contact_sheet": str(args.out),
                     "manifest": str(Path(args.run) / "manifest.json") if args.run else None})
    return 0
