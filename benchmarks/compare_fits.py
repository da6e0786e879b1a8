"""Two runs' default fits of the same frames, side by side: a picture for an A/B.

    .venv/bin/python benchmarks/compare_fits.py RUN_A RUN_B --frames dance_006.png,dance_008.png \
        --labels "before,after" --out docs/images/brawler_spin.png

Each row: the frame, run A's rendered fit, run B's rendered fit (the default test-time fit of
every command, of the named frames fitted together in one batch; ``evaluate`` fits its test
frames in batches of 16, so a near-tie may fall the other way there). Both runs must be of the
same frames.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np


def fitted(run: Path, names: list[str]):
    """(frames, renders) as (n, S, S, 3) uint8 for the named frames of ``run``."""
    import torch

    from neuralpuppet.data.frames import to_tensor
    from neuralpuppet.data.split import read_manifest
    from neuralpuppet.deform.fit import fit_frames
    from neuralpuppet.errors import InputError
    from neuralpuppet.eval.evaluate import load_run_frames
    from neuralpuppet.pipeline import Pipeline
    from neuralpuppet.utils.images import to_uint8

    model = Pipeline(run, device="cpu").model
    fs = load_run_frames(read_manifest(run))
    missing = [n for n in names if n not in fs.names]
    if missing:
        raise InputError(f"{run}: has no frame named {missing[0]}")
    idx = [fs.names.index(n) for n in names]
    images, masks = to_tensor(fs)
    fit = fit_frames(model, images[idx], masks[idx])
    with torch.no_grad():
        rgb = model.render(fit.vertices).rgba[:, :3]
    return fs.images[idx], to_uint8(rgb)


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

    from neuralpuppet.utils.io import write_image

    torch.set_num_threads(args.threads)
    names = [n.strip() for n in args.frames.split(",") if n.strip()]
    frames, a = fitted(args.run_a, names)
    _, b = fitted(args.run_b, names)
    rows = [np.concatenate([frames[i], a[i], b[i]], 1) for i in range(len(names))]
    sheet = cv2.resize(np.concatenate(rows, 0), None, fx=args.scale, fy=args.scale, interpolation=cv2.INTER_NEAREST)
    side = frames.shape[1] * args.scale
    head = np.full((24, sheet.shape[1], 3), 255, np.uint8)
    for j, text in enumerate(["frame", *args.labels.split(",")[:2]]):
        cv2.putText(head, text, (4 + j * side, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    sheet = np.concatenate([head, sheet], 0)
    for i, n in enumerate(names):
        cv2.putText(sheet, n, (4, 24 + side * i + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    write_image(args.out, sheet)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
