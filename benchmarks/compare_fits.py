"""Two runs' default fits of the same frames, side by side: a picture for an A/B.

    .venv/bin/python benchmarks/compare_fits.py RUN_A RUN_B --frames dance_006.png,dance_008.png \
        --labels "before,after" --out docs/images/brawler_spin.png

Each row: the frame, run A's rendered fit, run B's rendered fit (the default test-time fit of
every command, :func:`neuralpuppet.pipeline.render_fits`, of the named frames in batches of 16,
as ``evaluate`` fits its test frames; a frame's batch mates differ from evaluate's, so a
near-tie may fall the other way there). Both runs must be of the same frames.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2


def fitted(run: Path, names: list[str]):
    """(frames, renders) as (n, S, S, 3) uint8 for the named frames of ``run``."""
    from neuralpuppet.data.frames import to_tensor
    from neuralpuppet.data.split import read_manifest
    from neuralpuppet.errors import InputError
    from neuralpuppet.eval.evaluate import load_run_frames
    from neuralpuppet.pipeline import Pipeline, render_fits
    from neuralpuppet.utils.images import to_uint8

    model = Pipeline(run, device="cpu").model
    fs = load_run_frames(read_manifest(run))
    missing = [n for n in names if n not in fs.names]
    if missing:
        raise InputError(f"{run}: has no frame named {missing[0]}")
    idx = [fs.names.index(n) for n in names]
    images, masks = to_tensor(fs)
    rendered, _ = render_fits(model, images[idx], masks[idx])
    return fs.images[idx], to_uint8(rendered)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_a", type=Path)
    ap.add_argument("run_b", type=Path)
    ap.add_argument("--frames", required=True, help="comma-separated frame names")
    ap.add_argument("--labels", default="run A,run B")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--scale", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    import torch

    from neuralpuppet.utils.images import contact_sheet
    from neuralpuppet.utils.io import write_image

    torch.set_num_threads(args.threads)
    names = [n.strip() for n in args.frames.split(",") if n.strip()]
    frames, a = fitted(args.run_a, names)
    _, b = fitted(args.run_b, names)
    label_a, label_b = (args.labels.split(",") + ["run A", "run B"])[:2]
    big = [cv2.resize(im, None, fx=args.scale, fy=args.scale, interpolation=cv2.INTER_NEAREST)
           for i in range(len(names)) for im in (frames[i], a[i], b[i])]
    labels = [t for n in names for t in (n, label_a, label_b)]
    sheet = contact_sheet(big, columns=3, labels=labels)
    write_image(args.out, sheet)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
