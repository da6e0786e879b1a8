"""The flow baselines alone on a procedural character (no training): the bar ours must clear.

A synth character (``--frames`` frames at ``--size``) is written to a temporary folder and
loaded as a run would load it (content-fitted canvas), split 70/30 as a run splits it, and
on its test frames:

* Table 1: L2 / MSE / PSNR of the unwarped reference frame, and of the reference warped to
  each test frame with OpenCV DIS and TV-L1 flow (and the ratio to the unwarped L2);
* Table 2: PCK between ordered pairs of test frames (at most ``--pair-limit``) of the
  flow A -> B, and of "no motion", on dense character points and on named keypoints.

    .venv/bin/python benchmarks/flow_baselines.py [--size 128] [--frames 70] [--json]

Runs on one thread (torch, OpenCV); TV-L1 dominates (about 2 s a 128 x 128 pair).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--frames", type=int, default=70)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--effects", default="", help="synth effects, e.g. shading,redraw")
    ap.add_argument("--pair-limit", type=int, default=100)
    ap.add_argument("--methods", default="dis,tvl1")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cv2.setNumThreads(1)

    from neuralpuppet.data.frames import load_frames, normalize_frame
    from neuralpuppet.data.split import split_indices
    from neuralpuppet.data.synth import SynthConfig, load_ground_truth, parse_effects, synthesize, write_character
    from neuralpuppet.eval import tables as T
    from neuralpuppet.eval.baselines import flow as F

    methods = [m for m in args.methods.split(",") if m]
    out = {"size": args.size, "frames": args.frames, "seed": args.seed, "effects": args.effects, "timing_s": {}}
    with tempfile.TemporaryDirectory() as tmp:
        char = synthesize(SynthConfig(frames=args.frames, size=args.size, seed=args.seed,
                                      effects=parse_effects(args.effects)))
        folder = write_character(char, Path(tmp) / "char")
        fs = load_frames(folder / "frames", canvas_size=args.size)
        gt = load_ground_truth(folder)
        _, test = split_indices(len(fs), seed=0)
        truth = fs.images[test]
        ref, _, _ = normalize_frame(char.reference, fs.transform, fs.background)
        recon = {"reference": np.broadcast_to(ref, truth.shape).copy()}
        for m in methods:
            t0 = time.perf_counter()
            recon[m] = F.reconstruct_from_reference(ref, truth, m)
            out["timing_s"][f"{m}_reconstruction"] = time.perf_counter() - t0
        per = {k: T.l2_metrics(v, truth) for k, v in recon.items()}
        ref_l2 = float(per["reference"]["l2"].mean())
        out["table1"] = {k: T.summarize_l2(v, ref_l2) for k, v in per.items()}

        pairs = T.select_pairs(len(test), args.pair_limit, 0)
        sets = {"dense": T.dense_pairs(gt, test, pairs, fs.transform, args.size),
                "keypoints": T.keypoint_pairs(gt, test, pairs, fs.transform)}
        carriers = {"identity": lambda a, b, p: p}
        for m in methods:
            t0 = time.perf_counter()
            flows = {(a, b): F.dense_flow(truth[a], truth[b], m) for a, b in pairs}
            out["timing_s"][f"{m}_pair_flow"] = time.perf_counter() - t0
            carriers[m] = (lambda fl: lambda a, b, p: F.correspond_flow(None, None, p, flow=fl[(a, b)]))(flows)
        out["pairs"] = len(pairs)
        out["test_frames"] = len(test)
        out["table2"] = {k: {name: T.pair_pck(pp, c, args.size) for name, pp in sets.items()}
                         for k, c in carriers.items()}

    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"synth character: {args.frames} frames at {args.size} x {args.size}, seed {args.seed}, "
          f"effects '{args.effects}'; {len(test)} test frames, {len(pairs)} ordered pairs")
    print(f"{'Table 1':28s} {'L2':>9s} {'ratio':>7s} {'MSE':>8s} {'PSNR':>7s}")
    for k, r in out["table1"].items():
        print(f"{k:28s} {r['l2']:9.1f} {r['l2_ratio']:7.3f} {r['mse']:8.1f} {r['psnr']:7.2f}")
    print(f"{'Table 2 (PCK %)':28s} {'dense@.1':>9s} {'@.05':>7s} {'@.025':>7s} {'kp@.1':>7s} {'@.05':>7s} {'@.025':>7s}")
    for k, r in out["table2"].items():
        d, kp = r["dense"], r["keypoints"]
        print(f"{k:28s} {100 * d['pck@0.1']:9.1f} {100 * d['pck@0.05']:7.1f} {100 * d['pck@0.025']:7.1f} "
              f"{100 * kp['pck@0.1']:7.1f} {100 * kp['pck@0.05']:7.1f} {100 * kp['pck@0.025']:7.1f}")
    print("timing (s): " + ", ".join(f"{k} {v:.1f}" for k, v in out["timing_s"].items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
