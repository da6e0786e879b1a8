"""User-constrained deformation speed and accuracy (issue 8, paper section 4.2).

Trains a short run at 128 x 128 on the shipped demo character (or loads one with --run),
then, for each of several control-point sets on held-out frames, times one constrained solve
over the latent z (:func:`neuralpuppet.apps.constrain.constrained_deformation`, defaults:
Gauss-Newton, <= 20 iterations, early stop) and the paper's comparison, the same energy
solved over the vertices (:func:`vertex_space_deformation`, ARAP local-global). Reports the
median solve time and the mean distance of the control points to their targets (canvas
pixels at 128), plus, on the same cases, Adam on z (lr 0.1, <= 50 iterations) and the paper's
plain gradient descent (eta = 3e-4, 5 iterations).

    .venv/bin/python benchmarks/deform.py [--json] [--run RUN] [--steps 800] [--threads 1]

Timings are after a warm-up solve (the first solve of a process pays ~1 s of torch start-up);
on a shared machine they vary with the load of other processes.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch


def _train(out: Path, steps: int) -> Path:
    from neuralpuppet.cli import main
    from neuralpuppet.data.assets import demo_character_dir

    d = demo_character_dir()
    with contextlib.redirect_stdout(sys.stderr):  # keep stdout for --json
        return _train_quiet(main, d, out, steps)


def _train_quiet(main, d: Path, out: Path, steps: int) -> Path:
    if main(["puppet", "build", "--image", str(d / "reference.png"), "--parts", str(d / "parts"),
             "--out", str(out / "puppet")]) != 0:
        raise SystemExit("puppet build failed")
    if main(["train", "--puppet", str(out / "puppet"), "--frames", str(d / "frames"), "--out", str(out / "run"),
             "--size", "128", "--steps", str(steps), "--batch-size", "8", "--preview-every", str(steps),
             "--checkpoint-every", str(steps), "--quiet"]) != 0:
        raise SystemExit("training failed")
    return out / "run"


def _cases(model, images, test_idx):
    """Control-point sets: far ends of limbs and head, dragged 6 to 16 px."""
    from neuralpuppet.apps.constrain import locate_controls

    names = model.puppet.part_names
    S = model.canvas_size
    faces, fpart = model.puppet.faces, model.puppet.face_part
    specs = [(["arm_r_lower"], [[12, -10]]), (["leg_l"], [[-8, 6]]), (["head", "tail"], [[6, -4], [-8, -8]]),
             (["arm_l_lower"], [[-10, -6]]), (["leg_r", "arm_r_lower"], [[6, 4], [-6, -8]])]
    cases = []
    for n, (parts, shifts) in enumerate(specs):
        parts = [p for p in parts if p in names] or [names[-1]]
        i = int(test_idx[n % len(test_idx)])
        with torch.no_grad():
            z0 = model.network.encode(images[i:i + 1])
            v0 = model.network.decode(z0)
        vv = v0[0].numpy() * S
        pts = []
        for p in parts:
            f = np.nonzero(fpart == names.index(p))[0]
            c = vv[faces[f]].mean(1)
            pts.append(c[np.argmax(np.linalg.norm(c - c.mean(0), axis=1))])
        pts = np.asarray(pts)
        tg = torch.as_tensor((pts + np.asarray(shifts[:len(pts)], float)) / S, dtype=torch.float32)
        cases.append((z0, v0, locate_controls(model, v0[0], pts), tg))
    return cases


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--run", type=Path, default=None, help="a trained 128 x 128 run of the demo character")
    ap.add_argument("--steps", type=int, default=800, help="training steps when no --run (default 800, ~2-4 min)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")

    from neuralpuppet.apps.constrain import (
        constrained_deformation,
        control_positions,
        vertex_space_deformation,
    )
    from neuralpuppet.data.frames import to_tensor
    from neuralpuppet.data.split import read_manifest
    from neuralpuppet.deform.stage import load_deformation_model

    tmp = None
    run = args.run
    t0 = time.perf_counter()
    if run is None:
        tmp = tempfile.TemporaryDirectory(prefix="np-bench-")
        run = _train(Path(tmp.name), args.steps)
    train_s = time.perf_counter() - t0
    model = load_deformation_model(run)
    if model.canvas_size != 128:
        print(f"warning: the run's canvas is {model.canvas_size}, not 128", file=sys.stderr)
    manifest = read_manifest(run)
    images, _ = to_tensor(manifest.load_frames())
    cases = _cases(model, images, manifest.test)
    S = model.canvas_size
    faces = model.renderer.faces

    def measure(fn):
        fn(*cases[0])  # warm-up
        ms, px, its = [], [], []
        for c in cases:
            ts = []
            for _ in range(args.repeat):
                t = time.perf_counter()
                r = fn(*c)
                ts.append(time.perf_counter() - t)
            ms.append(1000 * float(np.median(ts)))
            px.append(float(r.distance_px.mean()))
            its.append(r.iterations)
        return float(np.median(ms)), float(np.mean(px)), ms, px, its

    start_px = [float(((control_positions(faces, c, v0)[0] - t).norm(dim=-1) * S).mean()) for _, v0, c, t in cases]
    ours = measure(lambda z0, v0, c, t: constrained_deformation(model, z0, c, t))
    adam = measure(lambda z0, v0, c, t: constrained_deformation(model, z0, c, t, optimizer="adam", steps=50))
    paper = measure(lambda z0, v0, c, t: constrained_deformation(model, z0, c, t, optimizer="gd", steps=5,
                                                                 min_improvement=0))
    user_only = measure(lambda z0, v0, c, t: constrained_deformation(model, z0, c, t, alpha_1=0, alpha_2=0))
    flat = measure(lambda z0, v0, c, t: vertex_space_deformation(model, v0, c, t))
    res = {
        "solve_ms": round(ours[0], 2), "constraint_px": round(ours[1], 3),
        "vertex_solve_ms": round(flat[0], 2), "vertex_constraint_px": round(flat[1], 3),
        "speedup": round(flat[0] / ours[0], 3),
        "start_px": round(float(np.mean(start_px)), 3),
        "adam_ms": round(adam[0], 2), "adam_constraint_px": round(adam[1], 3),
        "paper_gd_ms": round(paper[0], 2), "paper_gd_constraint_px": round(paper[1], 3),
        "user_only_constraint_px": round(user_only[1], 3),
        "per_case": {"start_px": np.round(start_px, 2).tolist(), "latent_px": np.round(ours[3], 2).tolist(),
                     "latent_ms": np.round(ours[2], 1).tolist(), "latent_iterations": ours[4],
                     "adam_px": np.round(adam[3], 2).tolist(), "adam_iterations": adam[4],
                     "vertex_px": np.round(flat[3], 2).tolist(), "vertex_ms": np.round(flat[2], 1).tolist(),
                     "vertex_iterations": flat[4], "user_only_px": np.round(user_only[3], 2).tolist()},
        "canvas": S, "vertices": model.puppet.num_vertices, "latent_dim": model.model_config.latent_dim,
        "threads": args.threads, "train_seconds": round(train_s, 1), "run": str(args.run) if args.run else None,
    }
    if args.json:
        print(json.dumps(res))
    else:
        print(f"{len(cases)} control-point sets at {S} x {S}, {model.puppet.num_vertices} vertices; start "
              f"{res['start_px']:.2f} px from the targets (mean)")
        print(f"latent z (Gauss-Newton):      {res['solve_ms']:7.1f} ms  {res['constraint_px']:6.2f} px")
        print(f"latent z (Adam, 50 it):       {res['adam_ms']:7.1f} ms  {res['adam_constraint_px']:6.2f} px")
        print(f"paper Eq. 9 (gd 3e-4, 5 it):  {res['paper_gd_ms']:7.1f} ms  {res['paper_gd_constraint_px']:6.2f} px")
        print(f"latent, alpha_1 = alpha_2 = 0: {'':7s}     {res['user_only_constraint_px']:6.2f} px (manifold reach)")
        print(f"vertex space (local-global):  {res['vertex_solve_ms']:7.1f} ms  {res['vertex_constraint_px']:6.2f} px")
        print(f"per case: {res['per_case']}")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
