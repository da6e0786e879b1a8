"""`neuralpuppet correspond`: carry points of one frame to another through the template (paper 4.3)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from neuralpuppet.cli.options import add_device_option, add_out_folder, add_run_argument, claim_out_folder, run_inputs
from neuralpuppet.deform.fit_settings import add_fit_options, fit_settings


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("correspond", help="matching points between two frames, through the fitted template",
                       description="Fit the puppet of RUN to A and B, locate each --points point of A on A's fit "
                       "(top-most part, barycentric coordinates) and carry it to B's fit. Writes correspond.png "
                       "(A | B with lines between matched points) and correspond.json; points outside the "
                       "character in A are reported as such.")
    add_run_argument(p)
    p.add_argument("a", type=Path, help="frame A")
    p.add_argument("b", type=Path, help="frame B")
    p.add_argument("--points", nargs="+", required=True, metavar="X,Y", help="points of A in A's pixels")
    add_out_folder(p, "output folder")
    p.add_argument("--json", action="store_true", help="also print the results as JSON on stdout")
    add_device_option(p)
    add_fit_options(p)
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    import cv2
    import numpy as np
    import torch

    from neuralpuppet.apps.correspond import correspond_frames
    from neuralpuppet.apps.images import load_run_image, upscale_factor
    from neuralpuppet.cli.deform import parse_point
    from neuralpuppet.utils.images import to_uint8
    from neuralpuppet.deform.stage import load_deformation_model
    from neuralpuppet.puppet.show import part_colours
    from neuralpuppet.utils.io import write_image, write_json

    pts = np.array([parse_point(t, "--points") for t in args.points])
    fit = fit_settings(args)
    claim_out_folder(args, "correspond", [*run_inputs(args.run), args.a, args.b])
    model = load_deformation_model(args.run, args.device)
    S = model.canvas_size
    ia, ib = load_run_image(model, args.a), load_run_image(model, args.b)
    pa = ia.to_canvas(pts, "--points point")
    pb, inside = correspond_frames(model, ia.image, ib.image, pa, fit=fit,
                                   masks=torch.cat([ia.mask, ib.mask]))
    k = upscale_factor(S)
    up = lambda t: np.ascontiguousarray(np.repeat(np.repeat(to_uint8(t)[0], k, 0), k, 1))  # noqa: E731
    left, right = up(ia.image), up(ib.image)
    gap = 8
    pic = np.concatenate([left, np.full((left.shape[0], gap, 3), 255, np.uint8), right], 1)
    cols = part_colours(max(len(pts), 1))
    off = S * k + gap
    q = lambda p, dx=0: (int(round(p[0] * k - 0.5)) + dx, int(round(p[1] * k - 0.5)))  # noqa: E731
    for i, (a, b, ok) in enumerate(zip(pa, pb, inside)):
        c = tuple(int(v) for v in cols[i])
        if ok:
            cv2.line(pic, q(a), q(b, off), c, 1, cv2.LINE_AA)
            cv2.circle(pic, q(b, off), 4, c, -1, cv2.LINE_AA)
            cv2.circle(pic, q(a), 4, c, -1, cv2.LINE_AA)
        else:
            x, y = q(a)
            cv2.line(pic, (x - 5, y - 5), (x + 5, y + 5), (220, 0, 0), 2, cv2.LINE_AA)
            cv2.line(pic, (x - 5, y + 5), (x + 5, y - 5), (220, 0, 0), 2, cv2.LINE_AA)
        cv2.putText(pic, str(i + 1), (q(a)[0] + 5, q(a)[1] - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4, c, 1, cv2.LINE_AA)
    write_image(args.out / "correspond.png", pic)
    pb_img = ib.to_original(np.nan_to_num(pb))
    records = []
    for i in range(len(pts)):
        rec = {"point": i + 1, "a_image_px": pts[i].tolist(), "a_canvas_px": pa[i].round(3).tolist(),
               "inside": bool(inside[i])}
        if inside[i]:
            rec.update(b_canvas_px=pb[i].round(3).tolist(), b_image_px=pb_img[i].round(3).tolist())
        else:
            rec.update(b_canvas_px=None, b_image_px=None, note="outside the character in A")
        records.append(rec)
    doc = {"run": str(args.run), "a": str(args.a), "b": str(args.b), "canvas_size": S, "points": records}
    write_json(args.out / "correspond.json", doc)
    if args.json:
        print(json.dumps(doc, indent=1))
    n_out = int((~inside).sum())
    print(f"{len(pts) - n_out} point(s) carried to {args.b.name}" + (f", {n_out} outside the character in "
          f"{args.a.name}" if n_out else "") + f"; wrote {args.out / 'correspond.png'}, {args.out / 'correspond.json'}",
          file=sys.stderr)
    return 0
