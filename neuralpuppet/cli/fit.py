"""`neuralpuppet fit`: apply a trained run to frames: fitted vertices, renderings, overlays."""

from __future__ import annotations

import argparse
import re
import sys
import warnings
from pathlib import Path


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("fit", help="fit a trained puppet to frames (vertices JSON, renderings, wireframes)",
                       description="Fit the trained puppet of RUN to each IMAGE (v = D(E(x))): writes fit.json "
                       "(vertices in canvas and original pixels), the rendering with alpha, the generated frame "
                       "when the run has a refinement stage, a wireframe over the input, and a contact sheet.")
    p.add_argument("run", type=Path, help="run folder from `neuralpuppet train`")
    p.add_argument("images", type=Path, nargs="+", help="frames to fit (PNG, JPEG, WebP)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--refine-steps", type=int, default=0, help="test-time refinement steps (0: network only)")
    p.add_argument("--refine", choices=("z", "vertices"), default="z", help="what test-time refinement optimises")
    p.add_argument("--device", default="cpu")
    p.set_defaults(func=run)
    return p


def _safe_name(path: Path, i: int) -> str:
    return f"{i:04d}_" + re.sub(r"[^A-Za-z0-9._-]+", "_", path.stem)[:60]


def run(args) -> int:
    import numpy as np
    import torch

    from neuralpuppet.data.contact import contact_sheet
    from neuralpuppet.data.frames import FrameWarning, load_frames, to_tensor
    from neuralpuppet.deform.preview import fit_panels, to_uint8
    from neuralpuppet.errors import InputError
    from neuralpuppet.pipeline import Pipeline
    from neuralpuppet.utils.io import write_image, write_json

    pipe = Pipeline(args.run, device=args.device)
    model = pipe.model
    S = model.canvas_size
    src_size = tuple(model.puppet.image_size)
    bg255 = tuple(int(round(c * 255)) for c in model.background)
    args.out.mkdir(parents=True, exist_ok=True)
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
        out = pipe(x, m, refine_steps=args.refine_steps) if args.refine_steps else pipe(x, m)
        verts = out.vertices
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
        labels += [f"{path.name}", "rendered", "wireframe"]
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
        })
    write_json(args.out / "fit.json", {"run": str(args.run), "refine_steps": args.refine_steps, "frames": records})
    write_image(args.out / "sheet.png", contact_sheet(tiles, columns=3, labels=labels))
    print(f"fitted {len(records)} frame(s): {args.out / 'fit.json'}, {args.out / 'sheet.png'}", file=sys.stderr)
    return 0
