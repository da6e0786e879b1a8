"""Training the deformation network (paper section 3.2) through the differentiable renderer.

A run folder holds everything a later command needs::

    RUN/config.json       model, training and loss settings, puppet hash, frames source
    RUN/manifest.json     the frames and the 70/30 train/test split (data layer)
    RUN/puppet/           a copy of the puppet
    RUN/checkpoint.pt     weights, optimiser, schedule, RNG states, loss history (atomic)
    RUN/losses.png        loss curves;  RUN/preview_*.png  input | rendering | wireframe

``train_deformation`` resumes a killed run from its last checkpoint and then gives the same
result as an uninterrupted run on the same machine.
"""

from __future__ import annotations

import json
import math
import random
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from neuralpuppet.data.frames import CanvasTransform, FrameSet, to_tensor
from neuralpuppet.data.split import split_indices, write_manifest
from neuralpuppet.deform.arap import ArapTerms
from neuralpuppet.deform.losses import LossTerms, LossWeights, coverage_area, deformation_loss, nmr_coordinates
from neuralpuppet.deform.model import DeformationNetwork, DeformConfig
from neuralpuppet.errors import CheckpointError, InputError, TrainingError
from neuralpuppet.puppet.model import Puppet, load_puppet, save_puppet
from neuralpuppet.render.renderer import PuppetRenderer
from neuralpuppet.utils.io import atomic_path, write_json

CHECKPOINT = "checkpoint.pt"
CONFIG = "config.json"


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings of the deformation stage.

    Attributes:
        steps: optimisation steps (batches).
        batch_size: frames per batch.
        lr: Adam learning rate after warm-up.
        lr_final_fraction: the cosine schedule ends at ``lr * lr_final_fraction``.
        warmup_steps: linear warm-up from 0.
        grad_clip: global gradient-norm clip (robustness against a rare bad batch).
        seed: seeds weights, batch order and the split: same seed, same run.
        preview_every: write a preview PNG and the loss plot every so many steps.
        checkpoint_every: write a checkpoint every so many steps (and at the end).
        tensorboard: also log scalars to RUN/tensorboard (needs the tensorboard package).
    """

    steps: int = 3000
    batch_size: int = 16
    lr: float = 1e-3
    lr_final_fraction: float = 0.05
    warmup_steps: int = 50
    grad_clip: float = 100.0
    seed: int = 0
    preview_every: int = 250
    checkpoint_every: int = 250
    tensorboard: bool = False

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "preview_every", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise InputError(f"{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise InputError(f"lr must be positive, got {self.lr}")

    def lr_at(self, step: int) -> float:
        """Learning rate for optimisation step ``step`` (0-based): warm-up then cosine."""
        if step < self.warmup_steps:
            return self.lr * (step + 1) / self.warmup_steps
        t = (step - self.warmup_steps) / max(1, self.steps - self.warmup_steps)
        lo = self.lr * self.lr_final_fraction
        return lo + 0.5 * (self.lr - lo) * (1 + math.cos(math.pi * min(1.0, t)))


def rest_in_canvas(puppet: Puppet, transform: CanvasTransform, source_size: tuple[int, int] | None) -> np.ndarray:
    """The puppet's rest vertices in normalised canvas coordinates, (V, 2) float64.

    The reference frame is expected to come from the same footage as the frames, so the
    frames' shared transform applies to it. If the reference was drawn at another
    resolution with the same aspect ratio, it is rescaled to the frames' size first.

    Raises:
        InputError: the reference's aspect ratio differs from the frames'.
    """
    v = puppet.vertices.astype(np.float64)
    if source_size is not None and tuple(source_size) != tuple(puppet.image_size):
        (fw, fh), (pw, ph) = source_size, puppet.image_size
        if abs(fw / fh - pw / ph) > 0.01:
            raise InputError(
                f"the puppet's reference frame is {pw}x{ph} but the frames are {fw}x{fh}: "
                "build the puppet from a frame of the same footage"
            )
        v = v * (fw / pw)
    return transform.to_canvas(v) / transform.canvas_size


@dataclass
class DeformationModel:
    """A trained (or training) deformation stage: puppet, network, renderer and settings."""

    puppet: Puppet
    network: DeformationNetwork
    renderer: PuppetRenderer
    arap: ArapTerms
    joints: torch.Tensor
    transform: CanvasTransform
    model_config: DeformConfig
    loss_weights: LossWeights
    background: tuple[float, float, float]
    device: torch.device
    source_size: tuple[int, int] | None = None  # (W, H) of the original frames the transform is for
    rest_area: float | None = None  # A_init of Eq. 11 (reference-canvas pixels), for masked losses only

    @property
    def canvas_size(self) -> int:
        return self.model_config.canvas_size

    def render(self, vertices: torch.Tensor, size: int | None = None):
        """Render (B, V, 2) normalised vertices at ``size`` (default the canvas)."""
        return self.renderer(vertices, size or self.canvas_size, background=self.background)

    def loss(self, vertices, frames, masks, progress: float = 1.0) -> LossTerms:
        # Eq. 10 compares x * mask with the rendering over black
        bg = (0.0, 0.0, 0.0) if self.loss_weights.masked else self.background
        out = self.renderer(vertices, self.canvas_size, background=bg)
        return deformation_loss(out.rgba[:, :3], out.mask, frames, masks, vertices, self.arap,
                                self.joints, self.loss_weights, progress, rest_area=self.rest_area)


def build_model(puppet: Puppet, transform: CanvasTransform, source_size, model_config: DeformConfig,
                loss_weights: LossWeights, background=(1.0, 1.0, 1.0), device="cpu") -> DeformationModel:
    device = torch.device(device)
    if transform.canvas_size != model_config.canvas_size:
        raise InputError(f"frames are on a {transform.canvas_size} canvas but the model expects {model_config.canvas_size}")
    rest = rest_in_canvas(puppet, transform, source_size)
    net = DeformationNetwork(model_config, rest, puppet.vertex_part, len(puppet.part_names)).to(device)
    arap = ArapTerms.from_mesh(nmr_coordinates(torch.as_tensor(rest)).numpy(), puppet.faces, device=device)
    joints = torch.as_tensor(puppet.joints, dtype=torch.long, device=device)
    renderer = PuppetRenderer(puppet, device=device)
    rest_area = None
    if loss_weights.masked:  # A_init = sum R(V_init, F, I^1), once
        with torch.no_grad():
            v0 = torch.as_tensor(rest, dtype=torch.float32, device=device)[None]
            rest_area = float(coverage_area(renderer(v0, model_config.canvas_size, background=None).mask)[0])
    return DeformationModel(puppet, net, renderer, arap, joints, transform,
                            model_config, loss_weights, tuple(float(c) for c in background), device,
                            tuple(source_size) if source_size else None, rest_area)


@dataclass
class TrainResult:
    run_dir: Path
    steps: int
    history: list[dict]
    train_seconds: float
    model: DeformationModel = field(repr=False)


def _rng_state(gen: torch.Generator) -> dict:
    """RNG states as tensors and JSON strings (loadable with ``torch.load(weights_only=True)``)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "sampler": gen.get_state(),
        "numpy": json.dumps([name, keys.tolist(), int(pos), int(has_gauss), float(cached)]),
        "python": json.dumps(random.getstate(), default=list),
    }


def _set_rng_state(state: dict, gen: torch.Generator) -> None:
    torch.set_rng_state(state["torch"])
    gen.set_state(state["sampler"])
    name, keys, pos, has_gauss, cached = json.loads(state["numpy"])
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    version, internal, gauss = json.loads(state["python"])
    random.setstate((version, tuple(internal), gauss))


def save_checkpoint(run_dir: Path, model: DeformationModel, optimizer, step: int, history: list[dict],
                    gen: torch.Generator, extra: dict | None = None) -> Path:
    """Write RUN/checkpoint.pt atomically (a temporary file renamed into place)."""
    state = {
        "format": "neuralpuppet.deform.checkpoint",
        "version": 1,
        "step": step,
        "puppet_hash": model.puppet.content_hash(),
        "network": model.network.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "rng": _rng_state(gen),
        "history": json.dumps(history),
        "extra": json.dumps(extra or {}),
    }
    with atomic_path(run_dir / CHECKPOINT) as tmp:
        torch.save(state, tmp)
    return run_dir / CHECKPOINT


def load_checkpoint(run_dir: Path, puppet: Puppet, map_location="cpu") -> dict:
    path = Path(run_dir) / CHECKPOINT
    if not path.exists():
        raise CheckpointError(f"{path}: no checkpoint (was the run trained?)")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for a truncated / foreign file
        raise CheckpointError(f"{path}: cannot read checkpoint ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(state, dict) or state.get("format") != "neuralpuppet.deform.checkpoint":
        raise CheckpointError(f"{path}: not a neuralpuppet deformation checkpoint")
    if state["puppet_hash"] != puppet.content_hash():
        raise CheckpointError(
            f"{path}: this checkpoint was trained with another puppet (hash {state['puppet_hash'][:12]}, "
            f"given puppet {puppet.content_hash()[:12]}); train a new run for this puppet"
        )
    return state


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

    from neuralpuppet.deform.preview import write_loss_plot, write_preview

    run_dir = Path(run_dir)
    has_ckpt = (run_dir / CHECKPOINT).exists()
    if run_dir.exists() and any(run_dir.iterdir()) and not resume:
        raise TrainingError(f"{run_dir}: run folder exists; pass --resume to continue it or choose another --out")
    if resume and not has_ckpt:
        if run_dir.exists() and any(run_dir.iterdir()):
            raise TrainingError(f"{run_dir}: --resume given but the folder holds no checkpoint")
        resume = False
    S = frames.canvas_size
    if resume:
        saved = json.loads((run_dir / CONFIG).read_text())
        model_config = DeformConfig.from_dict(saved["model"])
        train_config = TrainConfig(**{**saved["train"], **({"steps": train_config.steps} if train_config else {})})
        loss_weights = LossWeights(**saved["loss"])
    model_config = model_config or DeformConfig(canvas_size=S)
    train_config = train_config or TrainConfig()
    loss_weights = loss_weights or LossWeights()
    if model_config.canvas_size != S:
        raise InputError(f"frames are {S} x {S} but --size is {model_config.canvas_size}")
    if len(frames) < 2:
        raise InputError(f"need at least 2 frames to train (a train and a test frame), got {len(frames)}")

    torch.manual_seed(train_config.seed)
    np.random.seed(train_config.seed)
    random.seed(train_config.seed)
    bg = tuple(c / 255.0 for c in frames.background)
    source_size = frames.source_sizes[0] if frames.source_sizes else None
    model = build_model(puppet, frames.transform, source_size, model_config, loss_weights, bg, device)
    net = model.network
    optimizer = torch.optim.Adam(net.parameters(), lr=train_config.lr)
    gen = torch.Generator().manual_seed(train_config.seed)
    train_idx, test_idx = split_indices(len(frames), seed=train_config.seed)
    images, masks = to_tensor(frames, device=device)

    history: list[dict] = []
    start = 0
    if resume:
        state = load_checkpoint(run_dir, puppet, map_location=device)
        net.load_state_dict(state["network"])
        optimizer.load_state_dict(state["optimizer"])
        _set_rng_state(state["rng"], gen)
        history = json.loads(state["history"])
        start = int(state["step"])
    else:
        run_dir.mkdir(parents=True, exist_ok=True)
        save_puppet(puppet, run_dir / "puppet")
        write_manifest(run_dir, frames, (train_idx, test_idx), frames_source, seed=train_config.seed,
                       train_fraction=0.7, load=frames_load)
        write_json(run_dir / CONFIG, {
            "format": "neuralpuppet.run",
            "version": 1,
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
        if on_created is not None:
            on_created(run_dir)

    writer = None
    if train_config.tensorboard:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            raise InputError("--tensorboard needs the tensorboard package: pip install tensorboard") from None
        writer = SummaryWriter(str(run_dir / "tensorboard"))

    from tqdm import tqdm

    end = train_config.steps if stop_after is None else min(train_config.steps, start + stop_after)
    bar = tqdm(range(start, end), initial=start, total=train_config.steps, disable=not progress,
               desc="deform", dynamic_ncols=True)
    train_t = torch.as_tensor(train_idx, dtype=torch.long)
    t0 = time.perf_counter()
    prior_seconds = history[-1]["seconds"] if history else 0.0
    last_good = str(run_dir / CHECKPOINT) if has_ckpt and resume else "none yet"
    net.train()
    step = start
    for step in bar:
        for g in optimizer.param_groups:
            g["lr"] = train_config.lr_at(step)
        pick = train_t[torch.randint(len(train_t), (min(train_config.batch_size, len(train_t)),), generator=gen)]
        x, m = images[pick], masks[pick]
        verts = net(x)
        terms = model.loss(verts, x, m, progress=step / train_config.steps)
        if not torch.isfinite(terms.total):
            raise TrainingError(
                f"loss became {float(terms.total.detach())} at step {step + 1} ({terms.items()}); "
                f"last good checkpoint: {last_good}. Try a lower --lr."
            )
        optimizer.zero_grad(set_to_none=True)
        terms.total.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), train_config.grad_clip)
        optimizer.step()
        rec = {"step": step + 1, "lr": optimizer.param_groups[0]["lr"], **terms.items(),
               "seconds": prior_seconds + time.perf_counter() - t0}
        history.append(rec)
        bar.set_postfix(total=f"{rec['total']:.1f}", rec=f"{rec['rec']:.1f}", reg=f"{rec['reg']:.2e}",
                        joints=f"{rec['joints']:.2e}", refresh=False)
        if writer is not None:
            for k in ("total", "rec", "reg", "joints", "mask", "lr"):
                writer.add_scalar(f"deform/{k}", rec[k], step + 1)
        done = step + 1
        if done % train_config.checkpoint_every == 0 or done == end:
            save_checkpoint(run_dir, model, optimizer, done, history, gen)
            last_good = str(run_dir / CHECKPOINT)
        if done % train_config.preview_every == 0 or done == train_config.steps:
            net.eval()
            write_preview(model, images, masks, train_idx, test_idx, run_dir / "preview_latest.png", step=done)
            write_loss_plot(history, run_dir / "losses.png")
            if on_preview is not None:
                on_preview(model, done)
            net.train()
    bar.close()
    if writer is not None:
        writer.close()
    net.eval()
    seconds = history[-1]["seconds"] if history else 0.0
    return TrainResult(run_dir, len(history), history, seconds, model)


def load_deformation_model(run_dir: str | Path, device: str = "cpu") -> DeformationModel:
    """Load a trained run: puppet, network weights, renderer, settings.

    Raises:
        CheckpointError: missing, corrupt or foreign files.
    """
    run_dir = Path(run_dir)
    cfg_path = run_dir / CONFIG
    if not cfg_path.exists():
        raise CheckpointError(f"{run_dir}: not a training run (no {CONFIG})")
    cfg = json.loads(cfg_path.read_text())
    puppet = load_puppet(run_dir / "puppet")
    if cfg.get("puppet_hash") != puppet.content_hash():
        raise CheckpointError(f"{run_dir}: the run's puppet folder does not match the puppet it was trained with")
    model = build_model(
        puppet, CanvasTransform.from_dict(cfg["transform"]), cfg.get("source_size"),
        DeformConfig.from_dict(cfg["model"]), LossWeights(**cfg["loss"]),
        tuple(c / 255.0 for c in cfg.get("background", (255, 255, 255))), device,
    )
    state = load_checkpoint(run_dir, puppet, map_location=device)
    model.network.load_state_dict(state["network"])
    model.network.eval()
    return model
