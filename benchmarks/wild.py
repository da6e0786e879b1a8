"""Characters in the wild (issue 9, paper 4.4) on a procedural character.

gbot is not on this machine, so one procedural character (``neuralpuppet synth``, exact
per-part ground truth) is trained, with the same steps and settings, in these cases:

- ``plain``: plain background, the plain loss (Eq. 4 + the mask term with the true masks):
  the reference;
- ``clutter_masked``: cluttered background, the in-the-wild loss (Eq. 10 + Eq. 11, no mask
  term: the frames' masks are unknown in the wild);
- ``clutter_plain``: the same cluttered frames, the plain loss (Eq. 4, no mask term): should fail;
- ``photo_masked``, ``photo_plain``: the same, over a photographic-looking background;
- ``moving_boxes`` / ``moving_track``: the character pasted at a moving offset into a 2x
  larger photographic-looking frame, cropped with the known boxes (a boxes file) or with
  boxes found by tracking (OpenCV CSRT from a box drawn on frame 0), in-the-wild loss.

Reported on the test frames (paper's 70/30 split), in the ORIGINAL frames' pixels (the
fit mapped back through each crop's transform), relative to the character's canvas L = S:
``vertex_error_pct`` (mean template-point error, % of L), ``pck_005``, and ``iou`` of the
rendered coverage with the true mask where defined. A contact sheet shows fits composited
over the original frames.

    .venv/bin/python benchmarks/wild.py [--json] [--size 64] [--steps 600] [--frames 48] [--out DIR]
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

from neuralpuppet.utils.images import contact_sheet
from neuralpuppet.data.frames import CanvasTransform, FrameSet, to_tensor
from neuralpuppet.data.split import read_manifest, split_indices
from neuralpuppet.data.synth import SynthConfig, synth_frameset, synthesize
from neuralpuppet.deform.fit import fit_frames
from neuralpuppet.deform.losses import LossWeights
from neuralpuppet.deform.model import DeformConfig
from neuralpuppet.deform.train import TrainConfig, train_deformation
from neuralpuppet.eval.template import evaluate_template_fit, gt_vertices
from neuralpuppet.puppet.build import BuildSettings
from neuralpuppet.utils.io import write_image
from neuralpuppet.wild.crops import composite_into, crop_frame, crop_transforms, draw_points, track_boxes


def moving_footage(char, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The character pasted at a moving offset into 2S x 2S photographic-looking frames.

    Returns frames (N, 2S, 2S, 3) uint8, offsets (N, 2) int, true alpha (N, 2S, 2S) uint8.
    """
    from neuralpuppet.data.synth import _photo  # the synth's own photographic background

    N, S = len(char.frames), char.config.size
    rng = np.random.default_rng(seed + 1000)
    big = _photo(2 * S, rng).astype(np.float32) / 255.0
    t = np.arange(N) / max(1, N - 1)
    ox = np.rint(S / 2 * (1 + np.sin(2 * np.pi * 1.3 * t))).astype(int)
    oy = np.rint(S / 2 * (1 + 0.8 * np.sin(2 * np.pi * 0.7 * t + 1.0))).astype(int)
    frames = np.empty((N, 2 * S, 2 * S, 3), np.uint8)
    alpha = np.zeros((N, 2 * S, 2 * S), np.uint8)
    for n in range(N):
        img = big + rng.normal(0, 0.012, size=big.shape).astype(np.float32)
        c = char.character[n].astype(np.float32) / 255.0
        ys, xs = slice(oy[n], oy[n] + S), slice(ox[n], ox[n] + S)
        a = c[..., 3:]
        img[ys, xs] = c[..., :3] * a + img[ys, xs] * (1 - a)
        frames[n] = np.clip(np.rint(img * 255), 0, 255).astype(np.uint8)
        alpha[n, ys, xs] = char.character[n][..., 3]
    return frames, np.stack([ox, oy], 1), alpha


def crops_frameset(frames: np.ndarray, transforms: list[CanvasTransform]) -> FrameSet:
    S = transforms[0].canvas_size
    crops = np.stack([crop_frame(f, t) for f, t in zip(frames, transforms)])
    N = len(crops)
    return FrameSet(images=crops, masks=np.zeros((N, S, S), np.uint8), names=tuple(f"crop_{i:04d}" for i in range(N)),
                    transform=CanvasTransform(1.0, (0.0, 0.0), S), source_sizes=((S, S),) * N,
                    origins=((0, 0),) * N, mask_sources=("estimated",) * N, background=(0, 0, 0))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--edge-length", type=float, default=6.0)
    ap.add_argument("--cases", default="plain,clutter_masked,clutter_plain,photo_masked,photo_plain,moving_boxes,moving_track")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None, help="runs and the contact sheet go here (default: a temporary folder)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    S, N = args.size, args.frames
    out_dir = args.out or Path(tempfile.mkdtemp(prefix="wild_bench_"))
    out_dir.mkdir(parents=True, exist_ok=True)
    chars = {bg: synthesize(SynthConfig(frames=N, size=S, seed=args.seed, background=bg, random_phases=True))
             for bg in ("plain", "clutter", "photo")}
    base = chars["plain"]
    for bg, c in chars.items():
        if not np.allclose(c.affines, base.affines):
            raise SystemExit(f"synth: the {bg} character moves differently from the plain one")
    puppet = base.build_puppet(BuildSettings(target_edge_px=args.edge_length))
    truth_canvas = gt_vertices(puppet.vertices, puppet.vertex_part, base.affines)  # (N, V, 2) px of the S frame
    _, test = split_indices(N, seed=0)
    # no pose augmentation in any case: it is off in the wild (its renderings are over a plain
    # background), so the plain reference does without it too and only the loss differs
    tc = TrainConfig(steps=args.steps, batch_size=args.batch_size, preview_every=args.steps, checkpoint_every=args.steps,
                     pose_augment=0)
    mc = DeformConfig(canvas_size=S)
    wild_w = LossWeights(mask=0.0, masked=True)
    big, offsets, big_alpha = moving_footage(base, args.seed)
    truth_big = truth_canvas + offsets[:, None, :]

    def identity(n):
        return [CanvasTransform(1.0, (0.0, 0.0), S)] * n

    # moving-box crops: the known boxes, and boxes found by tracking a tight box drawn on frame 0
    box_file = np.concatenate([offsets, np.full((N, 2), S)], 1).astype(np.float64)
    a0 = base.alpha[0] >= 128
    ys, xs = np.nonzero(a0)
    tight0 = np.array([xs.min() + offsets[0, 0], ys.min() + offsets[0, 1], xs.max() - xs.min() + 1, ys.max() - ys.min() + 1], float)
    t0 = time.perf_counter()
    tr = track_boxes(list(big), tight0, tracker="csrt", on_lost="last")
    track_seconds = time.perf_counter() - t0
    # crop a fixed S x S square around the tracked box, placed as on frame 0
    shift = (tight0[:2] + tight0[2:] / 2) - (box_file[0, :2] + S / 2)
    centres = tr.boxes[:, :2] + tr.boxes[:, 2:] / 2 - shift
    box_track = np.concatenate([centres - S / 2, np.full((N, 2), S)], 1)
    track_err = float(np.abs(centres - (offsets + S / 2)).mean())

    cases = {
        "plain": (synth_frameset(chars["plain"]), LossWeights(), identity(N), chars["plain"].frames, truth_canvas, base.alpha),
        "clutter_masked": (synth_frameset(chars["clutter"]), wild_w, identity(N), chars["clutter"].frames, truth_canvas, base.alpha),
        "clutter_plain": (synth_frameset(chars["clutter"]), LossWeights(mask=0.0), identity(N), chars["clutter"].frames, truth_canvas, base.alpha),
        "photo_masked": (synth_frameset(chars["photo"]), wild_w, identity(N), chars["photo"].frames, truth_canvas, base.alpha),
        "photo_plain": (synth_frameset(chars["photo"]), LossWeights(mask=0.0), identity(N), chars["photo"].frames, truth_canvas, base.alpha),
    }
    for name, boxes in (("moving_boxes", box_file), ("moving_track", box_track)):
        ts = crop_transforms(boxes, S, margin=0.0)
        cases[name] = (crops_frameset(big, ts), wild_w, ts, big, truth_big, big_alpha)

    results = {"character": f"synth seed {args.seed}, {N} frames, {S} px; moving cases in {2 * S} px frames",
               "size": S, "frames": N, "steps": args.steps, "batch_size": args.batch_size, "test_frames": int(len(test)),
               "vertices": puppet.num_vertices, "threads": args.threads,
               "track_mean_centre_error_px": track_err, "track_lost_frames": list(tr.lost),
               "track_seconds": track_seconds, "cases": {}}
    tiles, labels = [], []
    show = test[:4]
    for name in [c for c in args.cases.split(",") if c]:
        frames, lw, ts, originals, truth, true_alpha = cases[name]
        res = train_deformation(puppet, frames, out_dir / name, mc, tc, lw, progress=False)
        if not np.array_equal(read_manifest(out_dir / name).test, test):
            raise SystemExit(f"{name}: the run's split is not the benchmark's (copies among the frames?)")
        model = res.model
        x, _ = to_tensor(frames)
        fit = fit_frames(model, x[test])
        with torch.no_grad():
            out = model.renderer(fit.vertices, S, background=None)
        pred_c = fit.vertices.numpy().astype(np.float64) * S  # canvas px
        pred = np.stack([ts[i].to_original(p) for i, p in zip(test, pred_c)])
        cov = out.mask[:, 0].numpy()
        pred_masks = None
        if originals.shape[1] == S:
            pred_masks = cov
        r = evaluate_template_fit(pred, truth[test], puppet.faces, puppet.vertex_part, S,
                                  pred_masks, None if pred_masks is None else true_alpha[test] / 255.0)
        row = {k: r[k] for k in ("vertex_error_pct", "pck_005", "pck_01", "pair_pck_005") if k in r}
        if "iou" in r:
            row["iou"] = r["iou"]
        row["train_seconds"] = res.train_seconds
        row["loss"] = {"masked": lw.masked, "mask": lw.mask}
        results["cases"][name] = row
        print(f"{name}: {row}", file=sys.stderr)
        rgba = out.rgba.permute(0, 2, 3, 1).numpy()
        for j, i in enumerate(show):
            k = int(np.nonzero(test == i)[0][0])
            comp = composite_into(originals[i], rgba[k] * 0.75, ts[i])
            comp = draw_points(comp, pred[k][::3], color=(255, 30, 30))
            tiles.append(comp if comp.shape[0] == 2 * S else np.kron(comp, np.ones((2, 2, 1), np.uint8)))
            labels.append(f"{name} #{i}")
    if tiles:
        sheet = contact_sheet(tiles, columns=len(show), labels=labels)
        write_image(out_dir / "wild_fits.png", sheet)
        results["contact_sheet"] = str(out_dir / "wild_fits.png")
    ref = results["cases"].get("plain")
    if ref:
        for name, row in results["cases"].items():
            row["error_ratio_to_plain"] = row["vertex_error_pct"] / max(ref["vertex_error_pct"], 1e-9)
            row["pck_ratio_to_plain"] = row["pck_005"] / max(ref["pck_005"], 1e-9)
    if args.json:
        print(json.dumps(results))
    else:
        print(f"{results['character']}; {puppet.num_vertices} vertices; {len(test)} test frames; {args.steps} steps, "
              f"batch {args.batch_size}, {args.threads} thread(s)")
        print(f"tracking: mean centre error {track_err:.2f} px, lost frames {list(tr.lost)}")
        print(f"{'case':<16}{'vertex err %':>13}{'PCK@0.05':>10}{'IoU':>8}{'x plain err':>12}{'train s':>9}")
        for name, row in results["cases"].items():
            print(f"{name:<16}{row['vertex_error_pct']:>13.2f}{row['pck_005']:>10.3f}{row.get('iou', float('nan')):>8.3f}"
                  f"{row.get('error_ratio_to_plain', float('nan')):>12.2f}{row['train_seconds']:>9.0f}")
        print(f"contact sheet: {results.get('contact_sheet')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
