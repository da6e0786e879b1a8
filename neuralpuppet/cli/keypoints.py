"""`neuralpuppet keypoints`: read any ground truth, write it as point tracks, draw it over frames.

    neuralpuppet keypoints convert GROUND_TRUTH --out tracks.json [--points 300]
    neuralpuppet keypoints show GROUND_TRUTH [--frames DIR] --out sheet.png [--count 8]

GROUND_TRUTH is a point-tracks JSON file, a COCO keypoint file, a rig's ground_truth.json
(gbot or brawler style) or a synth character folder (see :mod:`neuralpuppet.data.truth`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("keypoints", help="ground truth as point tracks: convert, or draw over the frames",
                       description="Read ground truth in any supported format (neuralpuppet point tracks, COCO "
                       "keypoints, a gbot-style mesh rig, a brawler-style cut-out rig, a synth character) and "
                       "write it as point tracks, or draw it over the frames to check it.")
    s = p.add_subparsers(dest="keypoints_command", metavar="ACTION", required=True)
    c = s.add_parser("convert", help="write point tracks JSON (a rig: template points carried into every frame)")
    c.add_argument("truth", type=Path, help="ground-truth file, or a folder holding ground_truth.json")
    c.add_argument("--out", type=Path, required=True, help="point-tracks JSON to write")
    c.add_argument("--points", type=int, default=300,
                   help="rigs: about this many template points on a grid over the reference frame (default 300)")
    c.add_argument("--reference", default=None,
                   help="rigs: the frame the template points are placed on (default: the rig's rest frame)")
    c.add_argument("--force", action="store_true", help="replace an earlier point-tracks file of this command at --out")
    c.set_defaults(func=run_convert)
    w = s.add_parser("show", help="draw the points over frames (a contact sheet)")
    w.add_argument("truth", type=Path, help="ground-truth file, or a folder holding ground_truth.json")
    w.add_argument("--frames", type=Path, default=None,
                   help="the frames folder (default: frames/ beside the ground truth, else its own folder)")
    w.add_argument("--out", type=Path, required=True, help="PNG contact sheet to write")
    w.add_argument("--count", type=int, default=8, help="frames shown, spread over the sequence (default 8)")
    w.add_argument("--points", type=int, default=100, help="rigs: about this many template points (default 100)")
    w.add_argument("--size", type=int, default=256, help="each frame's longer side on the sheet in pixels (default 256)")
    w.set_defaults(func=run_show)
    return p


def _tracks(path: Path, points: int, reference: str | None = None):
    from dataclasses import replace

    from neuralpuppet.data.truth import load_truth, rig_tracks

    truth = load_truth(path)
    if truth.rig is None:
        return truth, truth.tracks
    rig = truth.rig
    if reference is not None:
        rig = replace(rig, reference_frame=rig.frame_names[rig.index(reference)])
    return truth, rig_tracks(rig, count=points)


def _written_by_convert(path: Path) -> bool:
    """A point-tracks file that `keypoints convert` wrote (it records what it was converted from)."""
    import json

    from neuralpuppet.data.truth import TRACKS_FORMAT

    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("format") == TRACKS_FORMAT and "converted_from" in doc


def _check_tracks_out(args) -> None:
    """``--out``: a new file, or with ``--force`` an earlier point-tracks file of this command;
    never a folder, the ground truth itself or anything else."""
    from neuralpuppet.errors import InputError
    from neuralpuppet.utils.io import refuse_inputs

    out: Path = args.out
    if out.is_dir():
        raise InputError(f"{out}: --out is a folder; give the point-tracks JSON file to write")
    truth = args.truth / "ground_truth.json" if args.truth.is_dir() else args.truth
    refuse_inputs(out, [truth], "keypoints convert")
    if out.exists():
        if not args.force:
            raise InputError(f"{out}: exists (use --force to replace an earlier point-tracks file)")
        if not _written_by_convert(out):
            raise InputError(f"{out}: exists and was not written by `neuralpuppet keypoints convert`; --force "
                             "replaces only an earlier point-tracks file: choose another --out")


def run_convert(args) -> int:
    from neuralpuppet.errors import InputError
    from neuralpuppet.utils.io import write_json

    _check_tracks_out(args)
    if args.points < 1:
        raise InputError(f"--points must be at least 1, got {args.points}")
    truth, tr = _tracks(args.truth, args.points, args.reference)
    write_json(args.out, tr.to_json())
    seen = tr.visible.sum(0)
    print(f"{truth.path}: {truth.kind}; wrote {args.out}: {len(tr.names)} points over {len(tr.frames)} frames, "
          f"visible in {100 * tr.visible.mean():.1f} % of (frame, point) pairs "
          f"(every point in {int(seen.min())} to {int(seen.max())} frames)", file=sys.stderr)
    return 0


def _frame_folder(truth, given: Path | None) -> Path:
    if given is not None:
        return given
    base = truth.path.parent
    return base / "frames" if (base / "frames").is_dir() else base


def run_show(args) -> int:
    import numpy as np
    from PIL import Image, ImageDraw

    from neuralpuppet.utils.images import contact_sheet
    from neuralpuppet.errors import InputError
    from neuralpuppet.utils.io import read_image, refuse_inputs, write_image

    if args.count < 1 or args.size < 16:
        raise InputError("--count must be at least 1 and --size at least 16")
    if args.out.is_dir():
        raise InputError(f"{args.out}: --out is a folder; give the contact sheet's file name (PNG)")
    truth, tr = _tracks(args.truth, args.points)
    folder = _frame_folder(truth, args.frames)
    refuse_inputs(args.out, [truth.path, *(folder / f for f in tr.frames)], "keypoints show")
    annotated = [i for i in range(len(tr.frames)) if np.isfinite(tr.xy[i]).any()]
    if not annotated:
        raise InputError(f"{truth.path}: no frame has an annotated point")
    pick = [annotated[int(round(j))] for j in np.linspace(0, len(annotated) - 1, min(args.count, len(annotated)))]
    # one colour per part (or per point when parts are unknown)
    groups = [p if p is not None else n for n, p in zip(tr.names, tr.parts)]
    uniq = list(dict.fromkeys(groups))
    rng = np.random.default_rng(0)
    palette = {g: tuple(int(c) for c in rng.integers(40, 230, 3)) for g in uniq}
    tiles, labels = [], []
    for i in pick:
        path = folder / tr.frames[i]
        if not path.is_file():
            raise InputError(f"{path}: frame of the ground truth not found (pass --frames where the frames are)")
        rgba = read_image(path, "RGBA")
        im = Image.new("RGBA", (rgba.shape[1], rgba.shape[0]), (255, 255, 255, 255))
        im.alpha_composite(Image.fromarray(rgba))
        k = args.size / max(im.size)
        im = im.convert("RGB").resize((max(1, round(im.size[0] * k)), max(1, round(im.size[1] * k))), Image.LANCZOS)
        d = ImageDraw.Draw(im)
        r = max(1.5, args.size / 128)
        for j, g in enumerate(groups):
            x, y = tr.xy[i, j] * k
            if not (np.isfinite(x) and np.isfinite(y)):
                continue
            box = (x - r, y - r, x + r, y + r)
            if tr.visible[i, j]:
                d.ellipse(box, fill=palette[g], outline=(0, 0, 0))
            else:
                d.ellipse(box, outline=palette[g])
        tiles.append(np.asarray(im))
        labels.append(f"{tr.frames[i]} {int(tr.visible[i].sum())}/{len(tr.names)} visible")
    write_image(args.out, contact_sheet(tiles, labels=labels))
    print(f"{truth.path}: {truth.kind}, {len(tr.names)} points; drew {len(pick)} frames into {args.out} "
          "(filled: visible, ring: hidden)", file=sys.stderr)
    return 0
