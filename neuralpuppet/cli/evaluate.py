"""`neuralpuppet evaluate`: the paper's Tables 1 and 2 for a trained run, with pictures."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from neuralpuppet.cli.options import add_device_option, add_out_folder, add_run_argument, claim_out_folder, run_inputs

from neuralpuppet.deform.fit_settings import add_fit_options


def add_parser(sub) -> argparse.ArgumentParser:
    from neuralpuppet.eval.evaluate import EvalSettings

    d = EvalSettings()  # the defaults, written once there
    p = sub.add_parser("evaluate", help="reconstruction (Table 1) and correspondence (Table 2) against baselines",
                       description="Evaluate RUN on its test split: L2 / MSE / PSNR of the test frames' "
                       "reconstructions (ours rendered and generated, the unwarped reference frame, the reference "
                       "warped by DIS and TV-L1 optical flow, a deforming autoencoder trained on the same frames), "
                       "and, with ground truth, PCK of correspondences between test-frame pairs. Writes "
                       "REPORT/report.md, a self-contained REPORT/report.html and REPORT/results.json.")
    add_run_argument(p)
    p.add_argument("--frames", type=Path, default=None, help="the run's frames, if they moved since training")
    p.add_argument("--ground-truth", type=Path, default=None,
                   help="ground truth: point tracks JSON, COCO keypoints JSON, a rig's ground_truth.json (gbot or "
                   "brawler style) or a synth character folder (default: ground_truth.json in the frames folder or "
                   "its parent)")
    add_out_folder(p, "report folder")
    p.add_argument("--json", action="store_true", help="also print results.json to stdout")
    p.add_argument("--dae-steps", type=int, default=None, help="DAE training steps (default: the run's deformation steps)")
    p.add_argument("--dae-seconds", type=float, default=None, help="cap on DAE training time in seconds")
    p.add_argument("--no-dae", action="store_true", help="skip the deforming-autoencoder baseline")
    p.add_argument("--flow", default=",".join(d.flow_methods),
                   help=f"flow baselines, comma-separated: dis, tvl1 (default {','.join(d.flow_methods)})")
    p.add_argument("--pair-limit", type=int, default=d.pair_limit,
                   help=f"at most this many test-frame pairs for Table 2 (default {d.pair_limit})")
    add_fit_options(p)
    p.add_argument("--keep-duplicates", action="store_true",
                   help="also score test frames that copy a training frame or another test frame (left out by default)")
    p.add_argument("--template-points", type=int, default=d.template_points,
                   help=f"rigs: about this many template points on the reference frame (default {d.template_points})")
    p.add_argument("--seed", type=int, default=d.seed, help=f"seed of the DAE and of the pair sample (default {d.seed})")
    add_device_option(p)
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(func=run)
    return p


def eval_settings(args):
    """The :class:`~neuralpuppet.eval.evaluate.EvalSettings` of the parsed flags."""
    from neuralpuppet.eval.evaluate import EvalSettings

    flows = tuple(m.strip() for m in args.flow.split(",") if m.strip())
    return EvalSettings(flow_methods=flows, dae=not args.no_dae, dae_steps=args.dae_steps,
                        dae_seconds=args.dae_seconds, pair_limit=args.pair_limit, pair_seed=args.seed,
                        fit_mode=args.fit_mode, fit_steps=args.fit_steps, keep_duplicates=args.keep_duplicates,
                        template_points=args.template_points, seed=args.seed, device=args.device)


def run(args) -> int:
    from neuralpuppet.cli.train import _check_device
    from neuralpuppet.eval.report import evaluate_run, write_report

    _check_device(args.device)
    from neuralpuppet.deform.fit_settings import fit_settings
    from neuralpuppet.errors import InputError

    fit_settings(args)  # --fit-mode / --fit-steps
    for flag, value in (("--dae-steps", args.dae_steps), ("--pair-limit", args.pair_limit),
                        ("--template-points", args.template_points), ("--dae-seconds", args.dae_seconds)):
        if value is not None and not value > 0:  # NaN fails too
            raise InputError(f"{flag} must be positive, got {value}")
    claim_out_folder(args, "report", [*run_inputs(args.run), args.frames, args.ground_truth])
    ev = evaluate_run(args.run, frames=args.frames, ground_truth=args.ground_truth, settings=eval_settings(args),
                      progress=not args.quiet)
    paths = write_report(ev, args.out)
    if args.json:
        print(json.dumps(ev.results, indent=1))
    s = ev.results["summary"]
    msg = ", ".join(f"{k} {v:.0f}" for k, v in s["l2"].items())
    print(f"L2 of the {len(ev.names)} test frames: {msg}", file=sys.stderr)
    for key, title in (("reference_pck@0.05", "reference -> frame"), ("pair_pck@0.05", "between test pairs")):
        if s.get(key):
            print(f"PCK@0.05 {title}: " + ", ".join(f"{k} {100 * v:.1f}%" for k, v in s[key].items() if v is not None),
                  file=sys.stderr)
    print(f"report: {paths['report.md']}, {paths['report.html']}, {paths['results.json']}", file=sys.stderr)
    return 0
