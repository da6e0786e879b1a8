"""Deformation network quality and training time (issue 5) on a procedural character.

The issue names gbot; its data set is not on this machine, so the same figures are measured
on a procedural character from ``neuralpuppet synth`` (exact per-part ground truth, limbs
that move further than their own width, global translation / rotation / scale), at 128 x 128
with the paper's 70/30 split. Reported on the test frames, against the ground truth:

- ``vertex_error_pct``: mean distance of the template points (puppet vertices carried to each
  frame by the true per-part maps) to the fitted vertices, in % of the image size;
- ``pck_005``: fraction of template points within 0.05 * L (L = max(W, H));
- ``iou``: IoU of the rendered coverage R(V, F, I^1) with the true mask;
- ``train_seconds``: wall-clock training time;
- ``pair_pck_005``: PCK of correspondences between pairs of test frames through the template;

and the same for the rest pose (``rest_``, no deformation), for direct per-frame optimisation
of the vertices with the same losses and schedule (``direct_``, no network), and for the
network followed by the test-time fit of z (``ttr_``), of the vertices (``ttrv_``) and by
the limb search with vertex steps (``search_``, :mod:`neuralpuppet.deform.search`).

    .venv/bin/python benchmarks/deform_synth.py [--json] [--steps 3000] [--frames 80] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from neuralpuppet.data.frames import load_frames, to_tensor
from neuralpuppet.data.split import read_manifest
from neuralpuppet.data.synth import SynthConfig, parse_effects, synthesize, write_character
from neuralpuppet.deform.fit import fit_frames
from neuralpuppet.deform.losses import LossWeights
from neuralpuppet.deform.model import DeformConfig
from neuralpuppet.deform.train import TrainConfig, train_deformation
from neuralpuppet.eval.template import evaluate_template_fit, gt_vertices
from neuralpuppet.puppet.build import BuildSettings


def direct_optimisation(model, x, m, steps: int, lr: float = 2e-3) -> torch.Tensor:
    """Per-frame optimisation of the vertices from the rest pose, same losses and coarse-to-fine schedule."""
    v = model.rest_pose(len(x)).requires_grad_(True)
    opt = torch.optim.Adam([v], lr=lr)
    for i in range(steps):
        terms = model.loss(v, x, m, progress=i / steps)
        opt.zero_grad()
        (terms.total * len(x)).backward()
        opt.step()
    return v.detach()


def measure(model, verts: torch.Tensor, truth: np.ndarray, masks: torch.Tensor, S: int) -> dict:
    with torch.no_grad():
        cov = model.render(verts).mask[:, 0].numpy()
    faces, part = model.puppet.faces, model.puppet.vertex_part
    return evaluate_template_fit(verts.numpy() * S, truth, faces, part, S, cov, masks[:, 0].numpy())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--frames", type=int, default=80)
    ap.add_argument("--seed", type=int, default=0, help="character seed")
    ap.add_argument("--effects", default="", help="synth effects (e.g. shading,redraw)")
    ap.add_argument("--no-global-motion", action="store_true",
                    help="strictly rigid parts (a rigged puppet like gbot); by default each frame also gets a small "
                    "global translation, rotation and scale, and scale is not a rigid motion of the puppet")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--edge-length", type=float, default=8.0)
    ap.add_argument("--no-part-rigid", action="store_true")
    ap.add_argument("--search-at", default="0.3,0.5,0.7",
                    help="limb search during training at these fractions ('none': the paper's training alone)")
    ap.add_argument("--pose-augment", type=int, default=TrainConfig.pose_augment,
                    help="pose-augmentation frames per step (0: off)")
    ap.add_argument("--mask-weight", type=float, default=1.0)
    ap.add_argument("--direct-steps", type=int, default=400)
    ap.add_argument("--ttr-steps", type=int, default=30)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="keep the run here (default: a temporary folder)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    S = args.size
    # random phases: no test pose repeats a training pose
    char = synthesize(SynthConfig(frames=args.frames, size=S, seed=args.seed, effects=parse_effects(args.effects),
                                  global_motion=not args.no_global_motion, random_phases=True))
    puppet = char.build_puppet(BuildSettings(target_edge_px=args.edge_length))
    run_dir = args.out or Path(tempfile.mkdtemp(prefix="deform_synth_")) / "run"
    # the character goes to disk beside the run, so the run's manifest points at real frames and
    # `neuralpuppet evaluate RUN` (Tables 1 and 2, ground truth found beside the frames) works on it
    char_dir = write_character(char, run_dir.parent / "character", force=True)
    frames = load_frames(char_dir / "frames", canvas_size=S)
    # (N, V, 2) true vertices in canvas pixels (frames are fitted into the canvas by one transform)
    truth_all = gt_vertices(puppet.vertices, puppet.vertex_part, char.affines, frames.transform)
    search_at = () if args.search_at.strip().lower() == "none" else tuple(float(f) for f in args.search_at.split(","))
    tc = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, preview_every=max(1, args.steps // 6),
                     checkpoint_every=max(1, args.steps // 6), search_at=search_at,
                     pose_augment=args.pose_augment)
    mc = DeformConfig(canvas_size=S, part_rigid=not args.no_part_rigid)
    res = train_deformation(puppet, frames, run_dir, mc, tc, LossWeights(mask=args.mask_weight),
                            frames_source=str(char_dir / "frames"), frames_load={"canvas_size": S},
                            progress=not args.json)
    model = res.model
    test = read_manifest(run_dir).test  # the run's own (honest) split
    x, m = to_tensor(frames)
    x, m = x[test], m[test]
    truth = truth_all[test]
    out = {"character": f"synth seed {args.seed}, {args.frames} frames, {S} px, effects: {args.effects or 'none'}, "
                        f"global motion: {'off' if args.no_global_motion else 'on'}",
           "vertices": puppet.num_vertices, "triangles": puppet.num_faces, "test_frames": int(len(test)),
           "steps": args.steps, "search_at": list(search_at), "pose_augment": args.pose_augment,
           "threads": torch.get_num_threads(), "train_seconds": res.train_seconds}
    rows = {}
    rest = model.rest_pose(len(x))
    rows["rest_"] = measure(model, rest, truth, m, S)
    rows[""] = measure(model, fit_frames(model, x, m).vertices, truth, m, S)
    t = time.perf_counter()
    rows["ttr_"] = measure(model, fit_frames(model, x, m, fit_steps=args.ttr_steps, fit_mode="z").vertices, truth, m, S)
    out["ttr_seconds_per_frame"] = (time.perf_counter() - t) / len(x)
    rows["ttrv_"] = measure(model, fit_frames(model, x, m, fit_steps=args.ttr_steps, fit_mode="vertices").vertices, truth, m, S)
    t = time.perf_counter()
    rows["search_"] = measure(model, fit_frames(model, x, m, fit_steps=args.ttr_steps, fit_mode="search").vertices,
                              truth, m, S)
    out["search_seconds_per_frame"] = (time.perf_counter() - t) / len(x)
    t = time.perf_counter()
    rows["direct_"] = measure(model, direct_optimisation(model, x, m, args.direct_steps), truth, m, S)
    out["direct_seconds_per_frame"] = (time.perf_counter() - t) / len(x)
    for prefix, r in rows.items():
        for k in ("vertex_error_pct", "pck_005", "iou", "pair_pck_005", "pck_01", "pck_0025", "pair_pck_01", "pair_pck_0025"):
            if k in r:
                out[prefix + k] = r[k]
    out["run_dir"] = str(run_dir)
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{out['character']}; {out['vertices']} vertices; {out['test_frames']} test frames; "
              f"{args.steps} steps in {res.train_seconds:.0f} s")
        print(f"{'method':<28}{'vertex err %':>13}{'PCK@0.05':>10}{'IoU':>8}{'pair PCK@0.05':>15}")
        names = {"rest_": "rest pose", "": "network", "ttr_": f"network + {args.ttr_steps} z steps",
                 "ttrv_": f"network + {args.ttr_steps} vertex steps",
                 "search_": f"network + limb search ({args.ttr_steps} steps)", "direct_": f"direct ({args.direct_steps} steps)"}
        for prefix, name in names.items():
            print(f"{name:<28}{out[prefix + 'vertex_error_pct']:>13.2f}{out[prefix + 'pck_005']:>10.3f}"
                  f"{out[prefix + 'iou']:>8.3f}{out.get(prefix + 'pair_pck_005', float('nan')):>15.3f}")
        print(f"run folder (previews, losses.png): {run_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
