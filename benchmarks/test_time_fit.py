"""Which test-time fit should be the default (issue 16, item 4): every mode on one trained run.

For a run trained on a character with ground truth (``benchmarks/real.py --work DIR`` leaves
``DIR/<character>/run``), ``neuralpuppet evaluate``'s measures of ours on the honest test
frames, for each test-time fit:

* the network alone, v = D(E(x)) (the paper);
* ``z``: Adam steps on the latent code (stays on the learned pose space);
* ``vertices``: Adam steps on the vertices;
* ``search``: the limb search (whole-character turns, free parts, limb turns), two rounds,
  each followed by vertex steps;

with the seconds per frame of each, and the unwarped reference's L2 (the same in every row).

    .venv/bin/python benchmarks/test_time_fit.py RUN [--modes net,z:30,vertices:30,search:30] [--json]

Runs on ``--threads`` torch threads (default 2: run it alone).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--modes", default="net,z:30,vertices:30,search:0,search:30")
    ap.add_argument("--ground-truth", type=Path, default=None)
    ap.add_argument("--pair-limit", type=int, default=100)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    from neuralpuppet.eval.evaluate import EvalSettings, evaluate_run

    rows = {}
    for mode in [m.strip() for m in args.modes.split(",") if m.strip()]:
        kind, _, steps = mode.partition(":")
        st = EvalSettings(flow_methods=(), dae=False, pair_limit=args.pair_limit,
                          fit_mode="none" if kind == "net" else kind, fit_steps=int(steps or 0))
        ev = evaluate_run(args.run, ground_truth=args.ground_truth, settings=st)
        r = ev.results
        tf = r.get("template_fit") or {}
        n = len(r["test_frames"])
        rows[mode] = {"seconds_per_frame": r["timing_s"]["ours_s"] / n, "l2_rendered": r["table1"]["rendered"]["l2"],
                      "l2_reference": r["table1"]["reference"]["l2"],
                      **{k: tf.get(k) for k in ("vertex_error_pct", "pck_01", "pck_005", "pck_0025", "pair_pck_01",
                                                "pair_pck_005", "pair_pck_0025", "iou")}}
        row = rows[mode]
        print(f"{mode:>12}: {row['seconds_per_frame']:.3f} s/frame, error {row['vertex_error_pct']:.2f} % of L, "
              f"PCK@0.05 {100 * row['pck_005']:.1f} / pairs {100 * row['pair_pck_005']:.1f}, "
              f"@0.025 {100 * row['pck_0025']:.1f} / {100 * row['pair_pck_0025']:.1f}, L2 {row['l2_rendered']:.0f} "
              f"(unwarped {row['l2_reference']:.0f}), IoU {row['iou']:.3f}", file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
