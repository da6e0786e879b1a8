"""`neuralpuppet deform`: user-constrained deformation (paper 4.2): drag points of a frame."""

from __future__ import annotations

import argparse
import re
import sys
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

_NUM = r"\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*"


def parse_point(text: str, flag: str = "--points") -> tuple[float, float]:
    """``"X,Y"`` -> (x, y); a malformed value raises InputError naming the flag."""
    from neuralpuppet.errors import InputError

    m = re.fullmatch(_NUM + "," + _NUM, text)
    if not m:
        raise InputError(f"{flag} {text!r}: expected X,Y in the image's pixels, e.g. 40,52")
    return float(m.group(1)), float(m.group(2))


def parse_drag(text: str) -> tuple[tuple[float, float], tuple[float, float]]:
    """``"X,Y:X2,Y2"`` -> ((x, y), (x2, y2))."""
    from neuralpuppet.errors import InputError

    parts = text.split(":")
    if len(parts) != 2:
        raise InputError(f"--drag {text!r}: expected X,Y:X2,Y2 (control point : target), e.g. 40,52:48,40")
    return parse_point(parts[0], "--drag"), parse_point(parts[1], "--drag")


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("deform", help="drag points of a frame: a plausible new pose from the learned manifold",
                       description="Fit the puppet of RUN to IMAGE (v = D(E(x))), pin each --drag control point to the "
                       "top-most part under it, and minimise L_user + alpha_1 L_reg + alpha_2 L_joints (Eq. 7-8) "
                       "over the latent z (Eq. 9) and, for comparison, directly over the vertices. Writes "
                       "result.png (RGBA), vertex_space.png, compare.png (original | latent | vertex space, with "
                       "arrows) and deform.json.")
    add_run_argument(p)
    p.add_argument("image", type=Path, help="the frame to deform")
    p.add_argument("--drag", action="append", required=True, metavar="X,Y:X2,Y2",
                   help="move the point X,Y of the image to X2,Y2 (image pixels); repeat for several points")
    add_out_folder(p, "output folder")
    p.add_argument("--steps", type=int, default=20,
                   help="most iterations of the latent solve (default 20; Gauss-Newton needs 2-8, give adam 50+)")
    p.add_argument("--optimizer", choices=("gauss-newton", "adam", "gd", "lbfgs"), default="gauss-newton",
                   help="latent solver: gauss-newton (default), adam, gd (Eq. 9 as printed), lbfgs")
    p.add_argument("--lr", type=float, default=None, help="step size (default 0.1 adam, 3e-4 gd, 1 lbfgs)")
    p.add_argument("--alpha-reg", type=float, default=25.0, help="alpha_1, weight of ARAP (default 25)")
    p.add_argument("--alpha-joints", type=float, default=50.0, help="alpha_2, weight of the joints (default 50)")
    p.add_argument("--arap-rest", choices=("rest", "start"), default="rest",
                   help="ARAP against the puppet's rest pose (as in training, default) or the fitted start pose")
    p.add_argument("--size", type=int, default=None, help="side of result.png / vertex_space.png (default the canvas)")
    add_device_option(p)
    add_fit_options(p)
    add_json_option(p)
    p.set_defaults(func=run)
    return p


def _arrows(img, starts, ends, scale, colour=(220, 30, 30)):
    import cv2
    import numpy as np

    out = np.ascontiguousarray(img.copy())
    for (x0, y0), (x1, y1) in zip(starts, ends):
        a = (int(round(x0 * scale - 0.5)), int(round(y0 * scale - 0.5)))
        b = (int(round(x1 * scale - 0.5)), int(round(y1 * scale - 0.5)))
        cv2.circle(out, a, max(3, scale), (255, 255, 255), -1, cv2.LINE_AA)
        cv2.circle(out, a, max(2, scale - 1), colour, -1, cv2.LINE_AA)
        cv2.arrowedLine(out, a, b, colour, max(1, scale // 2), cv2.LINE_AA, tipLength=0.2)
    return out


def run(args) -> int:
    import numpy as np
    import torch

    from neuralpuppet.apps.constrain import (constrained_deformation, control_positions, locate_controls,
                                             vertex_space_deformation)
    from neuralpuppet.apps.export import straight_rgba
    from neuralpuppet.apps.images import load_run_image, upscale_factor
    from neuralpuppet.utils.images import contact_sheet
    from neuralpuppet.utils.images import to_uint8
    from neuralpuppet.errors import InputError
    from neuralpuppet.deform.fit import fit_frames
    from neuralpuppet.pipeline import Pipeline
    from neuralpuppet.utils.io import write_image, write_json

    drags = [parse_drag(d) for d in args.drag]
    if args.steps < 0:
        raise InputError(f"--steps must be >= 0, got {args.steps}")
    if args.size is not None and not 32 <= args.size <= 2048:
        raise InputError(f"--size must lie in 32..2048, got {args.size}")
    claim_out_folder(args, "deform", [*run_inputs(args.run), args.image])
    pipe = Pipeline(args.run, device=args.device)
    model = pipe.model
    S = model.canvas_size
    size = args.size or S
    if not 32 <= size <= 2048:
        raise InputError(f"--size must lie in 32..2048, got {size}")
    img = load_run_image(model, args.image)
    src_px = np.array([d[0] for d in drags])
    dst_px = np.array([d[1] for d in drags])
    src = img.to_canvas(src_px, "--drag control point")
    dst = img.to_canvas(dst_px, "--drag target")
    # the controls are placed on the fit (as `neuralpuppet fit` draws it); the latent solve starts
    # from the latent nearest to it, the vertex-space solve from the fit itself
    fit = fit_frames(model, img.image, img.mask, settings=fit_settings(args))
    z0, v0 = fit.z, fit.vertices
    controls = locate_controls(model, v0[0], src, [f"({x:g}, {y:g}) of {args.image.name}" for x, y in src_px])
    targets = torch.as_tensor(dst / S, dtype=torch.float32, device=model.device)
    ours = constrained_deformation(model, z0, controls, targets, args.alpha_reg, args.alpha_joints, steps=args.steps,
                                   lr=args.lr, optimizer=args.optimizer, rest=args.arap_rest)
    flat = vertex_space_deformation(model, v0, controls, targets, args.alpha_reg, args.alpha_joints, rest=args.arap_rest)
    with torch.no_grad():
        for name, v in (("result", ours.vertices), ("vertex_space", flat.vertices)):
            write_image(args.out / f"{name}.png", straight_rgba(model.renderer(v, size, background=None).rgba)[0])
    gen = pipe.from_vertices(torch.cat([v0, ours.vertices, flat.vertices]))
    if gen.generated is not None:
        write_image(args.out / "result_generated.png", to_uint8(gen.generated[1:2])[0])
    shown = gen.generated if gen.generated is not None else gen.rendered
    k = upscale_factor(S)
    up = lambda a: np.repeat(np.repeat(a, k, 0), k, 1)  # noqa: E731
    panels = [_arrows(up(to_uint8(img.image)[0]), src, dst, k)]
    achieved = []
    for j, r in enumerate((ours, flat)):
        pos = r.positions.detach().cpu().numpy() * S
        achieved.append(pos)
        panels.append(_arrows(up(to_uint8(shown[j + 1:j + 2])[0]), src, dst, k))
    labels = ["input, drags", f"latent z (ours): {float(ours.distance_px.mean()):.1f} px off",
              f"vertex space: {float(flat.distance_px.mean()):.1f} px off"]
    write_image(args.out / "compare.png", contact_sheet(panels, columns=3, labels=labels))

    def method(r, pos):
        d = r.distance_px.detach().cpu().numpy()
        return {"achieved_canvas_px": pos.round(3).tolist(), "achieved_image_px": img.to_original(pos).round(3).tolist(),
                "distance_canvas_px": d.round(3).tolist(), "mean_distance_canvas_px": round(float(d.mean()), 3),
                "iterations": r.iterations, "milliseconds": round(1000 * r.seconds, 2),
                "energy": {k2: float(f"{v:.6g}") for k2, v in r.energy.items()},
                "vertices_canvas_px": (r.vertices[0].detach().cpu().numpy() * S).round(4).tolist()}

    start = control_positions(model.renderer.faces, controls, v0)[0].cpu().numpy() * S
    doc = {"run": str(args.run), "image": str(args.image), "canvas_size": S, "transform": img.transform.to_dict(),
           "alpha_reg": args.alpha_reg, "alpha_joints": args.alpha_joints, "arap_rest": args.arap_rest,
           "optimizer": args.optimizer, "units": "L_user in squared pixels of the 128 px reference canvas; L_reg, L_joints in NMR [-1, 1] coordinates",
           "controls_image_px": src_px.tolist(), "targets_image_px": dst_px.tolist(),
           "controls_canvas_px": src.round(3).tolist(), "targets_canvas_px": dst.round(3).tolist(),
           "controls_on_fit_canvas_px": start.round(3).tolist(),
           "latent": method(ours, achieved[0]), "vertex_space": method(flat, achieved[1])}
    write_json(args.out / "deform.json", doc)
    print(f"latent solve: {float(ours.distance_px.mean()):.2f} px from the targets (mean, canvas px) after "
          f"{ours.iterations} iterations in {1000 * ours.seconds:.0f} ms; vertex space: "
          f"{float(flat.distance_px.mean()):.2f} px in {1000 * flat.seconds:.0f} ms. Wrote {args.out / 'compare.png'}, "
          f"{args.out / 'result.png'}, {args.out / 'deform.json'}", file=sys.stderr)
    emit_json(args, {"command": "deform", "out": str(args.out), "files": written_files(args.out)})
    return 0
