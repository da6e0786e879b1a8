"""`neuralpuppet train`: fit the deformation network (and, with --stage refine/all, the refinement network)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from neuralpuppet.cli.frames import frame_warnings
from neuralpuppet.cli.options import (
    add_device_option,
    add_json_option,
    emit_json,
    written_files,
)

if TYPE_CHECKING:
    from neuralpuppet.deform.stage import DeformationModel


def _defaults():
    """The dataclasses' defaults, the one place they are written: the flags' defaults and help
    texts read them (no torch imported for that)."""
    from neuralpuppet.deform.config import DeformConfig, LossWeights, TrainConfig
    from neuralpuppet.refine.config import RefineConfig

    return DeformConfig(), LossWeights(), TrainConfig(), RefineConfig()


def _fractions_text(fractions) -> str:
    return ",".join(f"{f:g}" for f in fractions) or "none"


def add_parser(sub) -> argparse.ArgumentParser:
    model, loss, train, refine = _defaults()
    p = sub.add_parser("train", help="train the deformation (and refinement) networks on a character's frames",
                       description="Train the deformation network (paper 3.2) through the differentiable renderer "
                       "on the training split of FRAMES; --stage refine trains the appearance refinement "
                       "network (3.3) of an existing run, --stage all does both in order.")
    p.add_argument("--puppet", type=Path, help="puppet folder (from `neuralpuppet puppet build`); not needed with --resume or --stage refine")
    p.add_argument("--frames", type=Path, help="frames: a folder of images, a video / GIF, or a sprite sheet (with --sheet-grid)")
    p.add_argument("--out", type=Path, required=True, help="run folder (new or empty; an existing run with --resume or --stage refine)")
    p.add_argument("--stage", choices=("deform", "refine", "all"), default="deform",
                   help="which network to train: deform (default), refine, or all (both in order)")
    p.add_argument("--size", type=int, default=model.canvas_size,
                   help=f"square training canvas S (power of two, default {model.canvas_size})")
    p.add_argument("--steps", type=int, default=None,
                   help=f"optimisation steps of the deformation stage (default {train.steps})")
    p.add_argument("--refine-steps", type=int, default=None,
                   help=f"generator steps of the refinement stage (default {refine.steps})")
    p.add_argument("--critic-steps", type=int, default=None,
                   help=f"critic updates per generator step of the refinement stage, WGAN-GP's n_critic "
                        f"(default {refine.critic_steps})")
    p.add_argument("--batch-size", type=int, default=train.batch_size,
                   help=f"frames per optimisation step (default {train.batch_size})")
    p.add_argument("--lr", type=float, default=train.lr, help=f"Adam learning rate after warm-up (default {train.lr:g})")
    p.add_argument("--seed", type=int, default=train.seed,
                   help=f"seed of the weights, batches and split (default {train.seed})")
    p.add_argument("--latent-dim", type=int, default=model.latent_dim, help=f"size of the latent z (default {model.latent_dim})")
    p.add_argument("--no-part-rigid", action="store_true", help="decoder of free vertex offsets only, as in the paper")
    p.add_argument("--mask-weight", type=float, default=loss.mask,
                   help=f"weight of the coverage-mask term (default {loss.mask:g}; 0: off, as in the paper)")
    p.add_argument("--preview-every", type=int, default=train.preview_every,
                   help=f"steps between preview PNGs (default {train.preview_every})")
    p.add_argument("--preview-seconds", type=float, default=None, metavar="SEC",
                   help="also write the latest preview and progress.json (RUN/, RUN/refine/) at least every SEC "
                   "seconds (a live view; default: at the preview steps only)")
    p.add_argument("--checkpoint-every", type=int, default=train.checkpoint_every,
                   help=f"steps between checkpoints (default {train.checkpoint_every})")
    p.add_argument("--sheet-grid", default=None, help="cut FRAMES as a sprite sheet: ROWSxCOLS or cell:WxH")
    p.add_argument("--max-frames", type=int, default=None, metavar="N",
                   help="train on the first N frames of FRAMES only (a long video; default all, up to the "
                   "2048 frames read from one source; --resume keeps the run's own)")
    add_device_option(p)
    p.add_argument("--resume", action="store_true", help="continue the run at --out from its last checkpoint (--out must be a run)")
    p.add_argument("--tensorboard", action="store_true", help="also log to RUN/tensorboard")
    p.add_argument("--search-at", default=_fractions_text(train.search_at), metavar="F,F,...",
                   help="fractions of training at which the limb search (rotations of each part about its hinge) "
                   f"gives frames stuck in a wrong pose pseudo-targets (default {_fractions_text(train.search_at)}; "
                   "'none' for the paper's training alone)")
    p.add_argument("--pose-augment", type=int, default=train.pose_augment, metavar="N",
                   help="per step, N training poses with each limb turned at random (up to --pose-degrees), "
                   f"rendered, and the encoder taught to recover them (default {train.pose_augment}; 0 for the "
                   "paper's training alone; not used --in-the-wild)")
    p.add_argument("--pose-degrees", type=float, default=train.pose_limb_degrees,
                   help=f"largest random limb turn of --pose-augment, degrees (default {train.pose_limb_degrees:g})")
    p.add_argument("--keep-joints", action="store_true",
                   help=f"keep every joint of the puppet (default: at {100 * train.release_at:g} %% of training the "
                   "frames review them, and a joint whose parts the fits show apart in more than "
                   f"{100 * train.release_fraction:g} %% of the frames is released; RUN/joints.json)")
    p.add_argument("--test-frames", default=None, metavar="NAMES",
                   help="the test frames: comma-separated names or patterns, e.g. 'run_*,jump_*' to hold out whole "
                   "animations (default: a random 70/30 split; identical frames stay on one side, and the frames "
                   "that show the puppet's reference always train)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    w = p.add_argument_group("characters in the wild (paper 4.4)")
    w.add_argument("--in-the-wild", action="store_true",
                   help="the character moves over a busy background: crop every frame around a box (--boxes or "
                   "--track), train with the masked reconstruction (Eq. 10) and the area loss (Eq. 11), no mask term")
    w.add_argument("--boxes", type=Path, default=None,
                   help="per-frame boxes x,y,w,h in original pixels, one line per frame (text/CSV) or a JSON list")
    w.add_argument("--track", default=None, metavar="X,Y,W,H",
                   help="a box around the character on the first frame, tracked through the frames (OpenCV)")
    w.add_argument("--tracker", choices=("csrt", "mil", "kcf"), default="csrt",
                   help="OpenCV tracker of --track (default csrt)")
    w.add_argument("--on-lost", choices=("stop", "last"), default="stop",
                   help="when the track is lost: stop with an error naming the frame (default), or keep the last box")
    w.add_argument("--crop-margin", type=float, default=0.05, help="free border around the box in the canvas, fraction of S (default 0.05)")
    add_json_option(p)
    p.set_defaults(func=run)
    return p


def _check_device(device: str) -> str:
    import torch

    from neuralpuppet.errors import InputError

    if device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"--device {device}: CUDA is not available on this machine")
    if not (device == "cpu" or device.startswith("cuda")):
        raise InputError(f"--device must be cpu or cuda, got {device!r}")
    return device


def _check_options(args) -> None:
    """Every numeric option, by its flag, before anything is loaded: the settings are built now
    (their dataclasses validate them, naming the flags); what no dataclass holds is checked here."""
    from neuralpuppet.deform.config import LossWeights
    from neuralpuppet.errors import InputError

    _model_and_train_config(args, args.size)
    LossWeights(mask=args.mask_weight)
    for flag, value in {"--refine-steps": args.refine_steps, "--critic-steps": args.critic_steps,
                        "--max-frames": args.max_frames}.items():  # RefineConfig's messages name its fields
        if value is not None and value < 1:
            raise InputError(f"{flag} must be at least 1, got {value}")
    if not 0 <= args.crop_margin < 0.5:
        raise InputError(f"--crop-margin must lie in [0, 0.5), got {args.crop_margin}")


def _same_frames(run_dir: Path, frames) -> None:
    """--resume with --frames: the frames must be the ones the run's manifest records."""
    from neuralpuppet.data.split import read_manifest
    from neuralpuppet.errors import InputError

    man = read_manifest(run_dir)
    if tuple(man.names) != tuple(frames.names):
        extra = sorted(set(frames.names) - set(man.names))[:3]
        missing = sorted(set(man.names) - set(frames.names))[:3]
        raise InputError(f"--frames: {len(frames)} frames, but the run was trained on {len(man.names)} others "
                         f"(new: {', '.join(extra) or '-'}; missing: {', '.join(missing) or '-'}); resume with the "
                         "run's own frames or train a new run")
    a, b = man.transform, frames.transform
    if a.canvas_size != b.canvas_size or abs(a.scale - b.scale) > 1e-9 or max(
            abs(a.offset[0] - b.offset[0]), abs(a.offset[1] - b.offset[1])) > 1e-6:
        raise InputError("--frames: these frames fit into the canvas differently from the run's frames "
                         f"(scale {b.scale:.4f} vs {a.scale:.4f}); resume with the run's own frames")


def _model_and_train_config(args, size: int):
    """DeformConfig and TrainConfig from the command line.

    On --resume without --steps the TrainConfig is None: the run's saved settings apply.
    """
    from neuralpuppet.deform.config import DeformConfig, TrainConfig

    mc = DeformConfig(canvas_size=size, latent_dim=args.latent_dim, part_rigid=not args.no_part_rigid)
    if args.resume and args.steps is None:
        return mc, None
    steps = {} if args.steps is None else {"steps": args.steps}
    keep = {"release_at": None} if args.keep_joints else {}
    tc = TrainConfig(**steps, **keep, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                     preview_every=args.preview_every, preview_seconds=args.preview_seconds,
                     checkpoint_every=args.checkpoint_every, tensorboard=args.tensorboard,
                     search_at=_fractions(args.search_at), pose_augment=args.pose_augment,
                     pose_limb_degrees=args.pose_degrees, test_frames=args.test_frames)
    return mc, tc


def _fractions(text: str) -> tuple[float, ...]:
    from neuralpuppet.errors import InputError

    if text.strip().lower() in ("none", "off", ""):
        return ()
    try:
        return tuple(float(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise InputError(f"--search-at: comma-separated fractions of training, got {text!r}") from None


def run_deform_stage(args):
    from neuralpuppet.data.frames import load_frames
    from neuralpuppet.data.split import refuse_one_drawing
    from neuralpuppet.deform.losses import LossWeights
    from neuralpuppet.deform.stage import CONFIG, read_run_config
    from neuralpuppet.utils import run_folder
    from neuralpuppet.deform.train import train_deformation
    from neuralpuppet.errors import InputError
    from neuralpuppet.puppet.model import load_puppet

    run_dir: Path = args.out
    frames_src = args.frames
    if not args.in_the_wild and (args.boxes is not None or args.track is not None):
        raise InputError("--boxes and --track need --in-the-wild")
    saved = read_run_config(run_dir) if args.resume and (run_dir / CONFIG).exists() else None
    if args.in_the_wild or (saved is not None and "wild" in saved):
        return _run_wild_deform_stage(args, saved)
    if saved is not None:
        frames_src = frames_src or Path(saved["frames_source"])
        puppet = load_puppet(args.puppet or run_dir / "puppet")
        size = saved["model"]["canvas_size"]
    else:
        if args.puppet is None or frames_src is None:
            raise InputError("train needs --puppet DIR and --frames FRAMES")
        puppet = load_puppet(args.puppet)
        size = args.size
    if saved is None:
        _model_and_train_config(args, size)  # settings checked before the frames are read
    max_frames = args.max_frames
    if max_frames is None and saved is not None and (run_dir / run_folder.MANIFEST).exists():
        from neuralpuppet.data.split import read_manifest

        max_frames = read_manifest(run_dir).load.get("max_frames")  # resumed on the frames it had
    with frame_warnings():
        frames = load_frames(frames_src, canvas_size=size, sheet_grid=args.sheet_grid, max_frames=max_frames)
    if saved is not None and args.frames is not None and (run_dir / run_folder.CHECKPOINT).exists():
        _same_frames(run_dir, frames)
    summary = frames.summary()
    t = frames.transform
    sizes = ", ".join(f"{w}x{h}" for w, h in summary["source_sizes"])
    print(f"frames: {len(frames)} from {frames_src} ({sizes}) fitted into the {size}x{size} canvas "
          f"(scale {t.scale:.3f}, offset {t.offset[0]:.1f},{t.offset[1]:.1f})", file=sys.stderr)
    if not (saved is not None and (run_dir / run_folder.CHECKPOINT).exists()):  # a resumed run keeps its split
        chosen = args.test_frames or (saved or {}).get("train", {}).get("test_frames")
        if not chosen:  # chosen test frames leave the others to train
            refuse_one_drawing(frames.images, frames_src)
    mc, tc = _model_and_train_config(args, size)
    result = train_deformation(puppet, frames, run_dir, mc, tc, LossWeights(mask=args.mask_weight),
                               device=args.device, resume=args.resume, frames_source=str(frames_src),
                               frames_load={"canvas_size": size, "sheet_grid": args.sheet_grid,
                                            **({"max_frames": max_frames} if max_frames is not None else {})},
                               progress=not args.quiet)
    last = result.history[-1] if result.history else {}
    print(f"deformation stage: {result.steps} steps in {result.train_seconds:.0f} s, final loss "
          f"{last.get('total', float('nan')):.2f}; previews and checkpoint in {run_dir}", file=sys.stderr)
    _print_joints(result.model)
    return result


def _print_joints(model: DeformationModel) -> None:
    P = model.puppet
    if not len(P.joints):
        return
    name = lambda j: "-".join(P.part_names[P.vertex_part[v]] for v in P.joints[j])
    kept = [name(j) for j in range(len(P.joints)) if j not in model.released]
    out = f"joints: kept {', '.join(kept) or 'none'}"
    if model.released:
        out += f"; released (the frames show those parts apart) {', '.join(name(j) for j in model.released)}"
    print(out, file=sys.stderr)


def _run_wild_deform_stage(args, saved):
    """--in-the-wild: crop the frames around their boxes, train on the crops with the masked losses."""
    from neuralpuppet.data.split import read_manifest, refuse_one_drawing
    from neuralpuppet.deform.losses import LossWeights
    from neuralpuppet.deform.train import train_deformation
    from neuralpuppet.errors import InputError
    from neuralpuppet.puppet.model import load_puppet
    from neuralpuppet.wild import data as wild

    run_dir: Path = args.out
    wild_record, store = None, None
    if saved is not None:  # resume: the crops are in the run
        frames = read_manifest(run_dir).load_frames()
        puppet = load_puppet(run_dir / "puppet")
        size = saved["model"]["canvas_size"]
    else:
        if args.puppet is None or args.frames is None:
            raise InputError("train --in-the-wild needs --puppet DIR and --frames FRAMES")
        size = args.size
        raw = wild.read_raw_frames(args.frames, max_frames=args.max_frames)
        crops = wild.make_crops(raw, size, boxes=args.boxes, track=args.track, on_lost=args.on_lost,
                                tracker=args.tracker, margin=args.crop_margin)
        frames, store = wild.prepare_wild_frames(raw, crops)
        puppet = wild.puppet_for_crops(load_puppet(args.puppet), crops)
        wild_record = {"source": str(args.frames), **crops.settings, "method": crops.method,
                       "lost_frames": list(crops.lost), "crops": f"{wild.WILD_DIR}/{wild.CROPS_JSON}"}
        lost = f"; track lost in {len(crops.lost)} frame(s), last box kept" if crops.lost else ""
        print(f"in the wild: {len(frames)} frames from {args.frames} cropped around their boxes "
              f"({crops.method}) into the {size}x{size} canvas{lost}", file=sys.stderr)
    if saved is None:
        if not args.test_frames:
            refuse_one_drawing(frames.images, args.frames)
    mc, tc = _model_and_train_config(args, size)
    result = train_deformation(puppet, frames, run_dir, mc, tc, LossWeights(mask=0.0, masked=True),
                               device=args.device, resume=args.resume,
                               frames_source=str(run_dir / wild.WILD_DIR / wild.CROPS_DIR),
                               frames_load=wild.crops_load_settings(size), progress=not args.quiet,
                               wild=wild_record, on_created=store)
    last = result.history[-1] if result.history else {}
    print(f"deformation stage (in the wild): {result.steps} steps in {result.train_seconds:.0f} s, final loss "
          f"{last.get('total', float('nan')):.2f}; previews and checkpoint in {run_dir}", file=sys.stderr)
    return result


def run_refine_stage(args):
    from neuralpuppet.pipeline import train_refine_stage
    from neuralpuppet.refine.config import RefineConfig

    overrides = {"seed": args.seed}
    if args.refine_steps is not None:
        overrides["steps"] = args.refine_steps
    if args.critic_steps is not None:
        overrides["critic_steps"] = args.critic_steps
    from neuralpuppet.utils import run_folder

    # --resume continues the refinement stage where it has a checkpoint (with --stage all too:
    # a run stopped in its refinement stage resumes there, its finished deformation stage untouched)
    started = (args.out / run_folder.REFINE_DIR / run_folder.CHECKPOINT).exists()
    result = train_refine_stage(args.out, RefineConfig().replace(**overrides), device=args.device,
                                resume=args.resume and (args.stage == "refine" or started), progress=not args.quiet,
                                preview_seconds=args.preview_seconds)
    print(f"refinement stage: {result.steps} steps; L1 of rendered {result.l1_rendered:.4f} -> generated "
          f"{result.l1_generated:.4f} on the training frames; previews in {args.out / 'refine'}", file=sys.stderr)
    return result


def _check_run_folder(args) -> None:
    """``--out`` before anything is loaded: a new or empty folder starts a run; one that holds
    something must be a training run (``--resume`` continues it, ``--stage refine`` adds to
    it); a folder of anything else, or one that holds this command's inputs, is refused."""
    from neuralpuppet.errors import InputError
    from neuralpuppet.utils import run_folder
    from neuralpuppet.utils.io import OUTPUT_MARKER, output_kind, refuse_inputs, what_is_in

    out: Path = args.out
    if not out.exists():
        return
    if not out.is_dir():
        raise InputError(f"{out}: --out is a file, expected a run folder")
    if not any(p.name != OUTPUT_MARKER for p in out.iterdir()):
        return
    if output_kind(out) != "run":
        flag = "--resume: " if args.resume else ""
        raise InputError(f"{out}: {flag}not a training run (it holds {what_is_in(out)}); choose another --out")
    if args.resume and not (out / run_folder.CHECKPOINT).exists():
        # a run stopped before its first checkpoint starts again, emptied: never with its inputs in it
        refuse_inputs(out, [args.puppet, args.frames, args.boxes], "train")


def run(args) -> int:
    _check_device(args.device)
    _check_options(args)
    _check_run_folder(args)
    doc = {"command": "train", "run": str(args.out)}
    if args.stage in ("deform", "all"):
        res = run_deform_stage(args)
        P = res.model.puppet
        doc["deform"] = {"steps": res.steps, "seconds": round(res.train_seconds, 2),
                         "final_loss": (res.history[-1].get("total") if res.history else None),
                         "released_joints": ["-".join(P.part_names[P.vertex_part[v]] for v in P.joints[j])
                                             for j in res.model.released]}
    if args.stage in ("refine", "all"):
        res = run_refine_stage(args)
        doc["refine"] = {"steps": res.steps, "seconds": round(res.seconds, 2), "l1_rendered": res.l1_rendered,
                         "l1_generated": res.l1_generated}
    doc["files"] = written_files(args.out)
    emit_json(args, doc)
    return 0
