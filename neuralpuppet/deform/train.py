"""Training the deformation network (paper section 3.2) through the differentiable renderer.

A run folder holds everything a later command needs::

    RUN/config.json       model, training and loss settings, puppet hash, frames source
    RUN/manifest.json     the frames and the 70/30 train/test split (data layer)
    RUN/puppet/           a copy of the puppet
    RUN/checkpoint.pt     weights, optimiser, schedule, RNG states, loss history (atomic)
    RUN/losses.png        loss curves;  RUN/preview_*.png  input | rendering | wireframe (the latest 20)
    RUN/pose_augment.png  training frames above the new poses the pose augmentation made from them

``train_deformation`` resumes a killed run from its last checkpoint and then gives the same
result as an uninterrupted run on the same machine.
"""

from __future__ import annotations

import contextlib
import json
import random
import shutil
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from neuralpuppet import __version__
from neuralpuppet.data.frames import FrameSet, to_tensor
from neuralpuppet.data.split import run_split, write_manifest
from neuralpuppet.deform.augment import random_poses, write_pose_sheet
from neuralpuppet.deform.config import TrainConfig
from neuralpuppet.deform.joints import JOINTS_FILE
from neuralpuppet.deform.losses import (LossTerms, LossWeights, pose_augmentation_term, pseudo_target_term,
                                        with_training_terms)
from neuralpuppet.deform.model import DeformConfig
from neuralpuppet.deform.stage import (
    CHECKPOINT,
    CHECKPOINT_VERSION,
    CONFIG,
    DeformationModel,
    build_model,
    load_checkpoint,
    read_run_config,
    restore_network,
)
from neuralpuppet.errors import CheckpointError, InputError, TrainingError
from neuralpuppet.puppet.model import Puppet, save_puppet
from neuralpuppet.utils import run_folder
from neuralpuppet.utils.run_folder import write_progress
from neuralpuppet.utils.io import output_kind, sweep_temporaries, what_is_in, write_json, write_output_marker
from neuralpuppet.utils.signals import stop_between_steps
from neuralpuppet.utils.stage_log import StageLog


@dataclass
class TrainResult:
    run_dir: Path
    steps: int
    history: list[dict]
    train_seconds: float
    model: DeformationModel = field(repr=False)


def save_checkpoint(run_dir: Path, model: DeformationModel, optimizer, step: int, history: list[dict],
                    gen: torch.Generator, extra: dict | None = None, tensors: dict | None = None) -> Path:
    """Write RUN/checkpoint.pt atomically (a temporary file renamed into place).

    ``tensors``: more named tensors to keep (the limb search's pseudo-targets).
    """
    state = {
        "step": step,
        "puppet_hash": model.puppet.content_hash(),
        "network": model.network.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "rng": run_folder.rng_state(gen),
        "history": json.dumps(history),
        "extra": json.dumps(extra or {}),
        **(tensors or {}),
    }
    return run_folder.save_checkpoint(run_dir / CHECKPOINT, "deform", CHECKPOINT_VERSION, state)


def _review_joints(model: DeformationModel, images: torch.Tensor, masks: torch.Tensor, config: TrainConfig,
                   fits: torch.Tensor | None = None):
    """The frames' review of the joints (:mod:`neuralpuppet.deform.joints`) from ``fits``: the limb
    search's from the network's fits (run here if it did not run at this step)."""
    from neuralpuppet.deform.joints import review_joints

    if fits is None:  # no search ran at this step: one for the review (the best hinged explanation)
        fits = _search_pseudo_targets(model, images, masks, config)["targets"]
    return review_joints(model, fits, images, masks, config.release_gap_px, config.release_fraction)


def _search_pseudo_targets(model: DeformationModel, images: torch.Tensor, masks: torch.Tensor,
                           config: TrainConfig) -> dict:
    """Run the limb search from the network's fits of the training frames (see TrainConfig)."""
    import time

    from neuralpuppet.deform.search import search_and_fit

    t0 = time.perf_counter()
    with torch.no_grad():
        start = torch.cat([model.network(images[i:i + 32]) for i in range(0, len(images), 32)])
    before = model.frame_losses(start, images, masks)
    found = search_and_fit(model, start, images, masks, fit_steps=config.search_steps)
    after = model.frame_losses(found, images, masks)
    active = after < before * (1.0 - config.search_min_gain)
    return {"targets": found.detach(), "active": active, "improved": int(active.sum()),
            "before": float(before.mean()), "after": float(torch.where(active, after, before).mean()),
            "seconds": time.perf_counter() - t0}


def _honest_split(puppet: Puppet, frames: FrameSet, config: TrainConfig, source_size, progress: bool = True):
    """The run's split (:func:`~neuralpuppet.data.split.run_split`): the frames that show the
    puppet's reference are training frames, identical frames stay on one side."""
    import sys

    from neuralpuppet.data.frames import reference_on_canvas

    ref = reference_on_canvas(puppet.reference, frames.transform, source_size, frames.background)
    split = run_split(frames, ref, seed=config.seed, test_frames=config.test_frames)
    notes = []
    if split.reference_frames:
        notes.append(f"{len(split.reference_frames)} frame(s) show the reference and train "
                     f"({', '.join(frames.names[i] for i in split.reference_frames[:3])})")
    if split.duplicates:
        notes.append(f"{len(split.duplicates)} of {len(split.test)} test frames copy another frame and are left "
                     "out of the evaluation's headline figures")
    if notes and progress:
        print("split: " + "; ".join(notes), file=sys.stderr)
    return split


@dataclass
class PseudoTargets:
    """The limb search's pseudo-targets (:attr:`TrainConfig.search_at`) and where they apply.

    Attributes:
        targets: (N_train, V, 2) normalised vertices found for the training frames, or None
            before the first search.
        active: (N_train,) bool, the frames whose search result is a target.
        start, stop: the steps over which their weight decays from 1 to 0 (the search's step
            and the next search's, or the end of training).
    """

    targets: torch.Tensor | None = None
    active: torch.Tensor | None = None
    start: int = 0
    stop: int = 0

    def apply_at(self, step: int) -> bool:
        """Whether the targets weigh in at ``step``."""
        return self.targets is not None and step < self.stop


@dataclass
class _Run:
    """A training run between two steps: what a checkpoint holds, and the frames on the device.

    ``pseudo``: the limb search's pseudo-targets (:class:`PseudoTargets`).
    """

    model: DeformationModel
    optimizer: torch.optim.Optimizer
    gen: torch.Generator
    images: torch.Tensor
    masks: torch.Tensor
    train_idx: list[int]
    test_idx: list[int]
    history: list[dict] = field(default_factory=list)
    start: int = 0
    reviewed: bool = False
    pseudo: PseudoTargets = field(default_factory=PseudoTargets)
    train_t: torch.Tensor | None = None  # (N_train,) the training frames' indices, from set_split
    row_of: torch.Tensor | None = None  # (N,) each frame's row among the training frames, -1 for test frames

    def set_split(self, train_idx: list[int], test_idx: list[int]) -> None:
        """The split, and the index tensors derived from it once (the steps and searches use them)."""
        self.train_idx, self.test_idx = train_idx, test_idx
        self.train_t = torch.as_tensor(train_idx, dtype=torch.long)
        self.row_of = torch.full((len(self.images),), -1, dtype=torch.long)
        self.row_of[self.train_t] = torch.arange(len(train_idx))

    def save(self, run_dir: Path, done: int) -> None:
        extra = {"pseudo_span": [self.pseudo.start, self.pseudo.stop], "joints_reviewed": self.reviewed,
                 "released_joints": list(self.model.released)}
        tensors = None
        if self.pseudo.targets is not None:
            tensors = {"pseudo_targets": self.pseudo.targets.cpu(), "pseudo_active": self.pseudo.active.cpu()}
        save_checkpoint(run_dir, self.model, self.optimizer, done, self.history, self.gen, extra=extra,
                        tensors=tensors)


def _resolve_settings(run_dir: Path, resume: bool, model_config, train_config, loss_weights, S: int):
    """Settings of a new, restarted or resumed run, and whether it resumes from a checkpoint.

    A run folder stopped before its first checkpoint is emptied and started again (with its
    saved settings where they were written); a resumed run takes its saved settings, all but
    the number of steps.
    """
    if resume and run_dir.is_dir():
        sweep_temporaries(run_dir, (CHECKPOINT,))  # a write killed half-way leaves its temporary file
    has_ckpt = (run_dir / CHECKPOINT).exists()
    if run_dir.exists() and any(run_dir.iterdir()) and not resume:
        hint = "continue it" if has_ckpt else "start it again (it holds no checkpoint yet)"
        raise TrainingError(f"{run_dir}: run folder exists; pass --resume to {hint} or choose another --out")
    restart = resume and not has_ckpt and run_dir.exists() and any(run_dir.iterdir())
    if restart and output_kind(run_dir) != "run":  # never empty a folder of anything else
        raise InputError(f"{run_dir}: not a training run (it holds {what_is_in(run_dir)}); --resume continues "
                         "only a run: choose another --out")
    if restart:  # stopped before its first checkpoint: start again, with its settings if they were written
        print(f"note: {run_dir} holds no checkpoint yet (stopped before its first one): starting it again",
              file=sys.stderr)
        if (run_dir / CONFIG).exists() and train_config is None:
            saved = read_run_config(run_dir)
            model_config = model_config or DeformConfig.from_dict(saved["model"])
            train_config = TrainConfig(**saved["train"])
            loss_weights = loss_weights or LossWeights(**saved["loss"])
        for child in run_dir.iterdir():
            shutil.rmtree(child) if child.is_dir() else child.unlink()
    resume = resume and has_ckpt
    if resume:
        saved = read_run_config(run_dir)
        model_config = DeformConfig.from_dict(saved["model"])
        # runs written before the limb search or the pose augmentation existed did without them: keep them so
        train_config = TrainConfig(**{"search_at": (), "pose_augment": 0, "release_at": None, **saved["train"],
                                      **({"steps": train_config.steps} if train_config else {})})
        loss_weights = LossWeights(**saved["loss"])
    model_config = model_config or DeformConfig(canvas_size=S)
    train_config = train_config or TrainConfig()
    loss_weights = loss_weights or LossWeights()
    if loss_weights.masked and train_config.pose_augment:  # renderings over a plain background: not in the wild
        train_config = replace(train_config, pose_augment=0)
    if model_config.canvas_size != S:
        raise InputError(f"frames are {S} x {S} but --size is {model_config.canvas_size}")
    return resume, model_config, train_config, loss_weights


def _restore(run: _Run, run_dir: Path, device) -> None:
    """Load a run's checkpoint into ``run``: weights, optimiser, RNG states, history, joints, pseudo-targets."""
    from neuralpuppet.data.split import read_manifest

    recorded = read_manifest(run_dir)
    run.set_split(recorded.train, recorded.test)
    state = load_checkpoint(run_dir, run.model.puppet, map_location=device)
    restore_network(run.model.network, state, run_dir / CHECKPOINT)
    try:
        run.optimizer.load_state_dict(state["optimizer"])
    except (RuntimeError, TypeError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{run_dir / CHECKPOINT}: the optimiser state does not fit the network "
                              f"({exc.__class__.__name__}); the file is damaged or of another run") from None
    run_folder.set_rng_state(state["rng"], run.gen)
    run.history = json.loads(state["history"])
    run.start = int(state["step"])
    extra_state = json.loads(state.get("extra", "{}"))
    if extra_state.get("released_joints"):
        run.model.release(extra_state["released_joints"])
    run.reviewed = bool(extra_state.get("joints_reviewed", False))
    if state.get("pseudo_targets") is not None:
        p_from, p_to = extra_state.get("pseudo_span", [0, 0])
        run.pseudo = PseudoTargets(state["pseudo_targets"].to(device), state["pseudo_active"].to(device),
                                   int(p_from), int(p_to))


def _create_run_folder(run_dir: Path, puppet: Puppet, frames: FrameSet, split, configs, frames_source: str,
                       frames_load: dict | None, source_size, device, wild: dict | None) -> None:
    """RUN/puppet, RUN/manifest.json and RUN/config.json of a new run."""
    model_config, train_config, loss_weights = configs
    run_dir.mkdir(parents=True, exist_ok=True)
    write_output_marker(run_dir, "run")  # first: a run stopped at once is still known as one
    save_puppet(puppet, run_dir / run_folder.PUPPET_DIR)
    write_manifest(run_dir, frames, split, frames_source, seed=train_config.seed,
                   train_fraction=None if split.method == "chosen" else 0.7, load=frames_load)
    write_json(run_dir / CONFIG, {
        "format": "neuralpuppet.run",
        "version": 1,
        "neuralpuppet": __version__,  # the package that trained it
        "stage": "deform",
        "puppet_hash": puppet.content_hash(),
        "frames_source": str(frames_source),
        "transform": frames.transform.to_dict(),
        "source_size": list(source_size) if source_size else None,
        "background": list(frames.background),
        "device_trained": str(device),
        "model": model_config.to_dict(),
        "train": asdict(train_config),
        "loss": loss_weights.to_dict(),
        **({"wild": wild} if wild is not None else {}),
    })


def _search_step(run: _Run, step: int, search_steps: list[int], config: TrainConfig, say) -> tuple[dict, dict | None]:
    """The limb search before ``step`` where one is due: new pseudo-targets for the training frames."""
    if step not in search_steps:
        return {}, None
    net, train_t = run.model.network, run.train_t
    net.eval()
    found = _search_pseudo_targets(run.model, run.images[train_t], run.masks[train_t], config)
    net.train()
    nxt = [s_ for s_ in search_steps if s_ > step]
    run.pseudo = PseudoTargets(found["targets"], found["active"], step, nxt[0] if nxt else config.steps)
    say(f"limb search at step {step}: {found['improved']} of {len(train_t)} training frames improved "
        f"(mean loss {found['before']:.1f} -> {found['after']:.1f}) in {found['seconds']:.0f} s")
    note = {"search_step": step, "search_improved": found["improved"], "search_loss_before": found["before"],
            "search_loss_after": found["after"], "search_seconds": found["seconds"]}
    return note, found


def _review_step(run: _Run, step: int, release_step: int | None, found: dict | None, config: TrainConfig,
                 run_dir: Path, say) -> dict:
    """The frames' review of the joints, once, at ``release_step`` (from the search's fits where it just ran)."""
    puppet, model = run.model.puppet, run.model
    if release_step is None or step < release_step or run.reviewed or not len(puppet.joints):
        return {}
    train_t = run.train_t
    model.network.eval()
    review = _review_joints(model, run.images[train_t], run.masks[train_t], config,
                            None if found is None else found["targets"])
    model.network.train()
    run.reviewed = True
    model.release(review.released)
    write_json(run_dir / JOINTS_FILE, review.to_json(puppet))
    names = [f"{puppet.part_names[puppet.vertex_part[p]]}-{puppet.part_names[puppet.vertex_part[q]]}"
             for p, q in np.asarray(puppet.joints)[list(review.released)]]
    say(f"joints at step {step}: kept {len(puppet.joints) - len(review.released)} of {len(puppet.joints)}"
        + (f", released {', '.join(names)} (the frames show those parts apart)" if names else ""))
    return {"released_joints": list(model.released)}


def _optimisation_step(run: _Run, step: int, config: TrainConfig, run_dir: Path, last_good: str) -> LossTerms:
    """One Adam step on a batch of training frames: Eq. 4, plus the pseudo-target and
    pose-augmentation terms while they apply (:mod:`neuralpuppet.deform.losses`)."""
    model, net, gen, train_t = run.model, run.model.network, run.gen, run.train_t
    n_pose = min(config.pose_augment, config.batch_size)
    pseudo = run.pseudo
    pick = train_t[torch.randint(len(train_t), (min(config.batch_size, len(train_t)),), generator=gen)]
    x, m = run.images[pick], run.masks[pick]
    has_pseudo = pseudo.apply_at(step)
    if has_pseudo:
        rows = run.row_of[pick].to(pseudo.targets.device)
        act = pseudo.active[rows]  # (B,)
    verts = net(x)
    if n_pose:
        # pose augmentation: the first n_pose frames' poses (their pseudo-target where they
        # have one, else the network's fit as it stands), limbs turned at random, rendered
        with torch.no_grad():
            base = verts[:n_pose].detach()
            if has_pseudo:
                base = torch.where(act[:n_pose, None, None], pseudo.targets[rows[:n_pose]], base)
            pose_v = random_poses(base, model.kinematic_tree(), config.pose_limb_degrees, config.pose_global_degrees,
                                  config.pose_shift, gen, vertex_part=model.puppet.vertex_part)
            pose_x = model.render(pose_v).rgba[:, :3].clamp(0, 1)
        if step == 0:
            write_pose_sheet(run_dir / "pose_augment.png", x[:n_pose], pose_x)
        pose_pred = net(pose_x)
    terms = model.loss(verts, x, m, progress=step / config.steps)
    pseudo_term = pose_term = None
    if has_pseudo:
        decay = 1.0 - (step - pseudo.start) / max(1, pseudo.stop - pseudo.start)
        pseudo_term = pseudo_target_term(verts, pseudo.targets[rows], act, config.pseudo_weight, decay)
    if n_pose:
        pose_term = pose_augmentation_term(pose_pred, pose_v, config.pose_weight)
    terms = with_training_terms(terms, pseudo_term, pose_term)
    if not torch.isfinite(terms.total):
        raise TrainingError(
            f"loss became {float(terms.total.detach())} at step {step + 1} ({terms.items()}); "
            f"last good checkpoint: {last_good}. Try a lower --lr."
        )
    run.optimizer.zero_grad(set_to_none=True)
    terms.total.backward()
    torch.nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip)
    run.optimizer.step()
    return terms



def _start_run(puppet: Puppet, frames: FrameSet, run_dir: Path, resume: bool, configs, device, frames_source: str,
               frames_load: dict | None, progress: bool, wild: dict | None, on_created) -> _Run:
    """The seeded model, optimiser and sampler on the frames; restored from the run's checkpoint
    (``resume``) or split and written as a new run folder."""
    model_config, train_config, loss_weights = configs
    torch.manual_seed(train_config.seed)
    np.random.seed(train_config.seed)
    random.seed(train_config.seed)
    bg = tuple(c / 255.0 for c in frames.background)
    source_size = frames.source_sizes[0] if frames.source_sizes else None
    model = build_model(puppet, frames.transform, source_size, model_config, loss_weights, bg, device)
    optimizer = torch.optim.Adam(model.network.parameters(), lr=train_config.lr)
    gen = torch.Generator().manual_seed(train_config.seed)
    images, masks = to_tensor(frames, device=device)
    run = _Run(model, optimizer, gen, images, masks, [], [])
    if resume:
        _restore(run, run_dir, device)
    else:
        split = _honest_split(puppet, frames, train_config, source_size, progress)
        run.set_split(split.train, split.test)
        _create_run_folder(run_dir, puppet, frames, split, configs, frames_source, frames_load, source_size, device,
                           wild)
        if on_created is not None:
            on_created(run_dir)
    return run


def _tensorboard_writer(config: TrainConfig, run_dir: Path):
    """A tensorboard ``SummaryWriter`` on RUN/tensorboard with ``--tensorboard``, else None."""
    if not config.tensorboard:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise InputError("--tensorboard needs the tensorboard package: pip install tensorboard") from None
    return SummaryWriter(str(run_dir / "tensorboard"))


def _write_previews(run: _Run, run_dir: Path, config: TrainConfig, done: int, by_steps: bool, seconds: float,
                    on_preview) -> None:
    """RUN/preview_latest.png (numbered at the preview steps), the loss plot at the preview steps,
    and progress.json; the network read in eval mode (no random numbers drawn)."""
    from neuralpuppet.deform.preview import write_loss_plot, write_preview

    net = run.model.network
    net.eval()
    write_preview(run.model, run.images, run.masks, run.train_idx, run.test_idx, run_dir / "preview_latest.png",
                  step=done, numbered=by_steps)
    if by_steps:
        write_loss_plot(run.history, run_dir / "losses.png")
    write_progress(run_dir, "deform", "done" if done == config.steps else "running", done,
                   config.steps, seconds, run.history)
    if on_preview is not None and by_steps:
        on_preview(run.model, done)
    net.train()


def train_deformation(
    puppet: Puppet,
    frames: FrameSet,
    run_dir: str | Path,
    model_config: DeformConfig | None = None,
    train_config: TrainConfig | None = None,
    loss_weights: LossWeights | None = None,
    device: str = "cpu",
    resume: bool = False,
    frames_source: str = "",
    frames_load: dict | None = None,
    progress: bool = True,
    stop_after: int | None = None,
    on_preview: Callable[[DeformationModel, int], None] | None = None,
    wild: dict | None = None,
    on_created: Callable[[Path], None] | None = None,
) -> TrainResult:
    """Train the deformation network on the training split of ``frames``.

    Args:
        puppet: the template.
        frames: normalised frames; their canvas size must equal ``model_config.canvas_size``.
        run_dir: the run folder (created; must not exist unless ``resume``).
        frames_source: where the frames came from (recorded in the manifest and config).
        frames_load: the ``load_frames`` settings to reload them (default: canvas, background).
        stop_after: stop (with a checkpoint) after this many steps of this call: used by the
            tests to simulate a killed run.
        wild: settings of a run on characters in the wild (crops, boxes source), recorded in
            config.json under ``"wild"``; such runs use the masked losses (``loss_weights.masked``).
        on_created: called once with the run folder after it is first written (not on
            resume), e.g. to store the crops the manifest points to.

    Raises:
        TrainingError: the run folder exists without ``resume``, or a loss became NaN/inf
            (the message names the step and the last good checkpoint).
        CheckpointError: resuming with another puppet or a corrupt checkpoint.
    """
    import time

    run_dir = Path(run_dir)
    S = frames.canvas_size
    resume, model_config, train_config, loss_weights = _resolve_settings(run_dir, resume, model_config, train_config,
                                                                         loss_weights, S)
    if len(frames) < 2:
        raise InputError(f"need at least 2 frames to train (a train and a test frame), got {len(frames)}")

    run = _start_run(puppet, frames, run_dir, resume, (model_config, train_config, loss_weights), device,
                     frames_source, frames_load, progress, wild, on_created)
    model, optimizer = run.model, run.optimizer
    net = model.network
    writer = _tensorboard_writer(train_config, run_dir)

    start, history = run.start, run.history
    end = train_config.steps if stop_after is None else min(train_config.steps, start + stop_after)
    log = StageLog("deform", train_config.steps, start, progress)
    say = log.say

    t0 = time.perf_counter()
    prior_seconds = history[-1]["seconds"] if history else 0.0
    last_good = str(run_dir / CHECKPOINT) if resume else "none yet"
    net.train()
    search_steps = train_config.search_steps_at()
    skipped = [s for s in train_config.planned_search_steps() if s not in search_steps]
    if skipped and start == 0:
        log.note(f"note: limb search skipped at step(s) {', '.join(map(str, skipped))}: fewer than "
                 f"{train_config.search_min_steps} steps before it (train longer, or --search-at none)")
    release_step = train_config.release_step()
    write_progress(run_dir, "deform", "done" if start >= train_config.steps else "running", start,
                   train_config.steps, prior_seconds, history)  # a resumed run that has finished stays done
    last_preview = time.perf_counter()

    with stop_between_steps() as stop, contextlib.closing(log):
        for step in range(start, end):
            for g in optimizer.param_groups:
                g["lr"] = train_config.lr_at(step)
            history_note, found = _search_step(run, step, search_steps, train_config, say)
            history_note.update(_review_step(run, step, release_step, found, train_config, run_dir, say))
            terms = _optimisation_step(run, step, train_config, run_dir, last_good)
            rec = {"step": step + 1, "lr": optimizer.param_groups[0]["lr"], **terms.items(), **history_note,
                   "seconds": prior_seconds + time.perf_counter() - t0}
            history.append(rec)
            log.step(total=f"{rec['total']:.1f}", rec=f"{rec['rec']:.1f}", reg=f"{rec['reg']:.2e}",
                     joints=f"{rec['joints']:.2e}", **{k: f"{rec[k]:.1f}" for k in ("pseudo", "pose") if k in rec})
            if writer is not None:
                for k in ("total", "rec", "reg", "joints", "mask", "lr", "pseudo", "pose"):
                    if k in rec:
                        writer.add_scalar(f"deform/{k}", rec[k], step + 1)
            done = step + 1
            if done % train_config.checkpoint_every == 0 or done == end or stop:
                run.save(run_dir, done)
                last_good = str(run_dir / CHECKPOINT)
            if stop:
                write_progress(run_dir, "deform", "stopped", done, train_config.steps, rec["seconds"], history)
                log.note(f"stopped at step {done} of {train_config.steps} ({stop.name}); checkpoint written: "
                         f"train --out {run_dir} --resume continues")
                raise KeyboardInterrupt
            by_steps = done % train_config.preview_every == 0 or done == train_config.steps
            by_time = (train_config.preview_seconds is not None
                       and time.perf_counter() - last_preview >= train_config.preview_seconds)
            if by_steps or by_time:
                _write_previews(run, run_dir, train_config, done, by_steps, rec["seconds"], on_preview)
                last_preview = time.perf_counter()
    if writer is not None:
        writer.close()
    net.eval()
    seconds = history[-1]["seconds"] if history else 0.0
    return TrainResult(run_dir, len(history), history, seconds, model)
