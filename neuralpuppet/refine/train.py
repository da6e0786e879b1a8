"""Training and inference of the appearance refinement cGAN (paper section 3.3).

It runs after the deformation network, which stays frozen: the caller renders the fitted
puppet for every training frame once and hands the renderings here. As in the paper, G sees
only the rendering, never the input frame; the frame is used by the L1 term and, as x_real,
by the critic.

Each step is ``critic_steps`` critic updates (Eq. 6) and one generator update (Eq. 5).

A run folder holds::

    checkpoint.pt   latest checkpoint (atomic; loads with torch.load(weights_only=True))
    config.json     the RefineConfig of the run, also stored inside the checkpoint
    losses.json     per-step losses
    losses.png      loss curves
    preview.png     latest preview; previews/step_XXXXXX.png every preview_interval steps
                    (rows of input | rendered | generated)
"""

from __future__ import annotations

import contextlib
import hashlib
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from neuralpuppet.errors import CheckpointError, InputError, TrainingError
from neuralpuppet.refine.config import RESUMABLE_FIELDS, RefineConfig
from neuralpuppet.refine.losses import critic_loss, generator_loss, l1_term
from neuralpuppet.refine.networks import PatchCritic, UNetGenerator
from neuralpuppet.refine.stage import CHECKPOINT_VERSION, check_stack, load_checkpoint
from neuralpuppet.utils import run_folder
from neuralpuppet.utils.images import figure, save_figure, to_uint8
from neuralpuppet.utils.io import write_image, write_json
from neuralpuppet.utils.signals import stop_between_steps
from neuralpuppet.utils.stage_log import StageLog


CHECKPOINT_NAME = run_folder.CHECKPOINT
CONFIG_NAME = run_folder.CONFIG
LOSSES_NAME = run_folder.LOSSES
PLOT_NAME = "losses.png"
PREVIEW_NAME = "preview.png"
PREVIEW_DIR = "previews"
# Renderers may overshoot [0, 1] by rounding; inputs this close are clamped, not refused.


@dataclass(frozen=True, eq=False)
class RefineResult:
    """What :func:`train_refinement` returns.

    Attributes:
        generator: the trained G, in eval mode, on the training device.
        config: the configuration of the run.
        run_dir: the run folder.
        checkpoint: path of the last checkpoint written.
        steps: generator steps done in total (including those before a resume).
        history: one dict of floats per step: step, critic, wasserstein, gp, adversarial, l1, seconds.
        l1_rendered: mean L1 between renderings and frames over the training set (the baseline).
        l1_generated: the same for G's outputs at the end.
        seconds: wall time of this call.
    """

    generator: UNetGenerator
    config: RefineConfig
    run_dir: Path
    checkpoint: Path
    steps: int
    history: list[dict[str, float]]
    l1_rendered: float
    l1_generated: float
    seconds: float


# ----------------------------------------------------------------------------- validation


def _fingerprint(*tensors: Tensor | None) -> str:
    h = hashlib.sha1()
    for t in tensors:
        if t is None:
            h.update(b"none")
            continue
        h.update(str(tuple(t.shape)).encode())
        h.update(t.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    return h.hexdigest()


# ----------------------------------------------------------------------------- checkpoints


def _all_finite(*modules: torch.nn.Module) -> bool:
    return all(torch.isfinite(p).all() for m in modules for p in m.parameters())


# ----------------------------------------------------------------------------- data


def _shift(tensors: list[Tensor | None], max_shift: int, rng: torch.Generator) -> list[Tensor | None]:
    """Translate each frame by up to ``max_shift`` pixels (border replicated), the same shift
    for the i-th frame of every tensor in ``tensors`` (so pairs stay aligned)."""
    if max_shift == 0:
        return tensors
    B, _, H, W = next(t for t in tensors if t is not None).shape
    offsets = torch.randint(0, 2 * max_shift + 1, (B, 2), generator=rng).tolist()
    out: list[Tensor | None] = []
    for t in tensors:
        if t is None:
            out.append(None)
            continue
        padded = F.pad(t, (max_shift,) * 4, mode="replicate")
        out.append(torch.stack([padded[b, :, dy:dy + H, dx:dx + W] for b, (dy, dx) in enumerate(offsets)]))
    return out


@torch.no_grad()
def _evaluate_l1(generator: UNetGenerator, rendered: Tensor, targets: Tensor, masks: Tensor | None, chunk: int = 16) -> float:
    """Mean L1 of G(rendered) to targets over all frames (pixel-weighted like l1_term)."""
    was_training = generator.training
    generator.eval()
    total, weight = 0.0, 0.0
    for i in range(0, len(rendered), chunk):
        fake = generator(rendered[i:i + chunk])
        m = None if masks is None else masks[i:i + chunk]
        w = float(fake.numel() if m is None else m.expand_as(fake).sum().clamp_min(1.0))
        total += float(l1_term(fake, targets[i:i + chunk], m)) * w
        weight += w
    generator.train(was_training)
    return total / weight


def _l1_baseline(rendered: Tensor, targets: Tensor, masks: Tensor | None) -> float:
    return float(l1_term(rendered, targets, masks))


# ----------------------------------------------------------------------------- reports


@torch.no_grad()
def _write_preview(path: Path, generator: UNetGenerator, rendered: Tensor, targets: Tensor, rows: Tensor) -> None:
    """Rows of input | rendered | generated, with 2-pixel grey gutters."""
    was_training = generator.training
    generator.eval()
    fake = generator(rendered[rows])
    generator.train(was_training)
    H, W = rendered.shape[-2:]
    gutter = 2
    n = len(rows)
    sheet = np.full((n * H + (n + 1) * gutter, 3 * W + 4 * gutter, 3), 128, np.uint8)
    for r in range(n):
        y = gutter + r * (H + gutter)
        for c, img in enumerate((targets[rows[r]], rendered[rows[r]], fake[r])):
            x = gutter + c * (W + gutter)
            sheet[y:y + H, x:x + W] = to_uint8(img)
    write_image(path, sheet)


def _write_loss_plot(path: Path, history: list[dict[str, float]], l1_rendered: float) -> None:
    steps = [h["step"] for h in history]
    fig = figure(12, 3.4)
    ax1, ax2, ax3 = fig.subplots(1, 3)
    ax1.plot(steps, [h["l1"] for h in history], lw=1, label="generated (batch)")
    ax1.axhline(l1_rendered, color="k", ls="--", lw=1, label="rendered (all frames)")
    ax1.set_title("L1 term (mean abs. error)")
    ax1.legend(fontsize=8)
    ax2.plot(steps, [h["wasserstein"] for h in history], lw=1, label="E[D(real)] - E[D(fake)]")
    ax2.plot(steps, [h["gp"] for h in history], lw=1, label="gradient penalty")
    ax2.set_title("critic")
    ax2.legend(fontsize=8)
    ax3.plot(steps, [h["adversarial"] for h in history], lw=1)
    ax3.set_title("generator adversarial -E[D(G(x))]")
    for ax in (ax1, ax2, ax3):
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    save_figure(fig, path)


# ----------------------------------------------------------------------------- training


def _check_config_compatible(saved: dict, config: RefineConfig, path: Path) -> None:
    current = config.to_dict()
    differ = sorted(k for k in set(saved) | set(current) if k not in RESUMABLE_FIELDS and saved.get(k) != current.get(k))
    if differ:
        details = ", ".join(f"{k}: {saved.get(k)!r} -> {current.get(k)!r}" for k in differ)
        raise CheckpointError(
            f"{path}: cannot resume, the run was trained with other settings ({details}); "
            f"only {', '.join(RESUMABLE_FIELDS)} may change"
        )


def _check_inputs(rendered: Tensor, targets: Tensor, real_pool: Tensor, masks: Tensor | None,
                  real_masks: Tensor | None, config: RefineConfig) -> Tensor | None:
    """Shapes, ranges and sizes of the training tensors (see :func:`train_refinement`);
    returns ``real_masks``, which default to ``masks`` when the critic's pool is the targets."""
    check_stack(rendered, "rendered", 3, None, None)
    N, _, H, W = rendered.shape
    check_stack(targets, "targets", 3, N, (H, W))
    check_stack(real_pool, "real_pool", 3, None, (H, W))
    check_stack(masks, "masks", 1, N, (H, W))
    check_stack(real_masks, "real_masks", 1, len(real_pool), (H, W))
    if real_masks is not None and masks is None:
        raise InputError("real_masks given without masks: pass masks for the rendered frames too")
    if masks is not None and real_masks is None:
        if real_pool is targets or (real_pool.shape == targets.shape and torch.equal(real_pool, targets)):
            real_masks = masks
        else:
            raise InputError("masks given but real_pool is not targets: pass real_masks for real_pool")
    multiple = 2**config.depth
    min_critic = 3 * 2**config.critic_layers
    if H % multiple or W % multiple:
        raise InputError(f"rendered: image size {H}x{W} must be a multiple of 2**depth = {multiple}")
    if min(H, W) < min_critic:
        raise InputError(f"rendered: image size {H}x{W} is below {min_critic}, the least the critic with {config.critic_layers} layers takes")
    return real_masks


@dataclass(eq=False)
class _RefineRun:
    """One refinement run in memory: the networks, their optimisers, the data on the device,
    the sampler's RNG and the history; saved to and restored from ``run_dir``."""

    config: RefineConfig
    run_dir: Path
    generator: UNetGenerator
    critic: PatchCritic
    opt_g: torch.optim.Optimizer
    opt_d: torch.optim.Optimizer
    data_rng: torch.Generator
    fingerprint: str
    history: list[dict[str, float]]
    start: int = 0
    last_good: Path | None = None
    rendered: Tensor | None = None
    targets: Tensor | None = None
    real_pool: Tensor | None = None
    masks: Tensor | None = None
    real_masks: Tensor | None = None
    l1_rendered: float = 0.0
    preview_rows: Tensor | None = None

    @property
    def checkpoint(self) -> Path:
        return self.run_dir / CHECKPOINT_NAME

    def restore(self, device: torch.device) -> None:
        """Continue from the checkpoint: the same settings and data, or a CheckpointError."""
        state = load_checkpoint(self.checkpoint, map_location=device)
        _check_config_compatible(state["config"], self.config, self.checkpoint)
        if state["data"]["fingerprint"] != self.fingerprint:
            raise CheckpointError(f"{self.checkpoint}: cannot resume, the run was trained on other frames or renderings")
        self.generator.load_state_dict(state["generator"])
        self.critic.load_state_dict(state["critic"])
        self.opt_g.load_state_dict(state["opt_generator"])
        self.opt_d.load_state_dict(state["opt_critic"])
        run_folder.set_rng_state(state["rng"], self.data_rng)
        self.history = list(state["history"])
        self.start = int(state["step"])
        self.last_good = self.checkpoint

    def to_device(self, device: torch.device, rendered, targets, real_pool, masks, real_masks) -> None:
        self.rendered, self.targets, self.real_pool = (t.to(device).clamp(0, 1) for t in (rendered, targets, real_pool))
        self.masks = None if masks is None else masks.to(device).clamp(0, 1)
        self.real_masks = None if real_masks is None else real_masks.to(device).clamp(0, 1)
        N = len(self.rendered)
        self.l1_rendered = _l1_baseline(self.rendered, self.targets, self.masks)
        self.preview_rows = torch.linspace(0, N - 1, min(self.config.preview_rows, N)).round().long().unique().to(device)

    # -- one step --------------------------------------------------------------------------------
    def sample_pairs(self) -> tuple[Tensor, Tensor, Tensor | None]:
        """A batch of (rendering, frame, mask), shifted together by up to ``max_shift`` px."""
        c, device = self.config, self.rendered.device
        idx = torch.randint(0, len(self.rendered), (c.batch_size,), generator=self.data_rng).to(device)
        return tuple(_shift([self.rendered[idx], self.targets[idx], None if self.masks is None else self.masks[idx]],
                            c.max_shift, self.data_rng))

    def sample_real(self) -> Tensor:
        """A batch x_real of the critic's pool (masked for characters in the wild)."""
        c, device = self.config, self.rendered.device
        idx = torch.randint(0, len(self.real_pool), (c.batch_size,), generator=self.data_rng).to(device)
        real, m = _shift([self.real_pool[idx], None if self.real_masks is None else self.real_masks[idx]], c.max_shift,
                         self.data_rng)
        return real if m is None else real * m

    def fail(self, what: str, value: Tensor, step: int) -> TrainingError:
        where = str(self.last_good) if self.last_good is not None else "none written yet"
        return TrainingError(f"refine: {what} is {float(value.detach())} at step {step}; last good checkpoint: {where}")

    def critic_update(self, step: int) -> tuple[Tensor, dict]:
        """One critic update, Eq. 6, on a fresh batch (the generator held)."""
        rend, _, m = self.sample_pairs()
        real = self.sample_real()
        with torch.no_grad():
            fake = self.generator(rend)  # (B, 3, H, W)
            if m is not None:
                fake = fake * m
        eps = torch.rand(self.config.batch_size, generator=self.data_rng)
        loss_d, parts_d = critic_loss(self.critic, real, fake, self.config.gamma_2, eps=eps)
        self._descend(self.opt_d, loss_d, "critic loss", step)
        return loss_d, parts_d

    def generator_update(self, step: int) -> tuple[Tensor, dict]:
        """One generator update, Eq. 5 (the critic frozen by the caller)."""
        rend, tgt, m = self.sample_pairs()
        fake = self.generator(rend)
        loss_g, parts_g = generator_loss(self.critic, fake, tgt, self.config.gamma_1, mask=m)
        self._descend(self.opt_g, loss_g, "generator loss", step)
        return loss_g, parts_g

    def _descend(self, optimizer: torch.optim.Optimizer, loss: Tensor, what: str, step: int) -> None:
        """One optimiser step on ``loss``, or a TrainingError naming ``what`` when it is not finite."""
        if not torch.isfinite(loss):
            raise self.fail(what, loss, step)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    # -- checkpoint and report -------------------------------------------------------------------
    def save(self, step: int) -> None:
        if not _all_finite(self.generator, self.critic):
            raise TrainingError(
                f"refine: non-finite network weights at step {step}, checkpoint not written; "
                f"last good checkpoint: {self.last_good if self.last_good is not None else 'none written yet'}"
            )
        _, _, H, W = self.rendered.shape
        state = {
            "config": self.config.to_dict(),
            "step": step,
            "generator": self.generator.state_dict(),
            "critic": self.critic.state_dict(),
            "opt_generator": self.opt_g.state_dict(),
            "opt_critic": self.opt_d.state_dict(),
            "rng": run_folder.rng_state(self.data_rng),
            "history": self.history,
            "data": {"n": len(self.rendered), "size": [H, W], "fingerprint": self.fingerprint},
        }
        run_folder.save_checkpoint(self.checkpoint, "refine", CHECKPOINT_VERSION, state)
        write_json(self.run_dir / CONFIG_NAME, self.config.to_dict())
        self.last_good = self.checkpoint

    def report(self, step: int) -> None:
        """Previews (input | rendered | generated), losses.json and the loss plot."""
        args = (self.generator, self.rendered, self.targets, self.preview_rows)
        _write_preview(self.run_dir / PREVIEW_DIR / f"step_{step:06d}.png", *args)
        _write_preview(self.run_dir / PREVIEW_NAME, *args)
        write_json(self.run_dir / LOSSES_NAME, {"l1_rendered": self.l1_rendered, "history": self.history})
        if self.history:
            _write_loss_plot(self.run_dir / PLOT_NAME, self.history, self.l1_rendered)


def _new_run(config: RefineConfig, run_dir: Path, device: torch.device, fingerprint: str) -> _RefineRun:
    """The networks and optimisers, seeded first (their initialisation draws from torch's global RNG)."""
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    random.seed(config.seed)
    data_rng = torch.Generator().manual_seed(config.seed)
    generator = UNetGenerator(config).to(device)
    critic = PatchCritic(config).to(device)
    opt_g = torch.optim.Adam(generator.parameters(), lr=config.generator_lr, betas=config.betas)
    opt_d = torch.optim.Adam(critic.parameters(), lr=config.critic_lr, betas=config.betas)
    return _RefineRun(config, run_dir, generator, critic, opt_g, opt_d, data_rng, fingerprint, [])


def _open_run(config: RefineConfig, run_dir: Path, device: torch.device, resume: bool, progress: bool, data):
    """The run's networks and optimisers, restored from its checkpoint (``resume``) or new, its
    config.json written and ``data`` (rendered, targets, real_pool, masks, real_masks) on the
    device; and the stage's log."""
    if (run_dir / CHECKPOINT_NAME).exists() and not resume:
        raise TrainingError(f"{run_dir}: a refinement run exists here (use --resume to continue it, or another folder)")
    run = _new_run(config, run_dir, device, _fingerprint(*data))
    restored = resume and run.checkpoint.exists()
    if restored:
        run.restore(device)
    log = StageLog("refine", config.steps, run.start, progress)
    if restored:
        log.say(f"refine: resuming {run_dir} at step {run.start} of {config.steps}")
    elif resume:
        log.note(f"refine: --resume but no checkpoint in {run_dir}; starting afresh")
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json(run_dir / CONFIG_NAME, config.to_dict())
    run.to_device(device, *data)
    return run, log


def _gan_step(run, step: int, config: RefineConfig, prior_seconds: float, t_loop: float) -> dict:
    """One generator step (Eq. 5) after ``config.critic_steps`` critic updates (Eq. 6, on fresh
    batches); its record for the history."""
    critic = run.critic
    critic.requires_grad_(True)
    for _ in range(config.critic_steps):
        loss_d, parts_d = run.critic_update(step)
    critic.requires_grad_(False)
    _, parts_g = run.generator_update(step)
    return {
        "step": float(step),
        "critic": float(loss_d.detach()),
        "wasserstein": float(parts_d["wasserstein"]),
        "gp": float(parts_d["gp"]),
        "adversarial": float(parts_g["adversarial"]),
        "l1": float(parts_g["l1"]),
        "seconds": prior_seconds + time.perf_counter() - t_loop,  # training time so far, resumes included
    }


def train_refinement(
    rendered: Tensor,
    targets: Tensor,
    real_pool: Tensor,
    config: RefineConfig,
    run_dir: str | Path,
    device: str | torch.device = "cpu",
    resume: bool = False,
    progress: bool = True,
    masks: Tensor | None = None,
    real_masks: Tensor | None = None,
    callback: Callable[[int, dict[str, float]], None] | None = None,
    preview_seconds: float | None = None,
) -> RefineResult:
    """Train the refinement cGAN on renderings of the frozen, fitted puppet.

    Args:
        rendered: (N, 3, S, S) float32 in [0, 1], the renderings x_rend (G's only input).
        targets: (N, 3, S, S) float32 in [0, 1], the frames x_input they were fitted to.
        real_pool: (M, 3, S, S) float32 in [0, 1], training frames sampled as x_real by the
            critic (usually ``targets``). Non-square sizes work too; each side must be a
            multiple of ``2**config.depth``.
        config: the settings; ``config.steps`` generator steps are done in total.
        run_dir: run folder (created); holds checkpoint, config, previews and plots.
        device: torch device for the networks; sampling is on the CPU so runs match across devices.
        resume: continue from ``run_dir/checkpoint.pt``; the result is the same as an
            uninterrupted run. Without a checkpoint there, training starts afresh.
        progress: show a tqdm progress bar with the losses.
        masks: (N, 1, S, S) in [0, 1] for characters in the wild: the critic sees masked
            frames (``G(x_rend) * mask``) and the L1 term only counts masked pixels.
        real_masks: (M, 1, S, S) masks of ``real_pool``; may be omitted when ``real_pool`` is
            ``targets``, then ``masks`` are used.
        callback: called as ``callback(step, losses)`` after every step (1-based step).
        preview_seconds: also write ``preview.png`` and ``progress.json`` once this many seconds
            have passed since the last ones (a live view; they draw no random numbers).

    Returns:
        :class:`RefineResult`.

    Raises:
        InputError: bad tensors (shape, range, NaN) or image size unsuited to the networks.
        TrainingError: a checkpoint exists and ``resume`` is false; a loss became NaN or
            infinite (the message names the step and the last good checkpoint).
        CheckpointError: resuming a run trained with other settings or other data.
    """
    t_start = time.perf_counter()
    real_masks = _check_inputs(rendered, targets, real_pool, masks, real_masks, config)
    run_dir = Path(run_dir)
    run, log = _open_run(config, run_dir, torch.device(device), resume, progress,
                         (rendered, targets, real_pool, masks, real_masks))

    generator, critic = run.generator, run.critic
    generator.train()
    critic.train()
    prior_seconds = float(run.history[-1].get("seconds", 0.0)) if run.history else 0.0
    keys = ("l1", "wasserstein")
    run_folder.write_progress(run_dir, "refine", "running", run.start, config.steps, prior_seconds, run.history, keys)
    t_loop = last_live = time.perf_counter()
    with contextlib.ExitStack() as stack:
        stop = stack.enter_context(stop_between_steps())
        stack.callback(log.close)
        stack.callback(critic.requires_grad_, True)
        for step in range(run.start + 1, config.steps + 1):
            record = _gan_step(run, step, config, prior_seconds, t_loop)
            run.history.append(record)
            log.step(l1=f"{record['l1']:.4f}", W=f"{record['wasserstein']:.3f}", gp=f"{record['gp']:.3f}")
            if callback is not None:
                callback(step, record)
            by_steps = step % config.preview_interval == 0 or step == config.steps
            live = preview_seconds is not None and time.perf_counter() - last_live >= preview_seconds
            if by_steps:
                run.report(step)
            elif live:  # the latest preview only, for a live view
                _write_preview(run_dir / PREVIEW_NAME, run.generator, run.rendered, run.targets, run.preview_rows)
            if step % config.checkpoint_interval == 0 or step == config.steps or stop:
                run.save(step)
            if by_steps or live or stop:
                run_folder.write_progress(run_dir, "refine", "stopped" if stop else (
                    "done" if step == config.steps else "running"), step, config.steps, record["seconds"],
                    run.history, keys)
                last_live = time.perf_counter()
            if stop:
                log.note(f"refine: stopped at step {step} of {config.steps} ({stop.name}); checkpoint written: "
                         "train --stage refine --resume continues")
                raise KeyboardInterrupt

    generator.eval()
    l1_generated = _evaluate_l1(generator, run.rendered, run.targets, run.masks)
    return RefineResult(
        generator=generator,
        config=config,
        run_dir=run_dir,
        checkpoint=run.checkpoint,
        steps=max(run.start, config.steps),
        history=run.history,
        l1_rendered=run.l1_rendered,
        l1_generated=l1_generated,
        seconds=time.perf_counter() - t_start,
    )
