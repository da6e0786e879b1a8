"""Inverse rendering with no network (issue 3, correctness 3).

From the rest pose, gradient descent on the vertex positions of the synthetic cartoon
puppet alone (coarse-to-fine image loss, ARAP and joint terms; see
``neuralpuppet.apps.inverse``) tries to recover each ground-truth frame of
``neuralpuppet.data.cartoon.FRAMES``, rendered at 128 x 128. Prints one line per frame
(mean / max vertex error in pixels, converged = mean < 1 px) or, with --json, one object.

    .venv/bin/python benchmarks/inverse_render.py [--cell 6] [--steps 400] [--frames a,b] [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from neuralpuppet.data.cartoon import FRAMES, limb_displacement, make_cartoon_puppet, pose_vertices
from neuralpuppet.apps.inverse import fit_vertices


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cell", type=float, default=6.0, help="triangle edge length in pixels (6: ~300 faces)")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--sigmas", default="12,6,3,1.5,0", help="blur schedule in pixels, coarse to fine")
    ap.add_argument("--frames", default=",".join(FRAMES))
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--threads", type=int, default=0, help="torch and numba threads (0: leave as is)")
    args = ap.parse_args(argv)
    if args.threads:
        import numba
        import torch

        numba.set_num_threads(args.threads)
        torch.set_num_threads(args.threads)
    p = make_cartoon_puppet(args.cell)
    sigmas = tuple(float(s) for s in args.sigmas.split(","))
    rows = {}
    for name in args.frames.split(","):
        angles, shift = FRAMES[name]
        gt = pose_vertices(p, angles, shift)
        moved = {part: limb_displacement(p, gt, part) for part in angles if part in ("arm_l", "arm_r", "leg_l", "leg_r")}
        t = time.perf_counter()
        res = fit_vertices(p, gt, size=args.size, steps=args.steps, sigmas=sigmas)
        rows[name] = {
            "initial_error_px": float(np.linalg.norm(p.vertices - gt, axis=1).mean()),
            "mean_error_px": res.mean_error_px,
            "max_error_px": res.max_error_px,
            "converged": res.mean_error_px < 1.0,
            "limb_moved_px_vs_width": {k: [round(d, 1), round(w, 1)] for k, (d, w) in moved.items()},
            "part_errors_px": {k: round(v, 3) for k, v in res.part_errors_px.items()},
            "seconds": time.perf_counter() - t,
        }
        if not args.json:
            r = rows[name]
            print(f"{name:22s} init {r['initial_error_px']:6.2f} px -> mean {r['mean_error_px']:6.3f} "
                  f"max {r['max_error_px']:6.2f} px  {'converged' if r['converged'] else 'NOT converged'}"
                  f"  moved/width {r['limb_moved_px_vs_width']}  ({r['seconds']:.0f} s)", flush=True)
    if args.json:
        print(json.dumps({"faces": int(p.num_faces), "size": args.size, "steps": args.steps, "frames": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
